"""mavroute.control.multipath: loop-free next-hop sets and Gallager's minimum-delay weights."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from mavroute.control import multipath as mp
from mavroute.optimum import delays_to

INF = np.inf


def diamond(d02: float = 2.0) -> np.ndarray:
    """0-{1,2}-3; the way by 2 costs more when ``d02`` does."""
    return np.array([[INF, 1.0, d02, INF], [1.0, INF, INF, 1.0],
                     [d02, INF, INF, 1.5], [INF, 1.0, 1.5, INF]])


# --- sets -----------------------------------------------------------------------------------

def test_every_hop_of_a_set_is_strictly_closer_and_the_primary_comes_first():
    sets = mp.next_hop_sets(diamond(), 3, k=3, primary={0: 2, 2: 3})
    assert sets == {1: (3,), 2: (3,), 0: (2, 1)}
    assert mp.next_hop_sets(diamond(), 3, k=1) == {1: (3,), 2: (3,), 0: (1,)}


def test_a_neighbour_no_closer_to_the_destination_is_never_a_next_hop():
    # 1 and 2 are linked to each other: each is a neighbour of the other, but only the one
    # strictly closer may be the other's next hop (else 1 -> 2 -> 1 could loop)
    d = diamond()
    d[1, 2] = d[2, 1] = 0.1
    sets = mp.next_hop_sets(d, 3, k=3)
    assert sets[1] == (3,)  # cost 1.0: 2 (cost 1.5) is not closer
    assert sets[2] == (1, 3)  # 0.1 + 1.0 < 1.5


def test_unreachable_nodes_get_no_set_and_k_below_one_is_refused():
    d = diamond()
    d[:, 2] = d[2, :] = INF  # 2 cut off
    assert 2 not in mp.next_hop_sets(d, 3, k=2)
    with pytest.raises(ValueError, match="at least 1"):
        mp.next_hop_sets(d, 3, k=0)


def test_a_broken_primary_chain_falls_back_to_dijkstras_cost():
    d = diamond()
    pot = mp.cost_to_go(d, 3, {0: 2, 2: 1})  # 2 -> 1 is no link
    assert pot.tolist() == delays_to(d, 3).tolist()


def random_graph(draw, n_max=12):
    n = draw(st.integers(2, n_max))
    cells = draw(st.lists(st.one_of(st.none(), st.floats(0.01, 10.0)), min_size=n * n,
                          max_size=n * n))
    d = np.array([INF if c is None else c for c in cells]).reshape(n, n)
    np.fill_diagonal(d, INF)
    return d


@st.composite
def cases(draw):
    d = random_graph(draw)
    n = len(d)
    destination = draw(st.integers(0, n - 1))
    k = draw(st.integers(1, mp.MAX_PATHS))
    primary = None
    if draw(st.booleans()):  # a learner's in-tree: Dijkstra's on other delays
        noise = np.array(draw(st.lists(st.floats(0.5, 2.0), min_size=n * n, max_size=n * n)))
        skewed = d * noise.reshape(n, n)
        pot = delays_to(skewed, destination)
        primary = {}
        for i in range(n):
            if i == destination or not math.isfinite(pot[i]):
                continue
            primary[i] = int(np.argmin(skewed[i] + pot))
    return d, destination, k, primary


@settings(max_examples=200, deadline=None)
@given(cases())
def test_next_hop_sets_are_loop_free_on_random_graphs(case):
    d, destination, k, primary = case
    sets = mp.next_hop_sets(d, destination, k, primary)
    reachable = np.isfinite(delays_to(d, destination))
    assert set(sets) == {i for i in range(len(d)) if reachable[i] and i != destination}
    for node, hops in sets.items():
        assert 1 <= len(hops) <= k and len(set(hops)) == len(hops)
        assert all(math.isfinite(d[node, h]) for h in hops)
        assert all(h == destination or h in sets for h in hops)
        if primary and node in primary:
            assert hops[0] == primary[node]
    # the union is a DAG: Kahn's algorithm removes every node
    indegree = {n: 0 for n in [*sets, destination]}
    for hops in sets.values():
        for h in hops:
            indegree[h] += 1
    ready = [n for n, deg in indegree.items() if deg == 0]
    removed = 0
    while ready:
        node = ready.pop()
        removed += 1
        for h in sets.get(node, ()):
            indegree[h] -= 1
            if indegree[h] == 0:
                ready.append(h)
    assert removed == len(indegree)
    # each node comes after its hops (the order marginal_delays_s and callers may rely on)
    seen = {destination}
    for node, hops in sets.items():
        assert set(hops) <= seen
        seen.add(node)


@settings(max_examples=60, deadline=None)
@given(cases())
def test_one_path_without_a_primary_is_dijkstras_tree(case):
    d, destination, _, _ = case
    pot = delays_to(d, destination)
    for node, (hop,) in mp.next_hop_sets(d, destination, 1).items():
        assert d[node, hop] + pot[hop] == pytest.approx(pot[node])


def test_used_nodes_follow_the_sets_from_the_sources():
    sets = {1: (3,), 2: (3,), 0: (1, 2), 4: (2,)}
    assert mp.used_nodes(sets, [0]) == [0, 1, 2]
    assert mp.used_nodes(sets, [4, 9]) == [4, 2]


# --- marginal delays ------------------------------------------------------------------------

def test_the_marginal_delay_of_a_hop_is_m_m_1s():
    t = 1e-3
    for eta in (0, 1, 5):  # the model's delay with queue eta: (eta + 1) t + propagation
        delay = (eta + 1) * t + 2e-6
        assert float(mp.hop_marginal_delay_s(np.array(delay), np.array(t), 2e-6)) == \
            pytest.approx(2e-6 + (eta + 1) ** 2 * t)
    mu, f = 1000.0, 600.0  # a measured sojourn 1/(mu - f): d/df of f/(mu - f)
    assert float(mp.hop_marginal_delay_s(np.array(1 / (mu - f)), np.array(1 / mu))) == \
        pytest.approx(mu / (mu - f) ** 2)
    # the paper's eq. (5) leaves the packet's own transmission out: at least t counts
    assert float(mp.hop_marginal_delay_s(np.array(0.0), np.array(t))) == pytest.approx(t)
    assert math.isinf(float(mp.hop_marginal_delay_s(np.array(INF), np.array(t))))


def test_transmission_time_is_the_packet_at_the_links_rate():
    from mavroute.topology import delay_matrix_s, NetworkParams

    dist = np.array([[0.0, 300.0], [300.0, 0.0]])
    links = np.array([[False, True], [True, False]])
    params = NetworkParams(cost_model="own_transmission")
    t = mp.transmission_s(dist, links, params)
    delay = delay_matrix_s(dist, links, [0, 0], params)
    assert t[0, 1] == pytest.approx(delay[0, 1] - mp.propagation_s(300.0))
    assert math.isinf(t[0, 0])
    # row i's packet is sender i's: 51,200 B from 0, the model's 512 B from 1
    t = mp.transmission_s(dist, links, params, [51_200, 512])
    delay = delay_matrix_s(dist, links, [0, 0], params, [51_200, 512])
    assert t[0, 1] == pytest.approx(100 * t[1, 0])
    assert t[0, 1] == pytest.approx(delay[0, 1] - mp.propagation_s(300.0))


# --- weights --------------------------------------------------------------------------------

def test_scaled_weights_always_sum_to_255():
    for raw in ([1, 1, 1], [1, 2], [0.3, 0.3, 0.4], [5], [0, 0, 0]):
        assert sum(mp.scaled(raw)) == mp.WEIGHT_SCALE


def test_weights_carry_over_by_hop_and_new_nodes_start_on_the_primary():
    old = {0: (100, 155)}
    assert mp.carry_weights({0: (1, 2)}, old, {0: (1, 2)}) == {0: (100, 155)}
    assert mp.carry_weights({0: (2, 1)}, old, {0: (1, 2)}) == {0: (155, 100)}
    assert mp.carry_weights({0: (2, 4)}, old, {0: (1, 2)}) == {0: (255, 0)}
    assert mp.carry_weights({0: (4, 2)}, {0: {4: 0, 2: 9}}) == {0: (0, 255)}
    assert mp.carry_weights({5: (1, 2)}, old, {0: (1, 2)}) == {5: (255, 0)}


def test_nothing_moves_when_the_marginal_delays_are_equal_to_the_quantum():
    sets = {1: (3,), 2: (3,), 0: (1, 2)}
    w = {0: (128, 127), 1: (255,), 2: (255,)}
    m = np.zeros((4, 4))
    m[0, 1], m[0, 2] = 1.0, 1.005  # 0.5 % apart: under half a quantum of step 0.25
    assert mp.gallager_step(sets, w, m, 3) == w
    m[0, 2] = 1.05
    moved = mp.gallager_step(sets, w, m, 3)
    assert moved[0][0] > 128 and sum(moved[0]) == 255


def mm1_marginals(weights, rate, mu):
    """Hop marginal delays of a diamond 0-{1,2}-3 whose relays are M/M/1 queues of service
    rates ``mu`` fed by the split ``weights`` of ``rate`` packets/s, as their queue reports
    say (delay = 1/(mu - f))."""
    m = np.full((4, 4), INF)
    m[0, 1] = m[0, 2] = 1e-6
    for relay, w in zip((1, 2), weights):
        f = rate * w / mp.WEIGHT_SCALE
        sojourn = 1 / (mu[relay] - f) if f < mu[relay] else 10.0
        m[relay, 3] = float(mp.hop_marginal_delay_s(np.array(sojourn), np.array(1 / mu[relay])))
    return m


@pytest.mark.parametrize("rate", [400.0, 700.0])  # 25 % and 44 % of the capacity
def test_gallager_steps_equalise_the_marginal_delays_of_m_m_1_relays(rate):
    # (from about 55 % on, the split swings by a step: the module docstring says so)
    sets = {1: (3,), 2: (3,), 0: (1, 2)}
    mu = {1: 1000.0, 2: 600.0}
    weights = {0: (255, 0), 1: (255,), 2: (255,)}
    trace = []
    for _ in range(40):
        weights = mp.gallager_step(sets, weights, mm1_marginals(weights[0], rate, mu), 3)
        trace.append(weights[0])
    assert trace[-10:] == [trace[-1]] * 10  # settled: no more pushes
    m = mm1_marginals(weights[0], rate, mu)
    assert all(w > 0 for w in weights[0])
    assert m[1, 3] == pytest.approx(m[2, 3], rel=0.05)
    # Gallager's optimum of f1/(mu1-f1) + f2/(mu2-f2): sqrt(mu1)/(mu1-f1) = sqrt(mu2)/(mu2-f2)
    f1 = rate * weights[0][0] / 255
    assert math.sqrt(1000) / (1000 - f1) == pytest.approx(math.sqrt(600) / (600 - (rate - f1)),
                                                          rel=0.05)


def test_traffic_leaves_a_growing_queue_and_returns_when_it_drains():
    sets = {1: (3,), 2: (3,), 0: (1, 2)}
    t = 1e-3
    m = np.full((4, 4), INF)
    m[0, 1] = m[0, 2] = t
    m[2, 3] = 3 * t  # the way by 2 is slower when both are idle (twice the marginal delay)
    weights = {0: (255, 0), 1: (255,), 2: (255,)}
    m[1, 3] = (1 + 20) ** 2 * t  # relay 1's queue grew to 20 packets
    history = []
    for _ in range(16):
        weights = mp.gallager_step(sets, weights, m, 3)
        history.append(weights[0])
    assert history[-1] == (0, 255)
    assert history[0] == (255 - mp.MAX_SHIFT, mp.MAX_SHIFT)  # a small step each check
    m[1, 3] = t  # drained
    for _ in range(16):
        weights = mp.gallager_step(sets, weights, m, 3)
    assert weights[0] == (255, 0)


def test_the_splitter_sends_each_hop_its_weight_per_255_packets():
    s = mp.Splitter()
    picks = [s.pick(9, (4, 5, 6), (100, 150, 5)) for _ in range(255)]
    assert (picks.count(4), picks.count(5), picks.count(6)) == (100, 150, 5)
    assert all(s.pick(9, (4, 5), (0, 255)) == 5 for _ in range(10))
    assert s.pick(9, (7,), (255,)) == 7
