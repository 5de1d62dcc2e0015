"""Forwarding along the UAVs' own tables, loop detection and measurement (sim/traffic.py)."""

import numpy as np
import pytest

from mavroute.delay import path_delay_s
from mavroute.ids import SERVICE_COMPID as COMPID, SERVICE_SYSID as SYSID
from mavroute.link.events import FLAG_RECOVERED, FLAG_UNREACHABLE, RouteNextHop
from mavroute.optimum import optimal_route
from mavroute.topology import build_topology
from sim.routes import RouteTable, follow_tables
from sim.traffic import FlowMeter, Outcome, forward

# A diamond: 1-2-4 and 1-3-4 with 361 m hops; 1-4 (600 m) is out of range. 3 queues longest.
DIAMOND = dict(ids=[1, 2, 3, 4],
               positions_m=[[0, 0, 130], [300, 200, 130], [300, -200, 130], [600, 0, 130]],
               queue_packets=[1, 1, 5, 1])


def truth(**kw):
    return build_topology(**{**DIAMOND, **kw})


def tables_for(*hops, destination=4, version=1, flags=0, received_s=0.0):
    """Tables with ``(at, next_hop)`` entries for ``destination``."""
    t = {i: RouteTable(i) for i in DIAMOND["ids"]}
    for at, nh in hops:
        t[at].accept(RouteNextHop(SYSID, COMPID, 0, version, 0, at, 0, destination, nh, 1, flags),
                     received_s)
    return t


def test_diamond_has_the_links_the_tests_assume():
    topo = truth()
    linked = {(topo.ids[i], topo.ids[j]) for i, j in zip(*np.nonzero(topo.links))}
    assert {(1, 2), (2, 4), (1, 3), (3, 4)} <= linked
    assert (1, 4) not in linked


def test_packet_follows_each_uavs_own_table_and_costs_eq6():
    topo = truth()
    trip = forward(tables_for((1, 2), (2, 4)), topo, 1, 4)
    assert trip.outcome is Outcome.DELIVERED
    assert trip.path == (1, 2, 4)
    assert trip.delay_s == pytest.approx(path_delay_s(topo.delay_s, topo.indices([1, 2, 4])))


def test_missing_entry_is_no_route():
    trip = forward(tables_for((1, 2)), truth(), 1, 4)
    assert trip.outcome is Outcome.NO_ROUTE and trip.path == (1, 2)


def test_unreachable_entry_is_no_route():
    t = tables_for((1, 0), flags=FLAG_UNREACHABLE)
    assert forward(t, truth(), 1, 4).outcome is Outcome.NO_ROUTE


def test_hop_to_a_destroyed_uav_is_lost():
    trip = forward(tables_for((1, 2), (2, 4)), truth().with_attacked([2]), 1, 4)
    assert trip.outcome is Outcome.LINK_DOWN and trip.path == (1, 2)


def test_hop_out_of_radio_range_is_lost():
    trip = forward(tables_for((1, 4)), truth(), 1, 4)   # 600 m > O_max
    assert trip.outcome is Outcome.LINK_DOWN


def test_tables_pointing_in_a_circle_are_a_counted_loop():
    t = tables_for((1, 2), (2, 1))
    trip = forward(t, truth(), 1, 4, ttl=8)
    assert trip.outcome is Outcome.LOOP
    assert len(trip.path) == 9            # ttl hops, then dropped
    assert follow_tables(t, 1, 4).loop


def test_ttl_shorter_than_the_path_drops_the_packet():
    assert forward(tables_for((1, 2), (2, 4)), truth(), 1, 4, ttl=1).outcome is Outcome.LOOP
    assert forward(tables_for((1, 2), (2, 4)), truth(), 1, 4, ttl=2).outcome is Outcome.DELIVERED


def test_meter_counts_delivery_ratio_per_phase():
    topo, meter = truth(), FlowMeter()
    good, broken = tables_for((1, 2), (2, 4)), tables_for((1, 2))
    for _ in range(3):
        meter.send("before", good, topo, (1, 4))
    meter.send("before", broken, topo, (1, 4))
    meter.send("after", good, topo.with_attacked([2]), (1, 4))
    before, after = meter.phase((1, 4), "before"), meter.phase((1, 4), "after")
    assert before.sent == 4 and before.delivered == 3 and before.delivery_ratio == 0.75
    assert before.outcomes[Outcome.NO_ROUTE] == 1
    assert after.delivery_ratio == 0.0 and after.outcomes[Outcome.LINK_DOWN] == 1
    assert meter.total("before").sent == 4


def test_meter_sets_the_delivered_delay_beside_the_dijkstra_optimum():
    topo, meter = truth(), FlowMeter()
    optimum = optimal_route(topo.delay_s, topo.index(1), topo.index(4))
    assert topo.node_ids(optimum.path) == [1, 2, 4]   # 3 has the longer queue
    meter.send("before", tables_for((1, 2), (2, 4)), topo, (1, 4))
    meter.send("before", tables_for((1, 3), (3, 4)), topo, (1, 4))
    s = meter.phase((1, 4), "before")
    assert s.optimal_delays_s == pytest.approx([optimum.delay_s] * 2)
    assert s.delays_s[0] == pytest.approx(optimum.delay_s)
    assert s.delays_s[1] > optimum.delay_s
    assert s.mean_gap == pytest.approx((s.delays_s[1] / optimum.delay_s - 1) / 2)
    assert s.last_path == (1, 3, 4)
    doc = s.to_json()
    assert doc["delivered"] == 2 and doc["last_path"] == [1, 3, 4] and doc["lost"] == {}


def test_older_route_version_is_dropped():
    t = RouteTable(1)
    assert t.accept(RouteNextHop(SYSID, COMPID, 0, 5, 0, 1, 0, 4, 2, 2, 0), 1.0)
    assert not t.accept(RouteNextHop(SYSID, COMPID, 0, 4, 0, 1, 0, 4, 3, 2, 0), 2.0)
    assert t.next_hop(4) == 2 and t.dropped_old == 1
    assert t.accept(RouteNextHop(SYSID, COMPID, 0, 6, 0, 1, 0, 4, 3, 2, FLAG_RECOVERED), 3.0)
    assert t.next_hop(4) == 3 and t.entry(4).recovered


def test_refresh_of_the_same_version_keeps_the_first_arrival_time():
    t = RouteTable(1)
    t.accept(RouteNextHop(SYSID, COMPID, 0, 5, 0, 1, 0, 4, 2, 2, 0), 1.0)
    assert not t.accept(RouteNextHop(SYSID, COMPID, 0, 5, 0, 1, 0, 4, 2, 2, 0), 9.0)
    assert t.entry(4).received_s == 1.0


def test_tables_are_per_destination():
    t = RouteTable(1)
    t.accept(RouteNextHop(SYSID, COMPID, 0, 5, 0, 1, 0, 4, 2, 2, 0), 1.0)
    t.accept(RouteNextHop(SYSID, COMPID, 0, 1, 0, 1, 0, 3, 3, 1, 0), 1.0)  # lower version, other dest
    assert (t.next_hop(4), t.next_hop(3), t.next_hop(2)) == (2, 3, None)
