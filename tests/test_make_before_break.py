"""Make-before-break route updates (issue 22 item 2), over the sans-IO router and engine.

A reroute pushes the new path nearest the destination first; a UAV that left the path keeps a
loop-free entry until its queue can have drained, then is withdrawn; a removed flow's entries
are withdrawn at once.
"""

import numpy as np
import pytest
from handplaced import FRAME, GCS, GCS_ADDR, LAYOUT, QUEUES, T0, addr, make_router, position

from mavroute.control.engine import Engine, ServiceConfig
from mavroute.control.view import state_view
from mavroute.link.codec import Codec
from mavroute.control.tables import DRAIN_KEEP_RATIO, DRAIN_MARGIN_S, NextHopTables, drain_bound_s
from mavroute.ids import MAX_UAV_SYSID, slot
from mavroute.link.events import (FLAG_UNREACHABLE, AttackNotice, PositionReport, QueueReport,
                                  RouteUpdate)
from mavroute.topology import build_topology

CONGESTED = {**QUEUES, 3: 100}
"""Relay 3's queue grows: 1 -> 5 moves from 1-3-4-5 to 1-2-4-5, and 3 still links to 4."""


def updates(out):
    return [o.event for o in out if isinstance(o.event, RouteUpdate)]


def chain(router, source, destination):
    """Follow the pushed next hops from ``source``; fails on a loop or a dead end."""
    hops, path = router.next_hops(destination), [source]
    while path[-1] != destination:
        nxt = hops.get(path[-1], 0)
        assert nxt != 0 and nxt not in path, f"no loop-free way on from {path}"
        path.append(nxt)
    return path


def hop_delay_s(sender, receiver, queues):
    ids = list(LAYOUT)
    topo = build_topology(ids, list(LAYOUT.values()), [queues[i] for i in ids])
    return float(topo.delay_s[topo.index(sender), topo.index(receiver)])


def telemetry(sysid, queue):
    """One datagram with the UAV's fix and queue, as its own codec sends them."""
    codec = Codec(sysid, 1)
    lat, lon, alt = FRAME.to_geodetic(*LAYOUT[sysid])
    return (codec.encode(PositionReport(sysid, 1, 0, lat, lon, alt))
            + codec.encode(QueueReport(sysid, 1, queue, 512)))


def rerouted(now):
    """A router on 1 -> 5 whose relay 3 congested at ``now``; the reroute's updates."""
    router = make_router(flows=((1, 5),), algorithm="dijkstra", drift_check_s=1.0)
    first = updates(router.recompute_now(T0))
    assert [u.target_system for u in first] == [4, 3, 1]  # from the destination backwards
    router.receive(QueueReport(3, 1, 100, 512), addr(3), now)
    router.tick(now)
    return router, updates(router.recompute_now(now))


def test_a_uav_that_left_the_path_keeps_a_loop_free_entry_until_its_queue_drained():
    now = T0 + 2.0
    router, pushed = rerouted(now)
    assert chain(router, 1, 5) == [1, 2, 4, 5]
    assert [u.target_system for u in pushed] == [4, 2, 1]  # nearest the destination first
    assert all(u.next_hop for u in pushed)  # nothing withdrawn yet
    assert chain(router, 3, 5) == [3, 4, 5]  # 3 still forwards what it holds, into the tree
    assert router.counters["drain_kept"] == 1 and router.counters["withdrawals"] == 0
    until = now + drain_bound_s(hop_delay_s(3, 4, CONGESTED))
    assert router.next_deadline_s() <= until
    assert router.tables.next_drain_s() == pytest.approx(until, abs=1e-6)
    assert not [u for u in updates(router.tick(until - 0.01)) if u.next_hop == 0]
    assert router.next_hops(5)[3] == 4
    [w] = [u for u in updates(router.tick(until)) if u.next_hop == 0]
    assert (w.target_system, w.destination, w.flags) == (3, 5, FLAG_UNREACHABLE)
    assert 3 not in router.next_hops(5) and chain(router, 1, 5) == [1, 2, 4, 5]
    assert router.counters["drain_withdrawn"] == 1 and router.tables.next_drain_s() is None
    assert w in router.tables.withdrawals()  # re-sent by the next refreshes, like any withdrawal


def test_a_draining_uav_whose_next_hop_is_destroyed_is_withdrawn_at_the_recovery():
    now = T0 + 2.0
    router, _ = rerouted(now)
    router.receive(QueueReport(3, 1, 100, 512), addr(3), now)
    router.receive(AttackNotice(GCS, 190, 0, 1, 4, 1, False), GCS_ADDR, now + 0.1)
    out = updates(router.recompute_now(now + 0.1))
    assert (3, 0) in {(u.target_system, u.next_hop) for u in out}  # 5 is out of its reach
    assert router.counters["drain_withdrawn"] == 1


def test_a_draining_uav_whose_link_breaks_is_pointed_into_the_tree_again():
    now = T0 + 2.0
    router, _ = rerouted(now)
    assert router.next_hops(5)[3] == 4  # 3 drains through 4, off every pushed path
    # 3 flies out of 4's range; its only link left is to 1, which is on the route
    router.receive(position(3, (-100, -250, 100)), addr(3), now + 0.1)
    for t in (now + 0.1, now + 0.35):
        router.tick(t)
        router.recompute_now(t)
    assert router.next_hops(5)[3] == 1
    assert chain(router, 3, 5) == [3, 1, 2, 4, 5] and chain(router, 1, 5) == [1, 2, 4, 5]


def test_a_removed_flow_is_withdrawn_at_once_draining_uavs_too():
    now = T0 + 2.0
    router, _ = rerouted(now)
    assert router.remove_flow(1, 5)
    gone = updates(router.tick(now + 0.01))
    assert {(u.target_system, u.next_hop, u.flags) for u in gone} == {
        (1, 0, FLAG_UNREACHABLE), (2, 0, FLAG_UNREACHABLE), (4, 0, FLAG_UNREACHABLE),
        (3, 0, FLAG_UNREACHABLE)}
    assert router.next_hops(5) == {} and router.tables.next_drain_s() is None
    assert router.counters["drain_withdrawn"] == 0


def test_the_engine_ticks_at_the_drain_deadline_and_api_state_counts_it():
    engine = Engine(ServiceConfig(origin=FRAME, flows=((1, 5),), debounce_s=0.2,
                                  algorithm="dijkstra", drift_check_s=1.0), clock=lambda: T0)
    for s in LAYOUT:
        engine.receive(telemetry(s, QUEUES[s]), addr(s), T0)
    engine.recompute_now(T0)
    now = T0 + 2.0
    engine.receive(telemetry(3, 100), addr(3), now)
    engine.tick(now)
    pushed = updates(engine.recompute_now(now).messages)
    assert pushed and all(u.next_hop for u in pushed)
    until = engine.router.tables.next_drain_s()  # the service prices its own hop too
    assert until > now + DRAIN_MARGIN_S and engine.next_deadline_s() <= until
    assert (3, 4) in engine.router.next_hops(5).items()
    out = engine.tick(until)
    assert (3, 0) in {(u.target_system, u.next_hop) for u in updates(out.messages)}
    counters = state_view(engine, until)["counters"]
    assert counters["drain_kept"] == 1 and counters["drain_withdrawn"] == 1


def _drain_after_reroute(delay_3_4_s):
    """Tables of 1 -> 5 moved from 1-3-4-5 to 1-2-4-5 on a delay matrix where 3 -> 4 costs
    ``delay_3_4_s`` and 3 -> 2 one millisecond: 3's entry while it drains."""
    delay = np.full((MAX_UAV_SYSID, MAX_UAV_SYSID), np.inf)
    for (i, j), d in {(1, 3): 1e-3, (3, 4): 1e-3, (4, 5): 1e-3, (1, 2): 1e-3,
                      (2, 4): 1e-3, (3, 2): 1e-3}.items():
        delay[slot(i), slot(j)] = d
    tables = NextHopTables()
    tables.install(5, (), [(1, [1, 3, 4, 5], 0)], delay, set(), 0, now=0.0)
    delay[slot(3), slot(4)] = delay_3_4_s
    tables.install(5, (), [(1, [1, 2, 4, 5], 0)], delay, set(), 0, now=1.0)
    return tables.table(5)[3]


def test_a_draining_uav_keeps_its_next_hop_unless_the_hop_is_priced_far_above_the_best():
    # 3 -> 4 -> 5 costs 2 ms, 3 -> 2 -> 4 -> 5 costs 3 ms: the old hop stays (no push)
    assert _drain_after_reroute(1e-3).next_hop == 4
    # within the keep ratio of the best (3 ms) it stays too
    assert _drain_after_reroute(3e-3 * (1 + DRAIN_KEEP_RATIO) - 1.001e-3).next_hop == 4
    # 3 -> 4 priced up a hundredfold by its measured loss (a link out of radio range): 3
    # drains through 2 instead, still loop-free into the tree
    moved = _drain_after_reroute(0.1)
    assert (moved.next_hop, moved.hops_to_go) == (2, 3)
