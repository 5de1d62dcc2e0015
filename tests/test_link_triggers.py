"""When a change of the links recomputes: the hysteresis at the range limits, and which link
changes are routed at once (a pushed path lost a link, a restore, a link while a flow is
unreachable) and which wait for the drift check (a link came)."""

import random

import numpy as np
import pytest
from handplaced import FRAME, LAYOUT, QUEUES, T0, addr, feed, make_router, position

from mavroute.control.engine import ServiceConfig
from mavroute.control.nodes import NodeTable
from mavroute.control.router import Router, RouterConfig
from mavroute.ids import slot
from mavroute.link.events import QueueReport
from mavroute.topology import NetworkParams


def nodes_table(h_m):
    return NodeTable(NetworkParams(link_hysteresis_m=h_m), origin=FRAME, node_timeout_s=5.0,
                     max_speed_mps=None)


def linked_at(nodes, now, a=1, b=2):
    return bool(nodes.links(now)[slot(a), slot(b)])


def test_a_link_comes_at_o_max_minus_h_and_goes_at_o_max_plus_h():
    nodes = nodes_table(5.0)
    seen = []
    for k, x in enumerate((498.0, 503.0, 504.9, 506.0, 498.0, 496.0, 494.0, 504.0)):
        now = T0 + 0.1 * k
        nodes.observe_position(position(1, (0, 0, 100)), addr(1), now)
        nodes.observe_position(position(2, (x, 0, 100)), addr(2), now)
        seen.append(linked_at(nodes, now))
    # no history: the rule as written; then held to 505 m, and back only under 495 m
    assert seen == [True, True, True, False, False, False, True, True]


def test_the_same_at_o_min_and_a_new_uav_follows_the_rule_as_written():
    nodes = nodes_table(5.0)
    for k, x in enumerate((31.0, 27.0, 24.0, 33.0)):
        now = T0 + 0.1 * k
        nodes.observe_position(position(1, (0, 0, 100)), addr(1), now)
        nodes.observe_position(position(2, (x, 0, 100)), addr(2), now)
        linked_at(nodes, now)
    assert not linked_at(nodes, now)  # went at 24 m (O_min - h), not back at 33 m
    nodes.observe_position(position(3, (0, 499, 100)), addr(3), now)
    assert linked_at(nodes, now, 1, 3)  # 3 has no history: linked by O_min <= d <= O_max


def test_the_job_prices_the_links_the_link_check_holds():
    nodes = nodes_table(5.0)
    for k, x in enumerate((498.0, 503.0)):
        now = T0 + 0.1 * k
        nodes.observe_position(position(1, (0, 0, 100)), addr(1), now)
        nodes.observe_position(position(2, (x, 0, 100)), addr(2), now)
        if k == 0:
            nodes.links(now)
    inputs = nodes.delay_inputs(now)  # the geometry of now is not cached: the job builds it
    assert inputs.geometry is None
    assert np.isfinite(inputs.intact_delay_s()[slot(1), slot(2)])
    assert linked_at(nodes, now)


def test_the_hysteresis_is_a_serve_setting_with_a_checked_range():
    assert ServiceConfig(link_hysteresis_m=5.0).network_params().link_hysteresis_m == 5.0
    with pytest.raises(ValueError, match="--link-hysteresis"):
        ServiceConfig(link_hysteresis_m=300.0)
    with pytest.raises(ValueError, match="link-hysteresis"):
        ServiceConfig(link_hysteresis_m=-1.0)


def _edge_chain(h_m, seed):
    """1 - 2 - 3 with both hops at about 500 m; fixes jitter by up to 2 m per axis."""
    nodes = nodes_table(h_m)
    router = Router(nodes, RouterConfig(debounce_s=0.2), [(1, 3)])
    layout = {1: (0.0, 0.0, 100.0), 2: (499.0, 0.0, 100.0), 3: (998.0, 0.0, 100.0)}
    rng = random.Random(seed)

    def fly(now, noise_m=2.0):
        for sysid, (x, y, z) in layout.items():
            router.receive(position(sysid, (x + rng.uniform(-noise_m, noise_m),
                                            y + rng.uniform(-noise_m, noise_m), z)),
                           addr(sysid), now)
    fly(T0, 0.0)
    router.recompute_now(T0)
    assert router.flows[(1, 3)].path == [1, 2, 3]
    for k in range(1, 100):
        now = T0 + 0.1 * k
        fly(now)
        router.tick(now)
        router.recompute_now(now)
    return router


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_noisy_fixes_at_the_range_limit_recompute_only_without_hysteresis(seed):
    held, plain = _edge_chain(5.0, seed), _edge_chain(0.0, seed)
    assert held.route_version == 1  # 10 s of +-2 m noise: the first route only
    assert plain.route_version > 1
    assert any("links changed" in r.line for r in plain.reports)


def test_a_link_that_came_off_the_pushed_path_waits_for_the_drift_check():
    router = make_router(debounce_s=0.2, drift_check_s=1.0)
    router.recompute_now(T0)
    assert router.flows[(1, 5)].path == [1, 3, 4, 5]
    moved = {**LAYOUT, 7: (250, 400, 100)}  # 7 comes within 472 m of 1: a link 1-7
    feed(router, T0 + 0.5, moved)
    for k in range(1, 6):
        router.tick(T0 + 0.5 + 0.1 * k)
        assert not router.due(T0 + 0.5 + 0.1 * k)  # no recompute for "links changed"
    assert router.nodes.links(T0 + 1.0)[slot(1), slot(7)]
    router.tick(T0 + 1.0)
    job = router.start_recompute(T0 + 1.0)  # a second after the first job: the drift check
    assert job is not None and job.drift is not None and not job.full
    router.finish_recompute(job.run(), T0 + 1.0)
    assert router.route_version == 1  # 1-7 offers 1 -> 5 nothing: nothing moved


def test_a_link_that_comes_while_a_flow_is_unreachable_routes_it_after_the_debounce():
    far = {**LAYOUT, 5: (1500, 0, 100)}  # 5 is out of range of everyone
    router = make_router(layout=far, debounce_s=0.2, drift_check_s=0.0)
    router.recompute_now(T0)
    assert router.flows[(1, 5)].computed and router.flows[(1, 5)].path is None
    feed(router, T0 + 1, LAYOUT)  # 5 comes back within range of 4
    router.tick(T0 + 1)
    assert not router.due(T0 + 1.1) and router.due(T0 + 1.2)
    router.recompute_now(T0 + 1.2)
    assert router.flows[(1, 5)].path == [1, 3, 4, 5]
    assert "links changed" in router.reports[-1].line


def test_a_pushed_path_that_loses_a_link_is_rerouted_after_the_debounce():
    router = make_router(debounce_s=0.2, drift_check_s=0.0)
    router.recompute_now(T0)
    away = {**LAYOUT, 6: (-900, 900, 100)}  # 6 leaves: 1-6, 2-6 and 6-7 go, no path's
    feed(router, T0 + 1, away)
    router.tick(T0 + 1)
    assert not router.due(T0 + 1.2)  # the pushed path kept its links: nothing to do
    feed(router, T0 + 2, {**away, 3: (300, -900, 100)})  # 3 leaves: 1-3 and 3-4 go
    router.tick(T0 + 2)
    assert router.due(T0 + 2.2)
    router.recompute_now(T0 + 2.2)
    assert router.flows[(1, 5)].path == [1, 2, 4, 5]
    assert QUEUES[2] > QUEUES[3]  # the detour is through the longer queue: only a loss moves it


# --- drift checks driven by the measured change, the band relative to the route ------------

DIAMOND = {1: (0, 0, 100), 2: (300, 200, 100), 3: (300, -200, 100), 4: (600, 0, 100)}
"""1 -> 4 over 2 or over 3, the same distances: only the relays' queues choose."""


def diamond(queues, cost_model="paper", **config):
    config.setdefault("algorithm", "dijkstra")
    config.setdefault("debounce_s", 0.2)
    nodes = NodeTable(NetworkParams(cost_model=cost_model), origin=FRAME, node_timeout_s=5.0,
                      max_speed_mps=None)
    router = Router(nodes, RouterConfig(**config), [(1, 4)])
    feed(router, T0, DIAMOND, queues)
    return router


@pytest.mark.parametrize("cost_model", ["paper", "own_transmission"])
def test_a_detour_returns_once_its_cause_drained_and_it_costs_more_than_the_band(cost_model):
    queues = {1: 0, 2: 0, 3: 1, 4: 0}
    router = diamond(queues, cost_model)
    router.recompute_now(T0)
    assert router.flows[(1, 4)].path == [1, 2, 4]
    feed(router, T0 + 1, DIAMOND, {**queues, 2: 20})  # 2's queue grows: detour over 3
    router.tick(T0 + 1)
    router.recompute_now(T0 + 1)
    assert router.flows[(1, 4)].path == [1, 3, 4]
    feed(router, T0 + 2, DIAMOND, queues)  # 2 drained: over 3 is 1.5x the optimum
    router.tick(T0 + 2)
    router.recompute_now(T0 + 2)
    assert router.flows[(1, 4)].path == [1, 2, 4]
    assert "cost drift" in router.reports[-1].line


def test_a_queue_that_moves_is_priced_at_the_next_link_check_not_a_second_later():
    queues = {1: 0, 2: 0, 3: 1, 4: 0}
    router = diamond(queues)
    router.recompute_now(T0)
    feed(router, T0 + 0.2, DIAMOND, {**queues, 2: 20})
    router.tick(T0 + 0.2)
    job = router.start_recompute(T0 + 0.2)
    assert job is not None and job.drift is not None
    router.finish_recompute(job.run(), T0 + 0.2)
    assert router.flows[(1, 4)].path == [1, 3, 4]


def test_a_relay_that_reports_larger_packets_is_priced_at_the_next_link_check():
    """Its queue count stays 0, but its own packet is now 100 times longer: a drift check
    prices that (own_transmission), and the flow moves off it."""
    queues = {1: 0, 2: 0, 3: 1, 4: 0}
    router = diamond(queues, "own_transmission")
    router.recompute_now(T0)
    assert router.flows[(1, 4)].path == [1, 2, 4]
    feed(router, T0 + 0.2, DIAMOND, queues)
    router.receive(QueueReport(2, 1, 0, 51_200), addr(2), T0 + 0.2)
    router.tick(T0 + 0.2)
    job = router.start_recompute(T0 + 0.2)
    assert job is not None and job.drift is not None
    router.finish_recompute(job.run(), T0 + 0.2)
    assert router.flows[(1, 4)].path == [1, 3, 4]


@pytest.mark.parametrize("cost_model", ["paper", "own_transmission"])
def test_gps_noise_alone_never_asks_for_a_drift_check(cost_model):
    queues = {1: 0, 2: 0, 3: 1, 4: 0}
    router = diamond(queues, cost_model)
    router.recompute_now(T0)
    rng = random.Random(0)
    for k in range(1, 60):  # 6 s of fixes with 1 m of noise per axis
        now = T0 + 0.1 * k
        noisy = {s: (x + rng.gauss(0, 1), y + rng.gauss(0, 1), z + rng.gauss(0, 1))
                 for s, (x, y, z) in DIAMOND.items()}
        feed(router, now, noisy, queues)
        router.tick(now)
        router.recompute_now(now)
    assert router.counters["drift_checks"] == 0 and router.route_version == 1
    far = {s: (x + 40.0 * (s == 2), y, z) for s, (x, y, z) in DIAMOND.items()}
    feed(router, T0 + 7, far, queues)  # 2 flies 40 m: that is a change to price
    router.tick(T0 + 7)
    router.recompute_now(T0 + 7)
    assert router.counters["drift_checks"] == 1


def test_the_live_view_and_the_hop_report_check_see_the_held_links():
    from mavroute.control.view import live_links
    from mavroute.topology import linked

    class Engine:
        pass

    nodes = nodes_table(5.0)
    for k, x in enumerate((498.0, 503.0)):
        now = T0 + 0.1 * k
        nodes.observe_position(position(1, (0, 0, 100)), addr(1), now)
        nodes.observe_position(position(2, (x, 0, 100)), addr(2), now)
        nodes.links(now)
    engine = Engine()
    engine.nodes = nodes
    assert live_links(engine, now) == [[1, 2]]  # held at 503 m, as the router holds it
    assert linked(503.0, nodes.params)  # a hop report over it is not refused as no neighbour
