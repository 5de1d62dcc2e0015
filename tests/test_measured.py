"""Measured hop delays in the control plane (mavroute.control.measured), by hand and through
the engine: a UAV whose QUEUE_STATUS lies is costed by what its hops measured."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mavroute.channel import SPEED_OF_LIGHT_M_S, shannon_rate_bps
from mavroute.control import measured
from mavroute.control.engine import Engine, ServiceConfig
from mavroute.control.measured import (
    MeasuredCosts,
    MeasuredDelays,
    loss_factor,
    physics_floor_s,
    queue_ceiling_s,
)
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


def test_the_estimate_is_a_trimmed_mean_and_a_link_is_fresh_after_three_reports():
    m = MeasuredDelays()  # trimmed mean of 9, loss weight 0.2, 3 reports, 5 s
    m.record(0, 1, 100e-6, False, now=0.0)
    m.record(0, 1, 200e-6, False, now=1.0)
    assert m.estimate(0, 1).delay_s == pytest.approx(150e-6)  # the mean of two
    assert not m.fresh(0, 1, now=1.0) and len(m.costs(1.0)) == 0
    version = m.version
    m.record(0, 1, 120e-6, False, now=2.0)
    assert m.estimate(0, 1).delay_s == pytest.approx(120e-6)  # three less the extremes
    assert m.fresh(0, 1, now=2.0) and m.version == version + 1  # became fresh
    m.record(0, 1, 0.0, True, now=2.5)  # a loss: no delay sample, loss mean 0.2
    est = m.estimate(0, 1)
    assert (est.samples, est.lost, est.loss) == (3, 1, pytest.approx(0.2))
    assert m.version == version + 1  # the loss factor 1.25 is no 25 % move
    m.record(0, 1, 140e-6, False, now=3.0)  # 130 us: an 8 % move bumps nothing
    assert m.estimate(0, 1).delay_s == pytest.approx(130e-6) and m.version == version + 1
    for _ in range(5):
        m.record(0, 1, 130e-6, False, now=3.0)
    m.record(0, 1, 50e-3, False, now=3.0)  # one outlier is trimmed away: 141 us, no bump
    assert m.estimate(0, 1).delay_s == pytest.approx((140 + 200 + 5 * 130) * 1e-6 / 7)
    assert m.version == version + 1
    for _ in range(5):
        m.record(0, 1, 1e-3, False, now=3.0)  # a majority moves it past +25 %: bumps
    assert m.estimate(0, 1).delay_s == pytest.approx((2 * 130 + 5 * 1000) * 1e-6 / 7)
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


def test_own_transmission_prices_a_measured_senders_other_links_at_its_measured_wait():
    """Under the own_transmission model the queue a measured sender's packets found is a wait
    in seconds, the same whichever hop they take: its other links cost that wait plus their
    own propagation and transmission, not its eta at their rates."""
    params = NetworkParams(cost_model="own_transmission")
    nodes = NodeTable(params)
    fixes(nodes)
    m = MeasuredDelays(min_samples=1)
    m.record(slot(2), slot(4), 2e-3, False, now=T0)
    inputs = nodes.delay_inputs(T0)
    priced = m.costs(T0).apply(inputs.intact_delay_s(), inputs)
    bits = params.packet_bytes * 8

    def own(d):
        return d / SPEED_OF_LIGHT_M_S + bits / shannon_rate_bps(d, params.channel)

    d24, d21 = math.dist(DIAMOND[2], DIAMOND[4]), math.dist(DIAMOND[2], DIAMOND[1])
    wait = 2e-3 - own(d24)
    assert priced[slot(2), slot(4)] == pytest.approx(2e-3)
    assert priced[slot(2), slot(1)] == pytest.approx(wait + own(d21), rel=1e-4)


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


def test_a_delay_below_physics_is_refused_and_one_far_above_the_senders_queue_bounded():
    params = NetworkParams()
    nodes = NodeTable(params)
    fixes(nodes)
    nodes.observe_queue(QueueReport(2, 1, 1, 512), 2, T0)
    d24 = math.dist(DIAMOND[2], DIAMOND[4])
    floor_s, ceiling_s = physics_floor_s(d24, params), queue_ceiling_s(d24, 3, params)
    m = MeasuredDelays()
    # the floor is propagation plus one packet's transmission; 10 % below it is allowed
    assert floor_s == pytest.approx(d24 / SPEED_OF_LIGHT_M_S
                                    + 512 * 8 / shannon_rate_bps(d24, params.channel))
    assert m.observe(report(2, 4, 0), nodes, T0) is None
    assert m.observe(report(2, 4, int(0.8 * floor_s * 1e6)), nodes, T0) is None
    assert m.observe(report(2, 4, math.ceil(0.95 * floor_s * 1e6)), nodes, T0) is not None
    # the ceiling: 4 times its queue (1, under the default 3: the default counts) + 32 packets
    for delay_us in (9_900_000, int(1.1 * ceiling_s * 1e6)):  # recorded at the ceiling
        bounded = m.observe(report(2, 4, delay_us), nodes, T0)
        assert bounded.bounded and bounded.delay_s == pytest.approx(ceiling_s, rel=1e-5)
    within = m.observe(report(2, 4, int(0.99 * ceiling_s * 1e6)), nodes, T0)
    assert not within.bounded and within.delay_s == pytest.approx(0.99 * ceiling_s, rel=1e-3)
    assert m.drops["hop_below_physics"] == 2 and m.bounded["hop_above_queue"] == 2
    assert m.estimate(slot(2), slot(4)).delay_s <= ceiling_s
    # a lost packet has no delay to check
    assert m.observe(report(2, 4, 0, lost=1), nodes, T0) is not None


def test_a_queue_the_sender_reported_lately_raises_its_ceiling_for_ten_seconds():
    params = NetworkParams()
    nodes = NodeTable(params)
    fixes(nodes)
    nodes.observe_queue(QueueReport(2, 1, 400, 512), 2, T0)
    nodes.observe_queue(QueueReport(2, 1, 1, 512), 2, T0 + 1)
    assert nodes.queue_peak(2, T0 + 1) == 400 and nodes.node(2).queue_packets == 1
    m = MeasuredDelays()
    slow = report(2, 4, 20_000)  # 20 ms: about 320 packets ahead
    assert not m.observe(slow, nodes, T0 + 5).bounded
    assert nodes.queue_peak(2, T0 + 12) == 1
    assert m.observe(slow, nodes, T0 + 12).bounded
    assert m.bounded["hop_above_queue"] == 1


def test_one_reporter_is_rate_limited_and_a_liar_loses_weight_with_the_reason():
    nodes = NodeTable(NetworkParams())
    fixes(nodes)
    m = MeasuredDelays(rate_hz=10, burst=20)
    for _ in range(25):
        m.observe(report(2, 4, 100), nodes, T0)
    assert m.drops["hop_rate_limited"] == 5 and m.accepted == 20
    m.observe(report(2, 4, 100), nodes, T0 + 0.1)  # one token back after 0.1 s
    assert m.accepted == 21 and m.drops["hop_rate_limited"] == 5
    assert m.reporter_weight(2) == 1.0 and m.trust_view() == []
    version = m.version
    for k in range(10):  # 3 says its hop to 4 takes nothing
        m.observe(report(3, 4, 0), nodes, T0 + k)
    weight = m.reporter_weight(3)
    assert weight == 0.0 and m.version > version
    (row,) = m.trust_view()
    assert row["uav"] == 3 and row["weight"] == 0.0 and row["implausible"] == {"hop_below_physics": 10}
    assert "10 of its 10 reports implausible" in row["reason"]
    # weight 0: its plausible reports are recorded but make nothing cheaper
    for k in range(3):
        m.observe(report(3, 4, 100), nodes, T0 + 10 + k)
    inputs = nodes.delay_inputs(T0)  # (a later time would expire the fixes)
    model = inputs.intact_delay_s()
    assert m.fresh(slot(3), slot(4), T0 + 13) and m.costs(T0 + 13).weight.tolist() == [0.0]
    np.testing.assert_array_equal(m.costs(T0 + 13).apply(model.copy(), inputs), model)
    for k in range(40):  # plausible reports win its weight back
        m.observe(report(3, 4, 100), nodes, T0 + 14 + k)
    assert m.reporter_weight(3) == 1.0 and m.costs(T0 + 54).weight.tolist() == [1.0]
    assert m.costs(T0 + 54).apply(model.copy(), inputs)[slot(3), slot(4)] == pytest.approx(1e-4)


def test_loss_enters_the_cost_and_a_reporters_weight_bounds_its_move():
    nodes = NodeTable(NetworkParams())
    fixes(nodes)
    inputs = nodes.delay_inputs(T0)
    model = inputs.intact_delay_s()
    m = MeasuredDelays(min_samples=1)
    for _ in range(40):
        m.record(slot(2), slot(4), 0.0, True, now=T0)  # every packet lost, no delay sample
    priced = m.costs(T0).apply(model.copy(), inputs)
    assert priced[slot(2), slot(4)] == pytest.approx(100 * model[slot(2), slot(4)], rel=1e-3)
    t = model[slot(2), slot(4)]
    for measured_s, expected_s in ((t / 2, 0.75 * t), (2e-3, 2e-3)):
        # weight 0.5: a pull-in moves half way, a push-away (bounded by the ceiling) whole
        m = MeasuredDelays(min_samples=1)
        m.record(slot(2), slot(4), measured_s, False, now=T0)
        costs = m.costs(T0)
        half = MeasuredCosts(costs.senders, costs.receivers, costs.delay_s, costs.samples,
                             costs.loss, np.array([0.5]))
        assert half.apply(model.copy(), inputs)[slot(2), slot(4)] == pytest.approx(expected_s)


def test_a_link_the_cross_check_holds_still_prices_its_loss():
    # a few delay samples put the link under the cross-check's hold (delay weight 0); lost
    # reports add no delay sample, so the hold would last while the link is lost
    nodes = NodeTable(NetworkParams())
    fixes(nodes)
    inputs = nodes.delay_inputs(T0)
    model = inputs.intact_delay_s()
    t = model[slot(2), slot(4)]
    m = MeasuredDelays(min_samples=1)
    for _ in range(3):
        m.record(slot(2), slot(4), t, False, now=T0, excess_packets=0.0)
    for _ in range(40):
        m.record(slot(2), slot(4), 0.0, True, now=T0)
    assert m.link_weight(slot(2), slot(4)) == 0.0
    costs = m.costs(T0)
    assert costs.weight.tolist() == [0.0] and costs.loss_weight.tolist() == [1.0]
    priced = costs.apply(model.copy(), inputs)[slot(2), slot(4)]
    assert priced == pytest.approx(t * loss_factor(m.estimate(slot(2), slot(4)).loss))
    assert priced > 50 * t


def test_the_online_learner_learns_the_delay_times_the_loss_factor():
    nodes = NodeTable(NetworkParams())
    fixes(nodes)
    m = MeasuredDelays()
    first = m.observe(report(2, 4, 100), nodes, T0)
    assert m.learning_delay_s(first) == pytest.approx(100e-6)
    lost = m.observe(report(2, 4, 0, lost=1), nodes, T0)  # loss mean 0.2: factor 1.25
    assert m.learning_delay_s(lost) == pytest.approx(125e-6)
    m2 = MeasuredDelays()
    assert m2.learning_delay_s(m2.observe(report(2, 4, 0, lost=1), nodes, T0)) is None


# --- the cross-check: a reporter against its own QUEUE_STATUS and the rest of the swarm ---

def queues(nodes, now, **queue_of):
    for sysid in DIAMOND:
        nodes.observe_queue(QueueReport(sysid, 1, queue_of.get(f"q{sysid}", 0), 512), sysid, now)


def honest_us(sender, next_hop, queue, params=NetworkParams()):
    """The delay of a hop whose packet finds ``queue`` packets ahead (the truth)."""
    d = math.dist(DIAMOND[sender], DIAMOND[next_hop])
    tx = physics_floor_s(d, params) - d / SPEED_OF_LIGHT_M_S
    return round((d / SPEED_OF_LIGHT_M_S + (queue + 1) * tx) * 1e6)


def crosschecked(lie_us=None, slow_us=None, bias=0, congested=0):
    """A swarm of four reporters, each with queue 6 in its QUEUE_STATUS, for 4 s: 1, 3 and 4
    report their hops at that queue (less ``bias`` packets after the first 2 s, plus
    ``congested``); 2 at ``lie_us`` or ``slow_us``, or as they do without ``congested``."""
    nodes = NodeTable(NetworkParams())
    m = MeasuredDelays()
    hops = {1: 2, 3: 4, 4: 3}
    for k in range(40):
        now = T0 + 0.1 * k
        fixes(nodes, now)
        queues(nodes, now, q1=6, q2=6, q3=6, q4=6)
        ahead = 6 - (bias if k >= 20 else 0)
        for sender, hop in hops.items():
            m.observe(report(sender, hop, honest_us(sender, hop, ahead + congested)), nodes, now)
        m.observe(report(2, 4, lie_us or slow_us or honest_us(2, 4, ahead)), nodes, now)
    return m, nodes, now


def test_a_reporter_faster_than_its_own_queue_status_loses_its_weight_with_the_reason():
    floor_us = math.ceil(physics_floor_s(math.dist(DIAMOND[2], DIAMOND[4]), NetworkParams()) * 1e6)
    m, nodes, now = crosschecked(lie_us=floor_us)  # plausible, but an idle queue, not 6
    assert m.drops["hop_below_physics"] == 0
    assert m.reporter_weight(2) == 0.0
    assert [m.reporter_weight(s) for s in (1, 3, 4)] == [1.0, 1.0, 1.0]
    (row,) = m.trust_view()
    assert row["uav"] == 2 and row["implausible"]["hop_out_of_line"] > 0
    assert row["crosscheck"]["link"] == 4
    assert row["crosscheck"]["excess_packets"] == pytest.approx(-6, abs=0.01)
    assert row["crosscheck"]["swarm_packets"] == pytest.approx(0, abs=0.01)
    assert "out of line with the rest" in row["reason"]
    # its pull-in moves nothing; the honest reporters' links are priced as measured
    inputs = nodes.delay_inputs(now)
    model = inputs.intact_delay_s()
    priced = m.costs(now).apply(model.copy(), inputs)
    assert priced[slot(2), slot(4)] == pytest.approx(model[slot(2), slot(4)])


def test_a_bias_every_reporter_shares_is_no_ones_fault_and_slow_hops_are_not_held_against():
    # from 2 s on, every UAV's hops 3 packets faster than its QUEUE_STATUS (a radio faster
    # than the model's): judged alone, each would be out of line (the tolerance is 2.5)
    m, _, _ = crosschecked(bias=3)
    assert [m.reporter_weight(s) for s in (1, 2, 3, 4)] == [1.0] * 4 and m.trust_view() == []
    # 2's hops 30 packets slower than its QUEUE_STATUS: congestion, bounded, not a lie
    m, _, _ = crosschecked(slow_us=honest_us(2, 4, 36))
    assert m.reporter_weight(2) == 1.0 and m.trust_view() == []


def test_an_honest_reporter_is_not_out_of_line_with_a_congested_swarm(monkeypatch):
    # 1 and 3 are congested: their hops find 30 packets more than they reported; 2's hops
    # match its QUEUE_STATUS, which is honest, not 30 packets short of the rest (two peers
    # make the swarm reference here: 4's reports are to itself, dropped)
    monkeypatch.setattr(measured, "CROSSCHECK_PEERS", 2)
    m, _, now = crosschecked(congested=30)
    assert m.reference(now, exclude=2)[0] == pytest.approx(30, abs=0.01)
    assert [m.reporter_weight(s) for s in (1, 2, 3, 4)] == [1.0] * 4 and m.trust_view() == []


def test_a_reporter_whose_queue_grows_is_judged_on_what_its_packets_may_have_found():
    # 2's queue grows by 400 packets a second; each hop report measures a packet that
    # joined the queue 1.5 s before (the report lags the queue): honest, not a sinkhole
    nodes, m = NodeTable(NetworkParams()), MeasuredDelays()
    for k in range(40):
        now = T0 + 0.1 * k
        fixes(nodes, now)
        queues(nodes, now, q2=6 + 40 * k)
        m.observe(report(2, 4, honest_us(2, 4, 6 + 40 * max(0, k - 15))), nodes, now)
    assert nodes.queue_trough(2, now) == 6 + 40 * 19  # the lowest in effect in the last 2 s
    assert m.reporter_weight(2) == 1.0 and m.trust_view() == []


def test_a_few_reports_at_a_time_are_never_a_pull_in_and_the_weight_is_regained_slowly():
    nodes = NodeTable(NetworkParams())
    m = MeasuredDelays()
    floor_us = math.ceil(physics_floor_s(math.dist(DIAMOND[2], DIAMOND[4]), NetworkParams()) * 1e6)
    for k in range(7):  # 7 reports: fresh, not judged yet, so no cheaper
        fixes(nodes, T0)
        queues(nodes, T0 + 0.1 * k, q2=6)
        assert m.observe(report(2, 4, floor_us), nodes, T0 + 0.1 * k).weight == 0.0
    assert m.fresh(slot(2), slot(4), T0 + 1) and m.costs(T0 + 1).weight.tolist() == [0.0]
    queues(nodes, T0 + 0.8, q2=6)
    m.observe(report(2, 4, floor_us), nodes, T0 + 0.8)  # the 8th is judged
    assert m.reporter_weight(2) == 0.0
    # honest from now on (its hops at its queue): back by at most 0.1 a second
    weights = []
    for k in range(1, 121):
        now = T0 + 0.8 + 0.1 * k
        fixes(nodes, now)
        queues(nodes, now, q2=6)
        m.observe(report(2, 4, honest_us(2, 4, 6)), nodes, now)
        weights.append(m.reporter_weight(2))
    assert max(weights[:40]) <= 0.41 and weights[-1] == 1.0  # 4 s: at most 0.4 back


# --- the sender's packet length: one packet is one of its own --------------------------------

def tx_us(sender, next_hop, packet_bytes):
    """One ``packet_bytes`` packet's transmission on ``sender -> next_hop``, microseconds."""
    d = math.dist(DIAMOND[sender], DIAMOND[next_hop])
    return packet_bytes * 8 / shannon_rate_bps(d, NetworkParams().channel) * 1e6


def test_physics_and_the_queue_are_counted_in_the_senders_own_packets():
    """The floor, the ceiling and the cross-check's packets ahead use the packet length the
    sender's QUEUE_STATUS reports, not the model's 512 B."""
    nodes = NodeTable(NetworkParams())
    fixes(nodes)
    nodes.observe_queue(QueueReport(2, 1, 0, 51_200), 2, T0)  # idle, 51,200-B packets
    nodes.observe_queue(QueueReport(3, 1, 0, 100), 3, T0)  # idle, 100-B packets
    prop_us = math.dist(DIAMOND[2], DIAMOND[4]) / SPEED_OF_LIGHT_M_S * 1e6
    m = MeasuredDelays()
    # 2's own packet takes 100 times a 512-B transmission: the truth, in line with queue 0
    own = m.observe(report(2, 4, round(prop_us + tx_us(2, 4, 51_200))), nodes, T0)
    assert own is not None and not own.bounded
    assert own.excess_packets == pytest.approx(0.0, abs=0.01)
    # half of one such packet is below physics; 10 of them ahead (queue 0, default 3 counts:
    # ceiling 4 x 3 + 32 packets) are slow, not bounded
    assert m.observe(report(2, 4, round(prop_us + tx_us(2, 4, 25_600))), nodes, T0) is None
    assert m.drops["hop_below_physics"] == 1
    slow = m.observe(report(2, 4, round(prop_us + 11 * tx_us(2, 4, 51_200))), nodes, T0)
    assert not slow.bounded and slow.excess_packets == pytest.approx(10.0, abs=0.01)
    # 3's 100-B packet is faster than a 512-B one, and honest
    prop_us = math.dist(DIAMOND[3], DIAMOND[4]) / SPEED_OF_LIGHT_M_S * 1e6
    small = m.observe(report(3, 4, math.ceil(prop_us + tx_us(3, 4, 100))), nodes, T0)
    assert small is not None and small.excess_packets == pytest.approx(0.0, abs=0.1)
    assert m.drops["hop_below_physics"] == 1
