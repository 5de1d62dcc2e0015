"""The simulated swarm's UAVs split per packet by the weights of ROUTE_NEXT_HOP's extension."""

from collections import Counter

from mavroute.control.multipath import Splitter
from mavroute.ids import SERVICE_COMPID as COMPID, SERVICE_SYSID as SYSID
from mavroute.link.events import RouteNextHop
from mavroute.topology import build_topology
from sim.routes import RouteTable
from sim.traffic import FlowMeter, Outcome, forward

DIAMOND = build_topology([1, 2, 3, 4], [[0, 0, 0], [300, 200, 0], [300, -200, 0], [600, 0, 0]],
                         [1, 1, 1, 1])


def tables(alternates=(3,), weights=(170, 85)):
    t = {i: RouteTable(i) for i in (1, 2, 3, 4)}
    t[1].accept(RouteNextHop(SYSID, COMPID, 0, 1, 0, 1, 0, 4, 2, 2, 0, False, alternates,
                             weights), 0.0)
    for relay in (2, 3):
        t[relay].accept(RouteNextHop(SYSID, COMPID, 0, 1, 0, relay, 0, 4, 4, 1, 0), 0.0)
    return t


def test_packets_take_each_next_hop_in_proportion_to_its_weight():
    t, splitters = tables(), {i: Splitter() for i in (1, 2, 3, 4)}
    paths = Counter(forward(t, DIAMOND, 1, 4, splitters=splitters).path for _ in range(255))
    assert paths == {(1, 2, 4): 170, (1, 3, 4): 85}


def test_without_a_splitter_a_uav_uses_the_primary_like_an_old_receiver():
    t = tables()
    assert {forward(t, DIAMOND, 1, 4).path for _ in range(10)} == {(1, 2, 4)}


def test_a_next_hop_out_of_range_gets_no_packet_while_another_is_live():
    t, splitters = tables(), {i: Splitter() for i in (1, 2, 3, 4)}
    meter = FlowMeter()
    for _ in range(20):
        meter.send("after", t, DIAMOND.with_attacked([3]), (1, 4), splitters=splitters)
    stats = meter.phase((1, 4), "after")
    assert stats.outcomes == {Outcome.DELIVERED: 20} and stats.last_path == (1, 2, 4)
