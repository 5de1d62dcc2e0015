"""The service's multipath (``--paths``) over the sans-IO router: next-hop sets and weights.

The hand-placed swarm routes 1 -> 5 over 1-3-4-5 (relay 3's queue is 1 packet, 2's is 5).
When 3's queue grows to 6 packets the path stays within the drift band, but the marginal
delay through 3 exceeds the one through 2, so each drift check moves a step of UAV 1's
traffic to 2.
"""

import pytest
from handplaced import QUEUES, T0, addr, feed, make_router, position

from mavroute.control.engine import Engine, ServiceConfig
from mavroute.control.view import render_metrics, state_view
from mavroute.link.codec import Codec
from mavroute.link.events import QueueReport, RouteUpdate, route_version_older
from mavroute.control.multipath import MAX_SHIFT

LOADED = {**QUEUES, 3: 6}


def updates(out):
    return [o.event for o in out if isinstance(o.event, RouteUpdate)]


def tick_pushes(router, now):
    """The new updates a tick pushes (a weight step's), not its refreshes and repeats."""
    before = router.route_version
    return [u for u in updates(router.tick(now)) if route_version_older(before, u.route_version)]


def drift_checks(router, queues, checks, start=T0, every_s=1.5):
    """Report ``queues`` and run a drift check ``checks`` times; the updates of each."""
    pushed = []
    for k in range(1, checks + 1):
        now = start + every_s * k
        feed(router, now, queues=queues)
        ticked = tick_pushes(router, now)  # a step on the last delays, or a drift check asked
        pushed.append(ticked + updates(router.recompute_now(now)))
    return pushed, now


def hops_of(u: RouteUpdate):
    return (u.next_hop, *u.alternates) if u.next_hop else ()


def assert_loop_free_and_complete(router, destination):
    """Every hop of every entry leads to the destination or to a UAV with an entry, and the
    union of all the hops has no cycle."""
    table = router.table(destination)
    for target, u in table.items():
        for hop in hops_of(u):
            assert hop == destination or hop in table, (target, hop)
    state = {}  # 1 on the stack, 2 done

    def visit(node):
        assert state.get(node) != 1, f"a loop through {node}"
        if state.get(node) == 2 or node == destination:
            return
        state[node] = 1
        for hop in hops_of(table[node]):
            visit(hop)
        state[node] = 2

    for target in table:
        visit(target)


def test_at_rest_two_paths_push_what_one_path_pushes_byte_for_byte():
    single = make_router(algorithm="dijkstra", paths=1)
    multi = make_router(algorithm="dijkstra", paths=2)
    a, b = updates(single.recompute_now(T0)), updates(multi.recompute_now(T0))
    assert a == b and all(not u.alternates and not u.weights for u in b)
    one, two = Codec(245, 191), Codec(245, 191)
    assert [one.encode(u) for u in a] == [two.encode(u) for u in b]


def test_a_growing_relay_queue_moves_traffic_in_steps_over_a_loop_free_dag():
    router = make_router(algorithm="dijkstra", drift_check_s=1.0)
    router.recompute_now(T0)
    first = router.route_version
    pushed, _ = drift_checks(router, LOADED, 3)
    assert [[u.target_system for u in p] for p in pushed] == [[2, 1], [1], [1]]
    one = [u for p in pushed for u in p if u.target_system == 1]
    assert [(u.next_hop, u.alternates, u.weights) for u in one] == [
        (3, (2,), (255 - k * MAX_SHIFT, k * MAX_SHIFT)) for k in (1, 2, 3)]
    assert router.table(5)[2].next_hop == 4  # 2 got its entry in the same push
    assert router.route_version == first + 3  # each moving step is a new version
    assert router.counters["rebalances"] == 3 and router.counters["drift_recomputes"] == 0
    assert router.flows[(1, 5)].path == [1, 3, 4, 5]  # the learner's path stays the primary
    assert_loop_free_and_complete(router, 5)


def test_weights_return_to_the_primary_when_the_queue_drains():
    router = make_router(algorithm="dijkstra", drift_check_s=1.0)
    router.recompute_now(T0)
    _, now = drift_checks(router, LOADED, 2)
    assert router.table(5)[1].weights == (255 - 2 * MAX_SHIFT, 2 * MAX_SHIFT)
    pushed, now = drift_checks(router, QUEUES, 4, start=now)
    assert router.table(5)[1].alternates == () and router.table(5)[1].weights == ()
    assert pushed[-1] == []  # settled: nothing more to push
    # UAV 2 is on no path nor split any more: it drains, then is withdrawn
    assert 2 not in router.table(5) or router.tables.next_drain_s() is not None
    assert_loop_free_and_complete(router, 5)


def test_the_steps_go_on_while_the_weights_move_and_stop_once_settled():
    router = make_router(algorithm="dijkstra", drift_check_s=1.0)
    router.recompute_now(T0)
    now = T0 + 1.5
    feed(router, now, queues=LOADED)
    router.tick(now)
    assert updates(router.recompute_now(now))  # the load moved: a drift check, then a step
    assert router.counters["drift_checks"] == 1
    # nothing changes from here on; the next step still comes, a second later, on the same
    # delays (no drift check: the load did not move)
    assert router.next_deadline_s() <= now + 1.0 + 1e-9
    (u,) = [u for u in tick_pushes(router, now + 1.0) if u.target_system == 1]
    assert u.weights == (255 - 2 * MAX_SHIFT, 2 * MAX_SHIFT)
    assert router.counters["drift_checks"] == 1 and router.start_recompute(now + 1.0) is None
    for k in range(2, 30):  # until all moved (16 steps), then nothing more is due
        router.tick(now + k)
    assert router.table(5)[1].weights == (0, 255)
    assert router.installer.next_step_s() is None
    assert tick_pushes(router, now + 40) == []


LADDER = {1: (0, 0, 100), 2: (300, 270, 100), 3: (300, -270, 100), 6: (600, 270, 100),
          7: (600, -270, 100), 5: (900, 0, 100)}
"""Two ways from 1 to 5, 1-2-6-5 and 1-3-7-5, and no link across."""
UNEVEN = {1: 3, 2: 1, 6: 6, 3: 4, 7: 4, 5: 3}
"""1-2-6-5 waits 7 packets, 1-3-7-5 8: the learner's is the first; but one more packet a
second costs 1 + 36 there (M/M/1 marginal delays, in packet times) and 16 + 16 on the other."""


def test_a_swarm_uneven_from_the_start_splits_at_the_drift_check_after_the_install():
    router = make_router(layout=LADDER, queues=UNEVEN, algorithm="dijkstra", drift_check_s=1.0)
    router.recompute_now(T0)
    assert router.flows[(1, 5)].path == [1, 2, 6, 5] and not router.table(5)[1].alternates
    assert router.next_deadline_s() <= T0 + 1.0 + 1e-9  # though no cost changes
    pushed = tick_pushes(router, T0 + 1.0)  # on the install's delays
    assert router.counters["drift_checks"] == 0
    assert [u.target_system for u in pushed] == [7, 3, 1]  # those ahead first
    assert pushed[-1].alternates == (3,) and pushed[-1].weights[1] > 0
    assert_loop_free_and_complete(router, 5)


def test_a_split_whose_other_way_loses_a_link_is_drawn_again_without_it():
    router = make_router(layout=LADDER, queues=UNEVEN, algorithm="dijkstra", drift_check_s=1.0)
    router.recompute_now(T0)
    tick_pushes(router, T0 + 1.0)
    assert router.table(5)[1].alternates == (3,) and router.table(5)[7].next_hop == 5
    # 7 flies out of 5's range: the split's other way 1-3-7-5 is gone, the route 1-2-6-5 is not
    router.receive(position(7, (600, -500, 100)), addr(7), T0 + 1.1)
    for now in (T0 + 1.1, T0 + 1.35):
        router.tick(now)
        router.recompute_now(now)
    assert router.flows[(1, 5)].path == [1, 2, 6, 5]
    assert router.counters["lost_link_repairs"] == 1
    assert router.table(5)[1].alternates == () and 7 not in router.table(5)
    assert_loop_free_and_complete(router, 5)


def test_one_path_never_splits():
    router = make_router(algorithm="dijkstra", drift_check_s=1.0, paths=1)
    router.recompute_now(T0)
    pushed, _ = drift_checks(router, LOADED, 3)
    assert pushed == [[], [], []]
    assert all(not u.alternates for u in router.table(5).values())
    assert router.counters["rebalances"] == 0


def test_removing_a_flow_keeps_the_uavs_its_neighbours_split_to():
    router = make_router(flows=((1, 5), (7, 5)), algorithm="dijkstra", drift_check_s=1.0)
    router.recompute_now(T0)
    drift_checks(router, LOADED, 2)
    router.remove_flow(7, 5)
    router.tick(T0 + 10)
    assert_loop_free_and_complete(router, 5)
    assert 2 in router.table(5)  # 1 still splits to 2


def test_api_state_shows_every_uavs_next_hops_and_weights():
    engine = Engine(ServiceConfig(flows=((1, 5),), algorithm="dijkstra", heartbeat_s=0))
    router = engine.router
    feed(router, T0)
    router.recompute_now(T0)
    state = state_view(engine, T0)
    assert "mavroute_weight_steps_total 0\n" in render_metrics(engine, T0)
    assert state["paths"] == 2
    assert state["splits"]["5"] == {"1": [[3, 255]], "3": [[4, 255]], "4": [[5, 255]]}


@pytest.mark.parametrize("paths", [0, 4])
def test_paths_out_of_range_is_refused(paths):
    with pytest.raises(ValueError, match="--paths"):
        ServiceConfig(paths=paths)


def test_serve_takes_paths_from_the_command_line_and_refuses_nonsense(capsys):
    from mavroute import cli

    try:
        code = cli.main(["serve", "--listen", "udpin:127.0.0.1:0", "--paths", "many"])
    except SystemExit as exc:
        code = exc.code
    assert code == 2 and "--paths" in capsys.readouterr().err


def test_a_queue_report_alone_never_moves_a_single_path_router():
    router = make_router(algorithm="dijkstra", drift_check_s=1.0, paths=1)
    router.recompute_now(T0)
    router.receive(QueueReport(3, 1, 6, 512), addr(3), T0 + 1.5)
    router.tick(T0 + 1.5)
    assert updates(router.recompute_now(T0 + 1.5)) == []
