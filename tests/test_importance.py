"""NIRM (eq. (8)-(10)) against values derived by hand, and the attack orders."""

import networkx as nx
import pytest

from mavroute import importance
from mavroute.importance import (METHODS, attack_order, attack_targets, edge_importance,
                                 edge_share, nirm, ranking)
from mavroute.scenario import generate


def approx(d):
    return {k: pytest.approx(v) for k, v in d.items()}


def test_path_of_three_has_zero_edge_importance_so_nirm_is_degree():
    # Every edge touches a leaf: Z = (1 - 0 - 1)(...) = 0.
    assert nirm(nx.path_graph(3)) == approx({0: 1, 1: 2, 2: 1})


def test_path_of_four_splits_the_middle_edge_evenly():
    # Edge 1-2: m = 0, Z = 1*1, I = 2/2 = 1, W = 1 * 1/2 each way.
    assert nirm(nx.path_graph(4)) == approx({0: 1, 1: 2.5, 2: 2.5, 3: 1})


def test_triangle_edges_lie_in_one_triangle_so_z_is_zero():
    assert nirm(nx.complete_graph(3)) == approx({0: 2, 1: 2, 2: 2})


def test_square_cycle_gives_each_node_three():
    # Each edge: m = 0, Z = 1, I = 1, W = 1/2; two edges a node -> 2 + 1/2 + 1/2.
    assert nirm(nx.cycle_graph(4)) == approx({0: 3, 1: 3, 2: 3, 3: 3})


def test_two_hubs_share_the_bridge_by_degree():
    g = nx.Graph([("u", "v"), ("u", 1), ("u", 2), ("v", 3), ("v", 4), ("v", 5)])
    assert edge_importance(g, "u", "v") == pytest.approx(6)
    assert edge_share(g, "u", "v") == pytest.approx(2.4)
    assert edge_share(g, "v", "u") == pytest.approx(3.6)
    assert nirm(g) == approx({"u": 5.4, "v": 7.6, 1: 1, 2: 1, 3: 1, 4: 1, 5: 1})


def test_house_graph_by_hand():
    # Square a-b-c-d-a with roof e on a and b.
    g = nx.Graph([("a", "b"), ("b", "c"), ("c", "d"), ("d", "a"), ("a", "e"), ("b", "e")])
    # ab: m=1, Z=1, I=2/3, W=1/3 each way; bc: m=0, Z=2, I=2, W_bc=4/3, W_cb=2/3;
    # cd: m=0, Z=1, I=1, W=1/2 each way; roof edges: Z=0.
    assert edge_importance(g, "a", "b") == pytest.approx(2 / 3)
    assert nirm(g) == approx({"a": 14 / 3, "b": 14 / 3, "c": 19 / 6, "d": 19 / 6, "e": 2})


def test_isolated_pair_has_zero_share_not_nan():
    g = nx.Graph([(1, 2)])
    assert edge_share(g, 1, 2) == 0.0
    assert nirm(g) == {1: 1.0, 2: 1.0}


def test_shares_of_an_edge_add_up_to_its_importance():
    g = nx.karate_club_graph()
    for i, j in g.edges:
        assert edge_share(g, i, j) + edge_share(g, j, i) == pytest.approx(
            edge_importance(g, i, j))


def test_every_method_has_the_nirm_shape():
    g = nx.karate_club_graph()
    for name, method in METHODS.items():
        s = method(g)
        assert set(s) == set(g) and all(isinstance(v, float) for v in s.values()), name


def test_ranking_breaks_ties_by_smaller_id():
    assert ranking({3: 1.0, 1: 1.0, 2: 5.0}) == [2, 1, 3]


def test_attack_never_takes_protected_nodes():
    g = nx.Graph([("u", "v"), ("u", 1), ("u", 2), ("v", 3), ("v", 4), ("v", 5)])
    assert attack_order(g, 2, protected={"v"}) == ["u", 1]


def test_sequential_attack_reranks_after_each_removal():
    # Hub 0 with leaves 1-3; path 4-5-6-7-8 hangs off leaf 3 ... the static order takes
    # 0 then the next-highest on the intact graph; the sequential order re-ranks.
    g = nx.Graph([(0, 1), (0, 2), (0, 3), (0, 9), (3, 4), (4, 5), (5, 6), (6, 7)])
    static = attack_order(g, 2)
    sequential = attack_order(g, 2, sequential=True)
    assert static[0] == sequential[0] == 0
    after = g.copy()
    after.remove_node(0)
    assert sequential[1] == ranking(nirm(after))[0]
    assert static[1] == ranking(nirm(g))[1]
    assert static != sequential


def test_unknown_method_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown ranking"):
        attack_order(nx.path_graph(3), 1, method="pagerank")


# attack_targets over a Topology (the simulator's attacker, route --attack, the experiments)

def test_targets_are_the_top_nirm_uavs_never_a_flow_endpoint():
    truth = generate(20, seed=4).topology()
    order = importance.ranking(importance.nirm(truth.graph()))
    protected = {order[0], order[3]}
    targets = attack_targets(truth, 3, protected=protected)
    assert targets == [n for n in order if n not in protected][:3]


def test_destroyed_uavs_are_not_targets_again():
    truth = generate(20, seed=4).topology()
    first = attack_targets(truth, 2)
    again = attack_targets(truth.with_attacked(first), 2)
    assert not set(first) & set(again)


def test_attack_targets_ranks_a_topology_once_for_every_protected_set(monkeypatch):
    from mavroute import importance
    from mavroute.topology import build_topology

    topo = build_topology(range(1, 7), [[100.0 * i, 0, 0] for i in range(6)], [1] * 6)
    calls = []
    real = importance.scores
    monkeypatch.setattr(importance, "scores", lambda *a, **kw: calls.append(a) or real(*a, **kw))
    answers = [importance.attack_targets(topo, 2, protected=p) for p in ({1}, {2, 3}, set())]
    assert len(calls) == 1
    order = importance.ranking(real(topo.graph(), "nirm"))
    assert answers == [[n for n in order if n not in p][:2] for p in ({1}, {2, 3}, set())]
    importance.attack_targets(topo, 2, sequential=True)
    assert len(calls) > 1  # a sequential attack re-ranks after each removal
