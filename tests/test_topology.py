"""Links, attacks and the delay matrix (Sec. II-A, eq. (5), (12))."""

import numpy as np
import pytest

from mavroute.channel import shannon_rate_bps
from mavroute.delay import hop_delay_s
from mavroute.optimum import DelayGraph, Route, delays_to, is_valid_path, optimal_route
from mavroute.topology import (NetworkParams, build_topology, delay_matrix_s, distance_matrix_m,
                               geometric_links, linked)

LINE = dict(ids=[1, 2, 3, 4], positions_m=[[0, 0, 130], [300, 0, 130], [600, 0, 130],
                                           [610, 0, 130]], queue_packets=[1, 2, 3, 4])


def test_link_rule_keeps_pairs_between_o_min_and_o_max():
    topo = build_topology(**LINE)
    assert topo.links[0, 1] and topo.links[1, 2]
    assert not topo.links[0, 2]          # 600 m > O_max
    assert not topo.links[2, 3]          # 10 m < O_min
    assert not topo.links.diagonal().any()
    assert (topo.links == topo.links.T).all()


def test_link_rule_bounds_are_inclusive():
    topo = build_topology([1, 2, 3], [[0, 0, 0], [30, 0, 0], [530, 0, 0]], [1, 1, 1])
    assert topo.links[0, 1] and topo.links[1, 2]


def test_the_scalar_link_rule_agrees_with_the_matrix_on_every_pair():
    rng = np.random.default_rng(3)
    positions = rng.uniform(0, 700, (40, 3))
    params = NetworkParams(o_min_m=60.0, o_max_m=400.0)
    distance = distance_matrix_m(positions)
    links = geometric_links(distance, params.o_min_m, params.o_max_m)
    pairs = [(i, j) for i in range(40) for j in range(40) if i != j]
    assert all(linked(float(distance[i, j]), params) == links[i, j] for i, j in pairs)
    assert links.any() and not links[~np.eye(40, dtype=bool)].all()
    assert linked(60.0, params) and linked(400.0, params) and not linked(400.01, params)


def test_delay_uses_the_senders_queue():
    topo = build_topology(**LINE)
    rate = shannon_rate_bps(300.0)
    assert topo.delay_s[0, 1] == pytest.approx(hop_delay_s(300.0, 1, 512, rate))
    assert topo.delay_s[1, 0] == pytest.approx(hop_delay_s(300.0, 2, 512, rate))
    assert topo.delay_s[0, 2] == np.inf


def test_attack_clears_row_and_column_but_keeps_the_index():
    topo = build_topology(**LINE).with_attacked([2])
    i = topo.index(2)
    assert not topo.links[i].any() and not topo.links[:, i].any()
    assert np.isinf(topo.delay_s[i]).all() and np.isinf(topo.delay_s[:, i]).all()
    assert topo.ids == (1, 2, 3, 4)
    assert topo.base_links[0, 1] and topo.base_links[1, 2]  # the links before the attack


def test_explicit_links_replace_the_geometric_rule_but_delays_use_positions():
    topo = build_topology(**LINE, links=[(1, 3)])
    assert topo.links[0, 2] and not topo.links[0, 1]
    rate = shannon_rate_bps(600.0)
    assert topo.delay_s[0, 2] == pytest.approx(hop_delay_s(600.0, 1, 512, rate))


def test_bad_links_and_attacks_are_rejected_with_the_id():
    with pytest.raises(ValueError, match="unknown node"):
        build_topology(**LINE, links=[(1, 9)])
    with pytest.raises(ValueError, match=r"\[9\]"):
        build_topology(**LINE, attacked=[9])
    with pytest.raises(ValueError, match="duplicate"):
        build_topology([1, 1], [[0, 0, 0], [50, 0, 0]], [1, 1])


def test_graph_view_has_ids_and_distances_and_isolated_attacked_nodes():
    g = build_topology(**LINE).with_attacked([3]).graph()
    assert set(g.nodes) == {1, 2, 3, 4}
    assert set(g.edges) == {(1, 2), (2, 4)}   # 2-4 is 310 m; 3 is isolated
    assert g.edges[1, 2]["distance_m"] == pytest.approx(300.0)


def test_custom_range_changes_links():
    topo = build_topology(**LINE, params=NetworkParams(o_min_m=5, o_max_m=700))
    assert topo.links[0, 2] and topo.links[2, 3]


def test_dijkstra_finds_the_least_delay_path_and_reports_unreachable():
    inf = np.inf
    d = np.array([[inf, 1.0, 10.0, inf], [1.0, inf, 1.0, inf],
                  [10.0, 1.0, inf, inf], [inf, inf, inf, inf]])
    assert optimal_route(d, 0, 2) == Route([0, 1, 2], 2.0)
    unreachable = optimal_route(d, 0, 3)
    assert not unreachable.reachable and unreachable.delay_s == inf
    assert delays_to(d, 2).tolist() == [2.0, 1.0, 0.0, inf]


def test_dijkstra_respects_asymmetric_delays():
    inf = np.inf
    d = np.array([[inf, 1.0, 5.0], [9.0, inf, 1.0], [1.0, 9.0, inf]])
    assert optimal_route(d, 0, 2).path == [0, 1, 2]
    assert optimal_route(d, 2, 0).path == [2, 0]


def test_path_checks():
    inf = np.inf
    d = np.array([[inf, 1.0, inf], [1.0, inf, 1.0], [inf, 1.0, inf]])
    assert is_valid_path(d, [0, 1, 2], 0, 2)
    assert not is_valid_path(d, [0, 2], 0, 2)
    assert not is_valid_path(d, [0, 1, 0, 1, 2], 0, 2)


def test_delay_graph_built_once_answers_like_the_one_shot_functions():
    rng = np.random.default_rng(1)
    d = np.where(rng.random((12, 12)) < 0.3, rng.uniform(1, 5, (12, 12)), np.inf)
    np.fill_diagonal(d, np.inf)
    graph = DelayGraph(d)
    for s, t in ((0, 5), (3, 9), (11, 2), (4, 4)):
        assert graph.route(s, t) == optimal_route(d, s, t)
    np.testing.assert_array_equal(graph.delays_to(7), delays_to(d, 7))


def test_the_own_transmission_cost_model_adds_one_packet_to_the_senders_queue():
    from mavroute.channel import shannon_rate_bps
    from mavroute.topology import COST_MODELS

    positions = [[0, 0, 0], [300, 0, 0], [600, 0, 0]]
    distance = distance_matrix_m(np.array(positions, dtype=float))
    links = geometric_links(distance, 30.0, 500.0)
    queue = np.array([0.0, 4.0, 0.0])
    paper = delay_matrix_s(distance, links, queue, NetworkParams())
    own = delay_matrix_s(distance, links, queue, NetworkParams(cost_model="own_transmission"))
    tx_s = 8 * 512 / shannon_rate_bps(300.0)
    assert own[0, 1] - paper[0, 1] == pytest.approx(tx_s, rel=1e-12)   # idle sender: +1 packet
    assert own[1, 2] - paper[1, 2] == pytest.approx(tx_s, rel=1e-12)   # eta 4 -> 5
    assert paper[0, 1] < 2e-6 < own[0, 1]          # the paper's idle hop: propagation only
    assert np.isinf(own[0, 2]) and np.isinf(paper[0, 2])
    assert COST_MODELS == ("paper", "own_transmission")
    with pytest.raises(ValueError, match="cost_model"):
        NetworkParams(cost_model="free")


def test_the_service_prices_its_own_transmission_by_default():
    from mavroute.service import ServiceConfig

    assert ServiceConfig().network_params().cost_model == "own_transmission"
    assert ServiceConfig(cost_model="paper").network_params().cost_model == "paper"
