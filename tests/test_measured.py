"""Measured hop delays in the control plane (mavroute.control.measured), by hand and through
the engine: a UAV whose QUEUE_STATUS lies is costed by what its hops measured."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mavroute.channel import SPEED_OF_LIGHT_M_S, shannon_rate_bps
from mavroute.control.engine import Engine, ServiceConfig
from mavroute.control.measured import MeasuredDelays
from mavroute.control.nodes import NodeTable
from mavroute.geo import LocalFrame
from mavroute.ids import slot
from mavroute.link.codec import Codec
from mavroute.link.events import HopReport, PositionReport, QueueReport
from mavroute.topology import NetworkParams

FRAME = LocalFrame(47.0, 8.0, 100.0)
# A diamond: 1 and 4 are 800 m apart (no link); relays 2 and 3 link them. 2 is nearer the
# line, so on equal queues the model routes 1 -> 4 through 2. 5 is 2 km away (no links).
DIAMOND = {1: (0, 0, 100), 2: (350, 40, 100), 3: (400, -90, 100), 4: (800, 0, 100),
           5: (2000, 2000, 100)}
T0 = 1_000.0
WALL = 1.7e9


def fixes(nodes: NodeTable, now=T0):
    for sysid, xyz in DIAMOND.items():
        nodes.observe_position(PositionReport(sysid, 1, 0, *FRAME.to_geodetic(*xyz)), sysid, now)


def report(sender, next_hop, delay_us, destination=4, lost=0, time_usec=0):
    return HopReport(sender, 1, time_usec, delay_us, destination, next_hop, lost)


def test_the_mean_is_exponentially_weighted_and_a_link_is_fresh_after_three_samples():
    m = MeasuredDelays()  # weight 0.2, 3 samples, 5 s
    m.record(0, 1, 100e-6, False, now=0.0)
    m.record(0, 1, 200e-6, False, now=1.0)
    assert m.estimate(0, 1).delay_s == pytest.approx(120e-6)  # 0.8 * 100 + 0.2 * 200
    assert not m.fresh(0, 1, now=1.0) and len(m.costs(1.0)) == 0
    version = m.version
    m.record(0, 1, 120e-6, False, now=2.0)
    assert m.estimate(0, 1).delay_s == pytest.approx(120e-6)
    assert m.fresh(0, 1, now=2.0) and m.version == version + 1  # became fresh
    m.record(0, 1, 0.0, True, now=2.5)  # a loss: no delay sample, loss mean 0.2
    est = m.estimate(0, 1)
    assert (est.samples, est.lost, est.loss) == (3, 1, pytest.approx(0.2))
    m.record(0, 1, 140e-6, False, now=3.0)  # 124 us: a 3 % move bumps nothing
    assert m.version == version + 1
    for _ in range(5):
        m.record(0, 1, 1e-3, False, now=3.0)  # the mean climbs past +25 %: bumps
    assert m.version > version + 1
    bumped = m.version
    m.expire(7.9)
    assert m.version == bumped and m.fresh(0, 1, now=7.9)
    m.expire(8.1)  # 5.1 s since the last report: stale, the model prices it again
    assert m.version == bumped + 1 and not m.fresh(0, 1, now=8.1) and len(m.costs(8.1)) == 0


def test_every_bad_report_is_a_counted_drop():
    nodes = NodeTable(NetworkParams())
    fixes(nodes)
    nodes.mark_attacked(3)
    m = MeasuredDelays()
    cases = {
        "hop_unknown_uav": [report(9, 2, 100)],
        "hop_bad_destination": [report(1, 2, 100, destination=245), report(1, 2, 100,
                                                                           destination=1)],
        "hop_not_neighbour": [report(1, 4, 100), report(1, 5, 100), report(1, 0, 100),
                              report(1, 1, 100)],
        "hop_destroyed": [report(1, 3, 100), report(3, 4, 100)],
        "hop_bad_lost": [report(1, 2, 0, lost=2)],
        "hop_absurd_delay": [report(1, 2, 10_000_001)],
        "hop_time_off": [report(1, 2, 100, time_usec=int((WALL - 301) * 1e6))],
    }
    for reason, reports in cases.items():
        for r in reports:
            assert m.observe(r, nodes, T0, wall_s=WALL) is None, (reason, r)
        assert m.drops[reason] == len(reports), reason
    assert m.links == {} and m.accepted == 0
    ok = m.observe(report(1, 2, 100, time_usec=int((WALL - 299) * 1e6)), nodes, T0, WALL)
    assert ok is not None and (ok.sender, ok.next_hop, ok.destination) == (0, 1, 3)
    assert m.observe(report(1, 2, 100), nodes, T0, WALL) is not None  # 0: stamp not given
    assert m.observe(report(1, 2, 0, lost=1), nodes, T0, WALL).lost
    nodes.expire(T0 + 100)  # every UAV silent past the timeout
    assert m.observe(report(1, 2, 100), nodes, T0 + 100) is None
    assert m.drops["hop_unknown_uav"] == 2


def test_a_measured_uav_is_costed_by_what_was_measured_on_every_link_out_of_it():
    params = NetworkParams()
    nodes = NodeTable(params)
    fixes(nodes)
    m = MeasuredDelays(min_samples=1)
    m.record(slot(2), slot(4), 2e-3, False, now=T0)
    inputs = nodes.delay_inputs(T0)
    model = inputs.intact_delay_s()
    priced = m.costs(T0).apply(model.copy(), inputs)
    assert priced[slot(2), slot(4)] == pytest.approx(2e-3)
    # 2 -> 1 is unmeasured: eq. (5) with 2's eta solved from 2 -> 4 (T = d/c + eta l_p 8 / R)
    d24 = math.dist(DIAMOND[2], DIAMOND[4])
    d21 = math.dist(DIAMOND[2], DIAMOND[1])
    bits = params.packet_bytes * 8
    eta = (2e-3 - d24 / SPEED_OF_LIGHT_M_S) * shannon_rate_bps(d24, params.channel) / bits
    expected = d21 / SPEED_OF_LIGHT_M_S + eta * bits / shannon_rate_bps(d21, params.channel)
    assert priced[slot(2), slot(1)] == pytest.approx(expected, rel=1e-4)  # fixes round to mm
    assert priced[slot(2), slot(1)] > 5 * model[slot(2), slot(1)]  # the model: default eta 3
    # the other UAVs keep the model's cost, and no link appears
    others = [slot(s) for s in (1, 3, 4, 5)]
    np.testing.assert_array_equal(priced[others], model[others])
    assert np.array_equal(np.isfinite(priced), np.isfinite(model))


def uav_datagrams(sysid, *events):
    codec = Codec(sysid, 1)
    return b"".join(codec.encode(e) for e in events)


def test_a_uav_whose_queue_status_lies_is_routed_round_by_its_measured_hops():
    engine = Engine(ServiceConfig(origin=FRAME, flows=((1, 4),), heartbeat_s=0),
                    clock=lambda: WALL)
    codecs = {s: Codec(s, 1) for s in DIAMOND}

    def send(sysid, event, now):
        engine.receive(codecs[sysid].encode(event), ("uav", sysid), now)

    def telemetry(now, queue_of_2=0):
        for sysid, xyz in DIAMOND.items():
            send(sysid, PositionReport(sysid, 1, 0, *FRAME.to_geodetic(*xyz)), now)
            send(sysid, QueueReport(sysid, 1, queue_of_2 if sysid == 2 else 0, 512), now)

    now = T0
    telemetry(now)
    engine.tick(now + 0.3)
    engine.recompute_now(now + 0.3)
    assert engine.router.flows[(1, 4)].path == [1, 2, 4]
    # 2 keeps saying its queue is empty; its packets to 4 take 2 ms
    for k in range(40):
        now = T0 + 0.5 + 0.05 * k
        telemetry(now)
        send(2, report(2, 4, 2_000), now)
        engine.tick(now)
        engine.recompute_now(now)
    router = engine.router
    assert router.flows[(1, 4)].path == [1, 3, 4]
    assert any(r.reason.startswith("cost drift") for r in router.reports)
    assert engine.nodes.node(2).queue_packets == 0  # the model was still told 0
    assert router.counters["hop_reports"] == 40
    assert router.path_delay_s((1, 4), now) < 1e-3  # priced with the measured 2 ms away
