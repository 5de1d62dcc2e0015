"""The learners against Dijkstra on the paper's setup, before and after a deliberate attack.

Issue targets: on scenario.generate(20, seed) with a random flow, learn_route with the project
default returns the Dijkstra-optimal path before and after a 3-node NIRM attack (warm start),
and reports an unreachable destination as unreachable. The same holds at larger N within 1 %.
"""

import numpy as np
import pytest

from mavroute.delay import path_delay_s
from mavroute.importance import attack_order
from mavroute.rl import PAPER, Q_ROUTING, TUNED, episodes_to_optimal, learn_route
from mavroute.optimum import is_valid_path, optimal_route
from mavroute.scenario import generate

CASES = 60
"""Seeded cases at N = 20 (the issue asks for at least 50)."""


def flow_case(n_nodes: int, k: int, attack: int, seed: int = 2023):
    """Case k of a seeded stream: a scenario, a random source/destination, NIRM victims."""
    rng = np.random.default_rng([seed, n_nodes, k])
    scenario = generate(n_nodes, seed=int(rng.integers(2**31)))
    source, destination = (int(i) for i in rng.choice(n_nodes, size=2, replace=False))
    topo = scenario.topology()
    victims = attack_order(topo.graph(), attack,
                           protected={topo.ids[source], topo.ids[destination]})
    return topo.delay_s, scenario.topology(extra_attacked=victims).delay_s, source, destination


def assert_optimal(delay_s, source, destination, result, rel_tol):
    best = optimal_route(delay_s, source, destination)
    if best.path is None:
        assert not result.reachable and result.path is None and result.episodes == 0
        return "unreachable"
    assert result.reachable and result.converged
    assert is_valid_path(delay_s, result.path, source, destination)
    assert result.delay_s == pytest.approx(path_delay_s(delay_s, result.path))
    assert result.delay_s <= best.delay_s * (1.0 + rel_tol), (result.path, best.path)
    return "optimal"


@pytest.mark.parametrize("k", range(CASES))
def test_default_sarsa_lambda_is_dijkstra_optimal_before_and_after_a_3_node_attack(k):
    before_s, after_s, s, d = flow_case(20, k, attack=3)
    before = learn_route(before_s, s, d)
    assert_optimal(before_s, s, d, before, rel_tol=1e-9)
    after = learn_route(after_s, s, d, warm_start=before.q_table)
    assert_optimal(after_s, s, d, after, rel_tol=1e-9)


def test_the_n20_cases_include_multi_hop_and_unreachable_flows():
    """Guards the test above against a sample of trivial one-hop flows."""
    hops, unreachable = [], 0
    for k in range(CASES):
        before_s, after_s, s, d = flow_case(20, k, attack=3)
        hops.append(optimal_route(before_s, s, d).hops or 0)
        unreachable += optimal_route(after_s, s, d).path is None
    assert sum(h >= 2 for h in hops) >= CASES // 3
    assert max(hops) >= 3
    assert unreachable >= 1


@pytest.mark.parametrize("n_nodes", [50, 100])
def test_default_sarsa_lambda_is_within_one_percent_after_a_4_percent_nirm_attack(n_nodes):
    attack = round(0.04 * n_nodes)
    for k in range(8):
        before_s, after_s, s, d = flow_case(n_nodes, k, attack=attack)
        before = learn_route(before_s, s, d)
        assert_optimal(before_s, s, d, before, rel_tol=0.01)
        assert_optimal(after_s, s, d, learn_route(after_s, s, d, warm_start=before.q_table),
                       rel_tol=0.01)


def multi_hop_flows(n_nodes: int, count: int):
    found, k = [], 0
    while len(found) < count:
        before_s, _, s, d = flow_case(n_nodes, k, attack=0)
        k += 1
        if (optimal_route(before_s, s, d).hops or 0) >= 2:
            found.append((before_s, s, d))
    return found


@pytest.mark.slow
def test_default_needs_fewer_episodes_than_q_routing_and_the_papers_params():
    """Convergence (the paper's claim), on multi-hop N = 20 flows: episodes until the greedy
    path settles on the optimum, median over flows (a failure counts as the budget)."""
    budget = 3000
    ours, q_routing, paper = [], [], []
    for delay_s, s, d in multi_hop_flows(20, 12):
        for out, algorithm, params in ((ours, "sarsa-lambda", TUNED),
                                       (q_routing, "q-routing", Q_ROUTING),
                                       (paper, "sarsa-lambda", PAPER)):
            found = episodes_to_optimal(delay_s, s, d, algorithm, params, budget=budget)
            out.append(budget if found is None else found)
    assert np.median(ours) < np.median(q_routing)
    assert 10 * max(np.median(ours), 1) <= np.median(paper)


def test_warm_start_recovers_in_fewer_episodes_than_a_cold_start():
    """Flows whose route the attack cut: warm start from the pre-attack Q versus Q from scratch."""
    warm, cold = [], []
    k = 0
    while len(warm) < 20:
        before_s, after_s, s, d = flow_case(20, k, attack=3)
        k += 1
        before = learn_route(before_s, s, d)
        broken = before.path is not None and not np.isfinite(path_delay_s(after_s, before.path))
        if not broken or optimal_route(after_s, s, d).path is None:
            continue
        warm.append(learn_route(after_s, s, d, warm_start=before.q_table).episodes)
        cold.append(learn_route(after_s, s, d).episodes)
    assert sum(warm) < sum(cold)
