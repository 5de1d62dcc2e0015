"""How important is this node: NIRM (Sec. III-A, eq. (8)-(10)) and the baseline rankings.

Every ranking has the same shape as NIRM: ``f(graph) -> {node: score}``, higher is more
important. :func:`attack_order` turns a ranking into the attacker's target list, computed
once on the intact graph (static, the default) or again after each removal (sequential).
:func:`attack_targets` is that list for a swarm's :class:`~mavroute.topology.Topology`: the
one attack selection of ``mavroute route``, the simulator and the experiments.
"""

from __future__ import annotations

import weakref
from collections.abc import Callable, Collection

import networkx as nx
import numpy as np

Scores = dict[int, float]


def edge_importance(graph: nx.Graph, i, j) -> float:
    """I_ij of eq. (10): Z * 2 / (m + 2), with Z = (k_i - m - 1)(k_j - m - 1).

    m is the number of triangles that contain edge ij, i.e. the common neighbours of i and j.
    """
    k_i, k_j = graph.degree(i), graph.degree(j)
    m = len(set(graph[i]) & set(graph[j]) - {i, j})
    z = (k_i - m - 1) * (k_j - m - 1)
    return z * 2.0 / (m + 2)


def edge_share(graph: nx.Graph, i, j) -> float:
    """W_ij of eq. (9): the part of I_ij that node i takes, I_ij (k_i - 1) / (k_i + k_j - 2).

    W_ij + W_ji = I_ij. For an isolated pair (k_i + k_j - 2 = 0) the share is 0.
    """
    k_i, k_j = graph.degree(i), graph.degree(j)
    denominator = k_i + k_j - 2
    if denominator == 0:
        return 0.0
    return edge_importance(graph, i, j) * (k_i - 1) / denominator


def nirm(graph: nx.Graph) -> Scores:
    """NIRM node importance, eq. (8): L_i = k_i + sum over neighbours j of W_ij.

    This is the DIL measure of Liu et al., Physica A 452 (2016), which the paper's attacker
    uses to pick its targets.

    Parameters
    ----------
    graph : networkx.Graph
        Undirected, without self-loops.

    Returns
    -------
    dict
        Node -> L_i.

    Examples
    --------
    Two hubs joined by a bridge: u has 2 leaves, v has 3. The bridge has m = 0 triangles, so
    Z = (3 - 1)(4 - 1) = 6 and I_uv = 6; u takes 6 * 2/5 = 2.4 and v takes 6 * 3/5 = 3.6.

    >>> g = nx.Graph([("u", "v"), ("u", 1), ("u", 2), ("v", 3), ("v", 4), ("v", 5)])
    >>> s = nirm(g)
    >>> round(s["u"], 6), round(s["v"], 6), s[1]
    (5.4, 7.6, 1.0)

    The triangle counts m of every edge come from one product of the adjacency matrix with
    itself (common neighbours), not a set intersection per edge, so a dense swarm of
    thousands of UAVs ranks in seconds. The arithmetic per edge and the order of the sums are
    those of :func:`edge_share`, so the scores equal it exactly.
    """
    nodes = list(graph)
    if not nodes:
        return {}
    index = {node: k for k, node in enumerate(nodes)}
    adjacency = nx.to_numpy_array(graph, nodelist=nodes, weight=None, dtype=float)
    np.fill_diagonal(adjacency, 0.0)
    common = adjacency @ adjacency          # common[i, j]: neighbours shared by i and j
    degrees = dict(graph.degree())
    scores_out = {}
    for i in nodes:
        k_i = degrees[i]
        shared = common[index[i]].tolist()
        total = 0
        for j in graph[i]:
            if j == i:
                continue
            k_j = degrees[j]
            denominator = k_i + k_j - 2
            if denominator == 0:
                total += 0.0
                continue
            m = int(shared[index[j]])
            z = (k_i - m - 1) * (k_j - m - 1)
            total += z * 2.0 / (m + 2) * (k_i - 1) / denominator     # W_ij, eq. (9)-(10)
        scores_out[i] = k_i + total
    return scores_out


def degree(graph: nx.Graph) -> Scores:
    """Degree centrality (DC): the number of live links of each node."""
    return {i: float(k) for i, k in graph.degree()}


def closeness(graph: nx.Graph) -> Scores:
    """Closeness centrality (CC), hop count, as networkx computes it."""
    return dict(nx.closeness_centrality(graph))


def betweenness(graph: nx.Graph) -> Scores:
    """Betweenness centrality (BC), hop count, as networkx computes it."""
    return dict(nx.betweenness_centrality(graph))


def random(graph: nx.Graph, seed: int = 0) -> Scores:
    """Random importance: a seeded uniform score per node (the random-attack baseline)."""
    rng = np.random.default_rng(seed)
    nodes = sorted(graph)
    return dict(zip(nodes, rng.random(len(nodes)).tolist()))


METHODS: dict[str, Callable[..., Scores]] = {
    "nirm": nirm,
    "degree": degree,
    "closeness": closeness,
    "betweenness": betweenness,
    "random": random,
}
"""Ranking name -> function, as ``mavroute rank --method`` names them."""


def scores(graph: nx.Graph, method: str = "nirm", seed: int = 0) -> Scores:
    """Scores of ``method`` (a key of :data:`METHODS`). Raises ValueError for another name."""
    if method not in METHODS:
        raise ValueError(f"unknown ranking {method!r}; choose from {', '.join(METHODS)}")
    if method == "random":
        return random(graph, seed=seed)
    return METHODS[method](graph)


def ranking(score: Scores) -> list:
    """Nodes ordered most important first; ties go to the smaller node id."""
    return sorted(score, key=lambda node: (-score[node], node))


def attack_order(graph: nx.Graph, k: int, method: str = "nirm", sequential: bool = False,
                 protected: Collection = (), seed: int = 0) -> list:
    """The deliberate attacker's targets: the ``k`` most important nodes, never ``protected``.

    Parameters
    ----------
    graph : networkx.Graph
        The intact network.
    k : int
        Number of nodes to destroy (fewer are returned if the graph has fewer candidates).
    method : str
        A ranking of :data:`METHODS`.
    sequential : bool
        False (default): rank once on the intact graph. True: rank again after each removal.
    protected : collection
        Nodes never attacked, such as a flow's source and destination.

    Examples
    --------
    >>> g = nx.Graph([("u", "v"), ("u", 1), ("u", 2), ("v", 3), ("v", 4), ("v", 5)])
    >>> attack_order(g, 1), attack_order(g, 1, protected={"v"})
    (['v'], ['u'])
    """
    if k < 0:
        raise ValueError(f"k must be >= 0, got {k}")
    protected = set(protected)
    if not sequential:
        order = [n for n in ranking(scores(graph, method, seed)) if n not in protected]
        return order[:k]
    remaining, chosen = graph.copy(), []
    while len(chosen) < k:
        candidates = [n for n in ranking(scores(remaining, method, seed)) if n not in protected]
        if not candidates:
            break
        chosen.append(candidates[0])
        remaining.remove_node(candidates[0])
    return chosen


def attack_targets(topology, k: int, protected: Collection[int] = (), method: str = "nirm",
                   sequential: bool = False, seed: int = 0) -> list[int]:
    """The deliberate attacker's ``k`` targets in a :class:`~mavroute.topology.Topology`.

    UAVs already attacked in ``topology`` are left out of the ranking graph, and ``protected``
    ids (a flow's source and destination) are never chosen. This is the one attack selection
    that ``mavroute route`` (through :func:`mavroute.recovery.recover_route`), the simulator, the
    experiments and the benchmarks use.

    Parameters
    ----------
    topology : Topology
    k : int
        Number of UAVs to destroy (fewer when fewer are left).
    protected : collection of int
        Ids never attacked.
    method, sequential, seed
        As for :func:`attack_order`; the paper's attack is NIRM, static (the default).

    Returns
    -------
    list of int
        Ids, most important first.

    Examples
    --------
    >>> from mavroute.topology import build_topology
    >>> topo = build_topology([1, 2, 3], [[0, 0, 0], [100, 0, 0], [200, 0, 0]], [1, 1, 1],
    ...                       links=[(1, 2), (2, 3)])
    >>> attack_targets(topo, 1), attack_targets(topo, 1, protected={2})
    ([2], [1])
    """
    if sequential:
        return attack_order(_ranking_graph(topology), k, method, sequential=True,
                            protected=set(protected), seed=seed)
    if k < 0:
        raise ValueError(f"k must be >= 0, got {k}")
    rankings = _STATIC_RANKINGS.setdefault(topology, {})
    order = rankings.get((method, seed))
    if order is None:  # a static ranking does not depend on protected: rank once per topology
        order = rankings[(method, seed)] = ranking(scores(_ranking_graph(topology), method, seed))
    protected = set(protected)
    return [n for n in order if n not in protected][:k]


_STATIC_RANKINGS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
"""Topology -> {(method, seed): static ranking}; a Topology is immutable, so it is ranked once."""


def _ranking_graph(topology) -> nx.Graph:
    """The graph the attacker ranks: the topology without its attacked UAVs."""
    graph = topology.graph()
    graph.remove_nodes_from(topology.attacked)
    return graph
