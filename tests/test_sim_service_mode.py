"""The service's engine as a routing mode of the field world (sim.service_mode.ServiceMode)."""

from __future__ import annotations

import numpy as np
import pytest

from sim.loss import LossModel
from sim.mobility import RandomWaypoint
from mavroute.ids import SERVICE_COMPID, SERVICE_SYSID
from mavroute.link.events import FLAG_UNREACHABLE, RouteNextHop
from sim.routes import RouteTable
from sim.service_mode import ServiceMode
from sim.world import FieldConfig, FieldWorld, FixedLinks, RadioLinks

# A diamond: 0 and 3 are 800 m apart (no link), relays 1 and 2 link them both. Relay 1 is
# nearer the line, so on empty queues the model prefers it.
DIAMOND_M = [[0, 0, 100], [400, 40, 100], [400, -90, 100], [800, 0, 100]]


def diamond_world(mode, seed: int = 1, **config) -> FieldWorld:
    mobility = RandomWaypoint(DIAMOND_M, 0.0, np.random.default_rng(0))
    cfg = FieldConfig(telemetry_period_s=0.2, track_optimum=False, **config)
    return FieldWorld(RadioLinks(mobility, loss=LossModel(enabled=False)), mode, cfg, seed=seed)


def test_model_mode_routes_round_a_relay_its_queue_status_shows_congested():
    mode = ServiceMode("model", flows=[(0, 3), (1, 3)])
    world = diamond_world(mode)
    world.poisson_traffic(300, 2.0, pairs=[(0, 3)])
    world.poisson_traffic(12_000, 2.0, pairs=[(1, 3)])  # relay 1 sends near its capacity
    world.run_until(2.0)
    assert mode.route(0, 3) == [0, 2, 3]
    assert world.counters["delivered"] > 0.8 * world.counters["created"]
    kinds = mode.messages
    assert kinds["fix"] == 4 * 11          # at 0, 0.2, ..., 2.0 s, four UAVs
    assert kinds["queue"] == 4 * 4         # at 0.5, 1, 1.5 and 2 s
    assert kinds["hop_report"] == world.counters["data_hops"]
    assert kinds["push"] > 0 and kinds["flow"] == 0
    assert mode.control_messages == sum(kinds.values())


def test_a_packet_with_no_route_asks_for_a_flow_once_when_the_entry_comes():
    mode = ServiceMode("model")
    world = diamond_world(mode)
    world.send(0, 3, at_s=0.505)
    world.send(0, 3, at_s=0.506)
    world.send(0, 3, at_s=1.5)
    world.run_until(2.0)
    assert mode.messages["flow"] == 1
    assert world.counters["dropped_no_route"] == 2
    assert world.counters["delivered"] == 1


def test_a_uav_whose_entry_never_comes_asks_again_ever_less_often():
    mode = ServiceMode("model")
    world = diamond_world(mode)
    asks = []
    send = mode._send
    mode._send = lambda uav, event, kind: (asks.append(round(world.now_s, 3)) if kind == "flow"
                                           else None, send(uav, event, kind))
    mode.tables[0].accept = lambda msg, t: False  # every push to UAV 0 is lost
    for k in range(31):
        world.send(0, 3, at_s=0.5 + 0.05 * k)
    world.run_until(2.1)
    assert asks == [0.5, 0.7, 1.1, 1.9]  # waits of 0.2, 0.4, 0.8 s
    assert world.counters["delivered"] == 0
    assert mode.engine.count("flow_resends") == 3  # the service answered each ask with it
    # an entry reaches it at last, then its withdrawal: the next packet asks at once, and
    # the waits start again
    for version, hop, flags in ((99, 1, 0), (100, 0, FLAG_UNREACHABLE)):
        entry = RouteNextHop(SERVICE_SYSID, SERVICE_COMPID, 0, version, 0, mode.ids[0], 0,
                             mode.ids[3], 0 if hop == 0 else mode.ids[hop], 2, flags)
        world.call_at(2.1 + 0.05 * (version - 99),
                      lambda t, e=entry: RouteTable.accept(mode.tables[0], e, t))
    for k in range(7):
        world.send(0, 3, at_s=2.12 + 0.05 * k)
    world.run_until(2.45)
    assert asks[4:] == [2.17, 2.37]


def test_service_mode_needs_positions_and_telemetry():
    with pytest.raises(ValueError, match="positions"):
        FieldWorld(FixedLinks(3, [(0, 1), (1, 2)]), ServiceMode())
    mobility = RandomWaypoint(DIAMOND_M, 0.0, np.random.default_rng(0))
    with pytest.raises(ValueError, match="telemetry"):
        FieldWorld(RadioLinks(mobility), ServiceMode())
    with pytest.raises(ValueError, match="learning"):
        ServiceMode("psychic")
    with pytest.raises(ValueError, match="explore"):
        ServiceMode("online", explore=1.5)


def pushed(mode, at: int, destination: int, hops, weights, version: int = 1):
    """Put a ROUTE_NEXT_HOP naming ``hops`` (world indices, primary first) with ``weights``
    in UAV ``at``'s table, as the codec would decode it."""
    from mavroute.ids import SERVICE_COMPID, SERVICE_SYSID
    from mavroute.link.events import RouteNextHop

    ids = mode.ids
    msg = RouteNextHop(SERVICE_SYSID, SERVICE_COMPID, 0, version, 0, ids[at], 0, ids[destination],
                       ids[hops[0]], 2, 0, alternates=tuple(ids[h] for h in hops[1:]),
                       weights=tuple(weights))
    assert mode.tables[at].accept(msg, 0.0)


def test_a_uav_splits_per_packet_by_the_pushed_weights():
    # The service routes no flow here (none given, none asked), so the tables hold only what
    # the test put there: 0 -> 3 over relays 1 and 2, two thirds to relay 2.
    mode = ServiceMode("model", auto_flows=False)
    world = diamond_world(mode, keep_hops=True)
    pushed(mode, 0, 3, (1, 2), (85, 170))
    for relay in (1, 2):
        pushed(mode, relay, 3, (3,), ())
    for k in range(30):
        world.send(0, 3, at_s=0.01 * k)
    world.run_until(1.0)
    first = [h.next_hop for h in world.hops if h.uav == 0]
    assert len(first) == 30 and world.counters["delivered"] == 30
    assert (first.count(1), first.count(2)) == (10, 20)     # exactly, and interleaved:
    assert first[:6] == [2, 1, 2, 2, 1, 2]
    # asking for the provisional hop (as the world does at arrival) does not move the split
    assert mode.provisional_hop(0, 3, 1.0) == 2
    assert [mode.next_hop(0, 3, 1.0) for _ in range(3)] == [2, 1, 2]


def test_a_next_hop_out_of_range_gets_no_packet_while_the_other_one_is_there():
    # Relay 1 is moved out of 0's range; 0 holds (1, 2) with most weight on 1: every packet
    # goes to 2, and none is stranded or held.
    mode = ServiceMode("model", auto_flows=False)
    far = [list(p) for p in DIAMOND_M]
    far[1] = [400, 600, 100]
    mobility = RandomWaypoint(far, 0.0, np.random.default_rng(0))
    world = FieldWorld(RadioLinks(mobility, loss=LossModel(enabled=False)), mode,
                       FieldConfig(telemetry_period_s=0.2, track_optimum=False, keep_hops=True,
                                   route_wait_s=1.0))
    assert not world.links.linked(0, 1)
    pushed(mode, 0, 3, (1, 2), (200, 55))
    pushed(mode, 2, 3, (3,), ())
    for k in range(10):
        world.send(0, 3, at_s=0.01 * k)
    world.run_until(1.0)
    assert {h.next_hop for h in world.hops if h.uav == 0} == {2}
    assert world.counters["delivered"] == 10 and world.counters["held"] == 0
    # with only the out-of-range hop, the packet goes nowhere, as on a single path (at its
    # source it is dropped at once)
    pushed(mode, 0, 3, (1,), (), version=2)
    world.send(0, 3, at_s=1.0)
    world.run_until(1.1)
    assert world.counters["dropped_not_a_neighbour"] == 1


def test_paths_is_checked():
    with pytest.raises(ValueError, match="paths"):
        ServiceMode("model", paths=4)
    with pytest.raises(ValueError, match="paths"):
        ServiceMode("model", paths=0)


def test_a_route_table_keeps_the_next_hop_set_and_its_weights():
    from mavroute.link.events import FLAG_UNREACHABLE, RouteNextHop
    from sim.routes import RouteTable

    def msg(version, next_hop, alternates=(), weights=(), flags=0):
        return RouteNextHop(250, 190, 0, version, 0, 5, 0, 9, next_hop, 2, flags,
                            alternates=alternates, weights=weights)

    table = RouteTable(5)
    assert table.next_hops(9) == ((), ())
    table.accept(msg(1, 7), 0.0)                              # a single-path sender
    assert table.next_hops(9) == ((7,), (255,)) and table.next_hop(9) == 7
    assert table.accept(msg(2, 7, (8,), (55, 200)), 1.0)
    assert table.next_hops(9) == ((7, 8), (55, 200)) and table.next_hop(9) == 7
    assert table.accept(msg(2, 7, (8,), (100, 155)), 1.5)      # weights alone changed
    assert table.next_hops(9) == ((7, 8), (100, 155))
    assert not table.accept(msg(1, 8), 2.0)                   # older: dropped
    table.accept(msg(3, 0, flags=FLAG_UNREACHABLE), 3.0)
    assert table.next_hops(9) == ((), ()) and table.next_hop(9) is None


def test_a_next_hop_out_of_radio_range_is_reported_lost_and_the_flow_moves_off_it():
    # The service believes in links up to 600 m, the radio reaches 500: it routes 0 -> 3 over
    # relay 1 (508 m from 0, on the short side of the diamond), a link that is not there. The
    # packets 0 sends find no neighbour; 0 reports the hop lost (at most every 50 ms), the
    # measured loss prices the link out, and the flow moves to relay 2.
    from mavroute.control.engine import ServiceConfig

    config = ServiceConfig(heartbeat_s=0.0, learn_in_thread=False, o_max_m=600.0)
    mode = ServiceMode("model", flows=[(0, 3)], config=config, auto_flows=False)
    positions = [[0, 0, 100], [505, 60, 100], [400, -90, 100], [800, 0, 100]]
    mobility = RandomWaypoint(positions, 0.0, np.random.default_rng(0))
    world = FieldWorld(RadioLinks(mobility, loss=LossModel(enabled=False)), mode,
                       FieldConfig(telemetry_period_s=0.2, track_optimum=False))
    assert not world.links.linked(0, 1) and world.links.linked(0, 2)
    world.run_until(0.6)
    assert mode.route(0, 3) == [0, 1, 3]                  # the belief: the shorter side
    world.poisson_traffic(200, 3.0, pairs=[(0, 3)])
    world.run_until(3.6)
    assert mode.route(0, 3) == [0, 2, 3]
    assert 0 < mode.unreachable_reports <= 3.0 / 0.05 + 1
    assert mode.unreachable_reports <= mode.messages["hop_report"]
    measured = {(r["from"], r["to"]): r for r in mode.engine.router.measured.view(world.now_s)}
    assert measured[(1, 2)]["lost"] == mode.unreachable_reports
    late = [d for d in world.deliveries if d.created_s > 2.0]
    assert late and all(d.path == (0, 2, 3) for d in late)


def test_a_uav_reports_no_unreachable_hop_when_told_not_to():
    mode = ServiceMode("model", auto_flows=False, unreachable_report_s=None)
    world = diamond_world(mode)
    pushed(mode, 0, 3, (3,), ())                         # 800 m: out of range
    for k in range(5):
        world.send(0, 3, at_s=0.1 * k)
    world.run_until(1.0)
    assert world.counters["dropped_not_a_neighbour"] == 5
    assert mode.unreachable_reports == 0 and mode.messages["hop_report"] == 0
    with pytest.raises(ValueError, match="unreachable_report_s"):
        ServiceMode("model", unreachable_report_s=0)
