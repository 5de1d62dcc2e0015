"""The channel and delay model against the paper's worked figures (shared/PAPER.md)."""

import numpy as np
import pytest

from mavroute.channel import (ChannelParams, free_space_path_loss_db, path_loss_db,
                              shannon_rate_bps, snr)
from mavroute.delay import hop_delay_s, path_delay_s, queue_bits


def test_path_loss_at_500_m_is_94_03_db():
    assert path_loss_db(500.0, 2.4e9) == pytest.approx(94.03, abs=0.005)


def test_folded_path_loss_eq2_matches_free_space_eq1():
    d = np.array([30.0, 100.0, 250.0, 500.0])
    assert np.allclose(path_loss_db(d, 2.4e9), free_space_path_loss_db(d, 2.4e9), atol=0.01)


def test_shannon_rate_is_about_61_mbps_at_500_m_and_94_at_30_m():
    assert shannon_rate_bps(500.0) / 1e6 == pytest.approx(61.1, abs=0.1)
    assert shannon_rate_bps(30.0) / 1e6 == pytest.approx(93.5, abs=0.6)


def test_snr_follows_eq3_by_hand():
    pl = 20 * np.log10(500) + 20 * np.log10(2.4e9) - 147.55
    assert snr(500.0) == pytest.approx(40 * 10 ** (-pl / 10) / 4e-13)


def test_rate_scales_with_bandwidth():
    wide = ChannelParams(bandwidth_hz=8e6)
    assert shannon_rate_bps(200.0, wide) == pytest.approx(2 * shannon_rate_bps(200.0))


def test_queue_is_converted_to_bits():
    assert queue_bits(3, 512) == 3 * 512 * 8


def test_hop_delay_spans_44_to_337_us_at_paper_defaults():
    fastest = hop_delay_s(30.0, 1, 512, shannon_rate_bps(30.0))
    slowest = hop_delay_s(500.0, 5, 512, shannon_rate_bps(500.0))
    assert fastest * 1e6 == pytest.approx(43.9, abs=0.5)
    assert slowest * 1e6 == pytest.approx(337, abs=1)


def test_hop_delay_is_propagation_plus_queue_over_rate():
    rate = shannon_rate_bps(400.0)
    expected = 400.0 / 299_792_458 + 2 * 512 * 8 / rate
    assert hop_delay_s(400.0, 2, 512, rate) == pytest.approx(expected, rel=1e-12)


def test_path_delay_sums_hops_and_is_inf_over_a_missing_link():
    inf = np.inf
    d = np.array([[inf, 1.0, inf], [2.0, inf, 3.0], [inf, 4.0, inf]])
    assert path_delay_s(d, [0, 1, 2]) == 4.0
    assert path_delay_s(d, [2, 1, 0]) == 6.0
    assert path_delay_s(d, [0, 2]) == inf
    assert path_delay_s(d, [1]) == 0.0
