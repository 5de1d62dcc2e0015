"""Which flows a drift check moves, and when: the most drifted one only, the next only once the
queues answered the move, and never to a path that does not beat the pushed one by the band
(sans-IO, the router on a fake clock)."""

from handplaced import FRAME, GCS, GCS_ADDR, T0, addr, feed, position

from mavroute.control.nodes import NodeTable
from mavroute.control.plan import SETTLE_LAG_S, SETTLE_MAX_S
from mavroute.control.recompute import DijkstraRoute
from mavroute.control.router import Router, RouterConfig
from mavroute.ids import slot
from mavroute.link.events import AttackNotice, HopReport
from mavroute.topology import NetworkParams

TWO_SOURCES = {1: (0, 0, 100), 5: (0, 40, 100), 2: (300, 200, 100), 3: (300, -200, 100),
               4: (600, 0, 100)}
"""1 -> 4 and 5 -> 4, each over relay 2 or 3 at about the same distances: the queues choose."""
CALM = {1: 0, 5: 0, 2: 1, 3: 2, 4: 0}


def router_on(layout, queues, flows, learn=None, **config):
    config.setdefault("algorithm", "dijkstra")
    config.setdefault("debounce_s", 0.2)
    nodes = NodeTable(NetworkParams(cost_model="own_transmission"), origin=FRAME,
                      node_timeout_s=5.0, max_speed_mps=None)
    router = Router(nodes, RouterConfig(**config), flows, learn=learn)
    feed(router, T0, layout, queues)
    return router


def at(router, now, layout, queues):
    """Every UAV reports at ``now``; the router's timed work and due recomputes run."""
    feed(router, now, layout, queues)
    router.tick(now)
    router.recompute_now(now)


def paths(router):
    return {key: f.path for key, f in router.flows.items()}


def test_a_drift_check_moves_the_most_drifted_flow_only():
    router = router_on(TWO_SOURCES, CALM, [(1, 4), (5, 4)])
    router.recompute_now(T0)
    assert paths(router) == {(1, 4): [1, 2, 4], (5, 4): [5, 2, 4]}
    at(router, T0 + 1, TWO_SOURCES, {**CALM, 2: 30})  # both flows drifted: relay 2 is busy
    moved = [key for key, path in paths(router).items() if path[1] == 3]
    assert len(moved) == 1, paths(router)
    assert "the most of 2 drifted" in router.reports[-1].line


def test_the_next_flow_moves_only_once_the_queues_answered_the_move():
    router = router_on(TWO_SOURCES, CALM, [(1, 4), (5, 4)])
    router.recompute_now(T0)
    busy = {**CALM, 2: 30}
    at(router, T0 + 1, TWO_SOURCES, busy)
    first = {key for key, path in paths(router).items() if path[1] == 3}
    # a report that left before the move could show on 3: the other flow still waits
    feed(router, T0 + 1 + SETTLE_LAG_S / 2, TWO_SOURCES, {**busy, 2: 40})
    router.tick(T0 + 1.15)  # the next link check: the costs moved
    router.recompute_now(T0 + 1.15)
    assert {key for key, path in paths(router).items() if path[1] == 3} == first
    assert router.counters["drift_settling"] >= 1
    # the queues answered (3 took one flow, 2 is still busy): the other flow moves too
    at(router, T0 + 1.3, TWO_SOURCES, {**busy, 3: 4})
    assert all(path[1] == 3 for path in paths(router).values()), paths(router)


def test_a_uav_that_never_answers_holds_the_next_move_for_settle_max_s_at_most():
    router = router_on(TWO_SOURCES, CALM, [(1, 4), (5, 4)])
    router.recompute_now(T0)
    busy = {**CALM, 2: 30}
    at(router, T0 + 1, TWO_SOURCES, busy)
    # only the fixes come (no QUEUE_STATUS heard after the move), and 2 moved a little
    moved = {s: (x + 30.0 * (s == 2), y, z) for s, (x, y, z) in TWO_SOURCES.items()}
    for now in (T0 + 1.5, T0 + 1 + SETTLE_MAX_S):
        for sysid, xyz in moved.items():
            router.receive(position(sysid, xyz), addr(sysid), now)
        router.tick(now)
        router.recompute_now(now)
        if now < T0 + 1 + SETTLE_MAX_S:
            assert sum(path[1] == 3 for path in paths(router).values()) == 1
        moved = {s: (x + 1.0 * (s == 2), y, z) for s, (x, y, z) in moved.items()}
    assert all(path[1] == 3 for path in paths(router).values()), paths(router)


def test_a_hop_reported_lost_is_left_without_waiting_for_the_queues():
    router = router_on(TWO_SOURCES, CALM, [(1, 4), (5, 4)])
    router.recompute_now(T0)
    busy = {**CALM, 2: 30}
    at(router, T0 + 1, TWO_SOURCES, busy)  # one flow moves to 3; the other waits for queues
    (stayed,) = [key for key, path in paths(router).items() if path[1] == 2]
    assert not router.planner.settled(T0 + 1.1)
    for k in range(4):  # 2 cannot reach 4 any more: every packet it forwards is lost
        router.receive(HopReport(2, 1, 0, 0, 4, 4, lost=1), addr(2), T0 + 1.1 + 0.01 * k)
    router.tick(T0 + 1.15)
    router.recompute_now(T0 + 1.15)
    assert paths(router)[stayed][1] == 3, paths(router)
    assert router.counters["drift_lost_hop"] >= 1


FIVE = {1: (0, 0, 100), 2: (300, 200, 100), 3: (300, -200, 100), 6: (300, 0, 100),
        4: (600, 0, 100)}
"""1 -> 4 over 2, 3 or 6 (6 is on the straight line, the shortest way)."""


class Scripted:
    """A learner that gives the paths of ``script`` (sysids) one call after another."""

    def __init__(self, *script):
        self.script = list(script)

    def __call__(self, delay_s, source, destination, *, warm_start=None, **_):
        return DijkstraRoute([slot(n) for n in self.script.pop(0)])


def test_a_learned_path_that_does_not_beat_the_pushed_one_by_the_band_does_not_move_it():
    queues = {1: 0, 2: 3, 3: 3, 6: 60, 4: 0}
    router = router_on(FIVE, queues, [(1, 4)], learn=Scripted([1, 2, 4], [1, 3, 4]))
    router.recompute_now(T0)
    assert paths(router) == {(1, 4): [1, 2, 4]}
    # 6 drained: the pushed path drifted, but the learner's new one is no better than it
    at(router, T0 + 1, FIVE, {**queues, 6: 0, 2: 30, 3: 29})
    assert router.counters["drift_recomputes"] == 1
    assert paths(router) == {(1, 4): [1, 2, 4]}
    assert router.counters["moves_held"] == 1


def test_a_learned_path_that_beats_the_pushed_one_by_the_band_moves_it():
    queues = {1: 0, 2: 3, 3: 3, 6: 60, 4: 0}
    router = router_on(FIVE, queues, [(1, 4)], learn=Scripted([1, 2, 4], [1, 3, 4]))
    router.recompute_now(T0)
    at(router, T0 + 1, FIVE, {**queues, 6: 0, 2: 30, 3: 3})
    assert paths(router) == {(1, 4): [1, 3, 4]}
    assert router.counters["moves_held"] == 0


def test_an_attack_moves_a_flow_whatever_the_band():
    queues = {1: 0, 2: 3, 3: 60, 6: 60, 4: 0}
    router = router_on(FIVE, queues, [(1, 4)], learn=Scripted([1, 2, 4], [1, 3, 4]))
    router.recompute_now(T0)
    router.receive(AttackNotice(GCS, 190, 0, 1, 2, 1, False), GCS_ADDR, T0 + 1)
    router.recompute_now(T0 + 1)
    assert paths(router) == {(1, 4): [1, 3, 4]}
    assert router.counters["moves_held"] == 0


def test_a_link_change_moves_the_flows_whose_paths_broke_and_leaves_the_others():
    router = router_on(TWO_SOURCES, CALM, [(1, 4), (5, 4)], drift_check_s=0.0)
    router.recompute_now(T0)
    assert paths(router) == {(1, 4): [1, 2, 4], (5, 4): [5, 2, 4]}
    away = {**TWO_SOURCES, 5: (0, -250, 100)}  # 5 leaves 2's range; 2 gets busy too
    at(router, T0 + 1, away, {**CALM, 2: 30})
    at(router, T0 + 1.2, away, {**CALM, 2: 30})  # the debounce passed: the link change
    assert "links changed" in router.reports[-1].line
    assert paths(router)[(5, 4)][1] == 3  # its path broke: it moves
    assert paths(router)[(1, 4)] == [1, 2, 4]  # intact: the drift checks move it, one by one
