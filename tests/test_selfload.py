"""The load the service's own routes create (mavroute.control.selfload), sans-IO."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mavroute.control.measured import MeasuredDelays
from mavroute.control.nodes import NodeTable
from mavroute.control.recompute import RecomputeJob, dijkstra_learner
from mavroute.control.selfload import (DEFAULT_TAU_S, NO_LOAD, RHO_KNEE, ForwardRates,
                                       LoadPrice, mm1_packets)
from mavroute.geo import LocalFrame
from mavroute.ids import slot
from mavroute.link.events import HopReport, PositionReport, QueueReport
from mavroute.topology import NetworkParams

FRAME = LocalFrame(47.0, 8.0, 100.0)
# Two sources 1 and 5 beside each other, two parallel relays 2 and 3, the destination 4
# (700 m away: no direct link). Relay 2 is nearer both sources, so on equal queues every flow
# goes through 2.
TWINS = {1: (0, 0, 100), 5: (0, 20, 100), 2: (350, 30, 100), 3: (350, -80, 100),
         4: (700, 0, 100)}
PARAMS = NetworkParams(packet_bytes=51_200, cost_model="own_transmission")
T0 = 1_000.0
FLOW_PPS = 70.0
"""Each flow's rate: about 0.4 of a relay's radio time with 51,200-byte packets."""


def swarm(queue_of=None) -> NodeTable:
    nodes = NodeTable(PARAMS)
    for sysid, xyz in TWINS.items():
        nodes.observe_position(PositionReport(sysid, 1, 0, *FRAME.to_geodetic(*xyz)), sysid, T0)
        queued = (queue_of or {}).get(sysid, 0)
        nodes.observe_queue(QueueReport(sysid, 1, queued, PARAMS.packet_bytes), sysid, T0)
    return nodes


def forwarded(rates: ForwardRates, path, pps=FLOW_PPS, seconds=3.0, start=T0 - 3.0):
    """Every hop of ``path`` (sysids) forwards ``pps`` packets a second for ``seconds``."""
    dest = slot(path[-1])
    for k in range(int(pps * seconds)):
        now = start + k / pps
        for a, b in zip(path[:-1], path[1:]):
            rates.observe(slot(a), slot(b), dest, now)


def job(nodes, load, pushed) -> RecomputeJob:
    return RecomputeJob("test", nodes.delay_inputs(T0), {slot(4): [slot(1), slot(5)]}, {},
                        frozenset(), True, dijkstra_learner, load=load, pushed=pushed)


def test_two_flows_leaving_a_busy_relay_split_over_the_twins_instead_of_both_taking_one():
    # both flows are on relay 3 and its queue shows it; relay 2 is idle
    rates = ForwardRates()
    forwarded(rates, [1, 3, 4])
    forwarded(rates, [5, 3, 4])
    load = rates.snapshot(T0)
    nodes = swarm({3: 6})
    pushed = {(1, 4): [1, 3, 4], (5, 4): [5, 3, 4]}
    paper = job(nodes, None, pushed).run().learned
    assert paper[(1, 4)].path == [1, 2, 4] and paper[(5, 4)].path == [5, 2, 4]  # the herd
    priced = job(nodes, load, pushed).run().learned
    relays = {priced[(1, 4)].path[1], priced[(5, 4)].path[1]}
    assert relays == {2, 3}  # one moves, the other stays: priced on the first one's load


def test_a_flow_alone_stays_on_its_relay_its_own_load_is_not_held_against_it():
    rates = ForwardRates()
    forwarded(rates, [1, 2, 4])
    nodes = swarm()  # relay 2 carries it at about 0.4 of its radio time, its queue at 0 now
    one = RecomputeJob("test", nodes.delay_inputs(T0), {slot(4): [slot(1)]}, {}, frozenset(),
                       True, dijkstra_learner, load=rates.snapshot(T0),
                       pushed={(1, 4): [1, 2, 4]})
    assert one.run().learned[(1, 4)].path == [1, 2, 4]


def test_the_price_adds_what_mm1_predicts_and_never_goes_below_the_idle_hop():
    rates = ForwardRates()
    forwarded(rates, [1, 2, 4])
    load = rates.snapshot(T0)
    nodes = swarm()
    inputs = nodes.delay_inputs(T0)
    delay = inputs.intact_delay_s()
    price = LoadPrice(load, inputs, {})
    rate = load.origin_pps(slot(1), slot(4))
    assert rate == pytest.approx(FLOW_PPS * (1 - math.exp(-3.0 / DEFAULT_TAU_S)), rel=0.02)
    assert load.origin_pps(slot(2), slot(4)) == 0.0  # 2 only relays 1's packets
    k = {int(s): n for n, s in enumerate(price.slots.tolist())}
    t25 = price.tx_s[k[slot(5)], k[slot(2)]]
    rho2 = price.rho0[k[slot(2)]]
    assert rho2 == pytest.approx(rate * price.tx_s[k[slot(2)], k[slot(4)]])
    # flow 5 -> 4 (no rate of its own yet) sees 2 as busy as it is: no change
    assert price.priced(delay, slot(5), slot(4)) is delay
    # flow 1 -> 4 has no pushed path here, so its rate is new load wherever it goes
    on = price.priced(delay, slot(1), slot(4))
    t12 = price.tx_s[k[slot(1)], k[slot(2)]]
    rho1 = price.rho0[k[slot(1)]]
    raised = float(mm1_packets(rho1 + rate * t12) - mm1_packets(rho1))
    assert on[slot(1), slot(2)] == pytest.approx(delay[slot(1), slot(2)] + raised * t12)
    # placing it on 1-2-4 loads 2 again; flow 5 is priced on it, up to the tangent past the knee
    price.place(slot(1), slot(4), [slot(1), slot(2), slot(4)])
    assert price.rho[k[slot(2)]] == pytest.approx(min(1.0, 2 * rho2))
    assert t25 > 0
    # an idle relay whose measured load moves away never costs less than its idle hop
    price2 = LoadPrice(load, inputs, {(slot(1), slot(4)): [slot(1), slot(2), slot(4)]})
    price2.place(slot(1), slot(4), [slot(1), slot(3), slot(4)])
    relieved = price2.priced(delay, slot(5), slot(4))
    floor = price2.floor_s[k[slot(2)], k[slot(4)]]
    assert relieved[slot(2), slot(4)] >= floor - 1e-15
    assert relieved[slot(2), slot(4)] <= delay[slot(2), slot(4)]


def test_mm1_grows_past_the_knee_along_its_tangent():
    assert float(mm1_packets(0.0)) == 0.0
    assert float(mm1_packets(0.5)) == pytest.approx(1.0)
    slope = 1 / (1 - RHO_KNEE) ** 2
    assert float(mm1_packets(1.5) - mm1_packets(1.0)) == pytest.approx(0.5 * slope)
    assert float(mm1_packets(-1.0)) == 0.0


def test_the_rate_decays_with_tau_and_memory_is_bounded_with_counted_drops():
    rates = ForwardRates(tau_s=1.0, max_entries=2)
    for k in range(200):
        rates.observe(0, 1, 4, now=k * 0.01)  # 100/s for 2 s
    at_end = rates.rate_pps(0, 1, 4, now=2.0)
    assert at_end == pytest.approx(100 * (1 - math.exp(-2.0)), rel=0.02)
    assert rates.rate_pps(0, 1, 4, now=3.0) == pytest.approx(at_end * math.exp(-1.0), rel=1e-3)
    assert rates.rate_pps(0, 1, 4, now=2.0 + 20) < 1e-6
    rates.observe(2, 3, 4, now=2.0)
    rates.observe(5, 6, 4, now=2.0)  # a third triple while two are live: dropped
    assert rates.drops["rate_table_full"] == 1 and len(rates) == 2
    rates.observe(5, 6, 4, now=30.0)  # the others decayed away: forgotten, room again
    assert rates.drops["rate_table_full"] == 1 and len(rates) == 1
    rates.observe(5, 6, 4, now=math.nan)
    assert rates.drops["rate_bad_time"] == 1
    rates.observe(5, 6, 4, now=29.0)  # out of order: counted at the newest time
    assert rates.rate_pps(5, 6, 4, now=30.0) == pytest.approx(2.0)
    with pytest.raises(ValueError):
        ForwardRates(tau_s=0)


def test_a_liars_rate_is_what_its_accepted_reports_show_and_its_load_at_most_its_radio():
    # a burst of n reports at once is n / tau, never more; the utilisation it claims is capped
    rates = ForwardRates()
    n = 2_000  # the reporter's whole token bucket
    for _ in range(n):
        rates.observe(slot(2), slot(4), slot(4), now=T0)
    assert rates.rate_pps(slot(2), slot(4), slot(4), now=T0) == pytest.approx(n / DEFAULT_TAU_S)
    price = LoadPrice(rates.snapshot(T0), swarm().delay_inputs(T0), {})
    assert price.rho0.max() == 1.0
    # reports the measured delays refuse never reach the rates (the router counts only
    # accepted ones): one from a UAV with no fix is dropped there
    nodes, measured = swarm(), MeasuredDelays()
    assert measured.observe(HopReport(9, 1, 0, 10_000, 4, 2, 0), nodes, T0) is None
    assert measured.drops["hop_unknown_uav"] == 1


def test_the_router_counts_only_accepted_hop_reports_and_off_is_the_papers_eq5():
    from mavroute.control.router import Router, RouterConfig

    nodes = swarm()
    router = Router(nodes, RouterConfig(), flows=[(1, 4)])
    router.receive(HopReport(1, 1, 0, 10_000, 4, 2, 0), 1, T0)  # 1 -> 2 is a link: accepted
    router.receive(HopReport(1, 1, 0, 10_000, 4, 4, 0), 1, T0)  # no link 1 -> 4: refused
    assert router.rates.rate_pps(slot(1), slot(2), slot(4), T0) == pytest.approx(1.0)
    assert len(router.rates) == 1
    assert router.rates.view(T0) == [{"from": 1, "to": 2, "destination": 4, "rate_pps": 1.0}]
    assert router.rates.view(T0 + 10) == []  # decayed below MIN_RATE_PPS
    job_on = router.planner.build_job(T0, list(router.flows.values()), set(), "t", True)
    assert job_on.load is not None and len(job_on.load) == 1
    off = Router(swarm(), RouterConfig(self_load="off"), flows=[(1, 4)])
    job_off = off.planner.build_job(T0, list(off.flows.values()), set(), "t", True)
    assert job_off.load is None
    np.testing.assert_array_equal(job_off.run().delay_s, job_on.run().delay_s)


def test_a_flow_whose_pushed_path_holds_is_placed_where_it_is_when_the_install_keeps_it():
    nodes = swarm()
    inputs = nodes.delay_inputs(T0)
    delay = inputs.intact_delay_s()
    price = LoadPrice(NO_LOAD, inputs, {(slot(1), slot(4)): [slot(1), slot(3), slot(4)],
                                        (slot(5), slot(4)): [slot(5), slot(9), slot(4)]})
    learned = [slot(1), slot(2), slot(4)]
    assert price.kept(delay, slot(1), slot(4), learned) == [slot(1), slot(3), slot(4)]
    assert price.kept(delay, slot(5), slot(4), learned) == learned  # 9 is no UAV: broken
