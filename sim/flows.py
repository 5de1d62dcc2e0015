"""Which flows to route so that the attack matters: pairs whose optimal path it cuts.

A random source/destination pair in a dense 20-UAV swarm is often one or two hops apart, and
the attacker's top-K NIRM UAVs then miss its path entirely, which demonstrates nothing. This
module draws seeded pairs and keeps a set in which at least one flow's optimal path crosses a
target, every flow has a relay (two hops or more), every flow can still be routed after the
attack, and no two flows share a destination (a UAV keeps one next hop per destination).
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import lru_cache

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from mavroute import importance
from mavroute.topology import Topology

Flow = tuple[int, int]


class _AllPairs:
    """Every optimal path of one topology from a single all-pairs Dijkstra run."""

    def __init__(self, truth: Topology):
        finite = np.isfinite(truth.delay_s)
        rows, cols = np.nonzero(finite)
        graph = csr_matrix((truth.delay_s[rows, cols], (rows, cols)), shape=truth.delay_s.shape)
        self.truth = truth
        self.dist_s, self.pred = dijkstra(graph, directed=True, return_predecessors=True)

    def path(self, flow: Flow) -> list[int] | None:
        """The optimal path of ``flow`` as ids; None when unreachable."""
        s, d = self.truth.index(flow[0]), self.truth.index(flow[1])
        if not np.isfinite(self.dist_s[s, d]):
            return None
        path = [d]
        while path[-1] != s:
            path.append(int(self.pred[s, path[-1]]))
        return self.truth.node_ids(reversed(path))


def hit_flows(truth: Topology, flows: Sequence[Flow], targets: Sequence[int]) -> list[Flow]:
    """The flows whose optimal path on ``truth`` runs through one of ``targets``."""
    paths = _AllPairs(truth)
    return [f for f in flows if set((paths.path(f) or [])[1:-1]) & set(targets)]


def pick_flows(truth: Topology, n_flows: int, k: int, seed: int = 0) -> list[Flow]:
    """Up to ``n_flows`` seeded flows that the top-``k`` NIRM attack visibly affects.

    Parameters
    ----------
    truth : Topology
        The intact swarm.
    n_flows : int
        Flows wanted. Fewer are returned when the swarm cannot supply that many.
    k : int
        Size of the attack the flows are chosen for (the targets are the top-``k`` NIRM UAVs
        that are no flow's endpoint, static ranking, as :func:`sim.attacker.choose_targets`).
    seed : int

    Returns
    -------
    list of (source, destination)
        The first flow is cut by the attack. Empty when no pair qualifies (a swarm too
        sparse or too dense for a k-node attack to cut any relayed path).
    """
    graph = truth.graph()
    graph.remove_nodes_from(truth.attacked)
    rank = importance.ranking(importance.nirm(graph))
    intact = _AllPairs(truth)

    @lru_cache(maxsize=None)
    def after(targets: tuple[int, ...]) -> _AllPairs:
        return _AllPairs(truth.with_attacked(targets))

    def acceptable(flows: list[Flow]) -> bool:
        """At least one flow is cut by the attack, and every flow survives it."""
        protected = {n for f in flows for n in f}
        targets = tuple([n for n in rank if n not in protected][:k])
        cut = any(set(intact.path(f)[1:-1]) & set(targets) for f in flows)
        return cut and all(after(targets).path(f) is not None for f in flows)

    rng = np.random.default_rng(seed)
    ids = [i for i in truth.ids if i not in truth.attacked]
    pairs = [(s, d) for s in ids for d in ids if s != d]
    relayed = [pairs[i] for i in rng.permutation(len(pairs))
               if len(intact.path(pairs[i]) or ()) >= 3]
    first = next((f for f in relayed if acceptable([f])), None)
    if first is None:
        return []
    chosen = [first]
    for flow in relayed:
        if len(chosen) >= n_flows:
            break
        if flow[1] not in {d for _, d in chosen} and acceptable(chosen + [flow]):
            chosen.append(flow)
    return chosen
