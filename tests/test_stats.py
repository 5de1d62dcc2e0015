"""The paired t interval: its arithmetic, its verdict, and its coverage on synthetic data."""

import math

import numpy as np
import pytest

from mavroute.stats import (Interval, coverage, paired_difference, t_interval, verdict)


def test_t_interval_by_hand():
    # mean 2, s = 1, n = 3: half-width t(0.975, 2) / sqrt(3) = 4.303 / 1.732 = 2.484
    iv = t_interval([1.0, 2.0, 3.0])
    assert iv.mean == 2.0 and iv.n == 3
    assert iv.hi - iv.mean == pytest.approx(2.4841, abs=1e-4)


def test_nan_left_out_and_small_samples():
    assert t_interval([1.0, math.nan, 3.0]).n == 2
    one = t_interval([5.0])
    assert one.mean == 5.0 and one.lo == -math.inf and not one.excludes_zero
    assert math.isnan(t_interval([]).mean)


def test_paired_removes_the_seed_effect():
    rng = np.random.default_rng(1)
    seed_effect = rng.normal(0, 10, 20)          # large, shared by both modes
    a = seed_effect + 1.0 + rng.normal(0, 0.1, 20)
    b = seed_effect + rng.normal(0, 0.1, 20)
    paired = paired_difference(a, b)
    assert paired.excludes_zero and 0.9 < paired.mean < 1.1
    unpaired = Interval(a.mean() - b.mean(), *_welch(a, b), 20)
    assert not unpaired.excludes_zero             # the unpaired view cannot see it
    assert verdict(paired) == "b better" and verdict(paired, lower_is_better=False) == "a better"


def _welch(a, b):
    half = 1.96 * math.sqrt(a.var(ddof=1) / len(a) + b.var(ddof=1) / len(b))
    d = a.mean() - b.mean()
    return d - half, d + half


def test_verdict_says_no_difference_when_the_interval_covers_zero():
    assert verdict(paired_difference([1, 2, 3, 4], [2, 1, 4, 3])) == "no difference"


def test_mismatched_pairs_raise():
    with pytest.raises(ValueError):
        paired_difference([1, 2], [1, 2, 3])


def test_coverage_normal_n20_at_least_90_percent():
    cover = coverage(lambda rng, n: rng.normal(3.0, 2.0, n), 3.0, n=20, trials=2000)
    assert cover >= 0.90
    assert abs(cover - 0.95) < 0.02               # and it is what it says (2000 trials: se 0.5 %)


def test_coverage_detects_a_bad_interval():
    # at n = 3 from a heavy-tailed lognormal the nominal 95 % interval covers far less
    sigma = 2.0
    cover = coverage(lambda rng, n: rng.lognormal(0.0, sigma, n), math.exp(sigma**2 / 2),
                     n=3, trials=2000)
    assert cover < 0.85
