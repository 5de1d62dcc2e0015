"""Which flows to route so that the attack matters: pairs whose optimal path it cuts.

A random source/destination pair in a dense 20-UAV swarm is often one or two hops apart, and
the attacker's top-K NIRM UAVs then miss its path entirely, which demonstrates nothing. This
module draws seeded pairs and keeps a set in which at least one flow's optimal path crosses a
target, every flow has a relay (two hops or more), every flow can still be routed after the
attack, and no two flows share a destination (a UAV keeps one next hop per destination).

Sometimes no pair qualifies: NIRM ranks by topology, eq. (8)-(10), while the least-delay
paths avoid UAVs with long queues, eq. (12), and in some swarms the top-ranked UAVs all have
long queues and relay nothing. Then the flows are relayed pairs that the attack misses.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import lru_cache

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from mavroute import importance
from mavroute.ids import Flow
from mavroute.topology import Topology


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


def joined_pairs(truth: Topology) -> list[Flow]:
    """The pairs ``(s, d)``, ``s < d``, of live UAVs that some path joins on ``truth``."""
    paths = _AllPairs(truth)
    ids = [i for i in truth.ids if i not in truth.attacked]
    return [(s, d) for s in ids for d in ids if s < d and paths.path((s, d)) is not None]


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
        that are no flow's endpoint, static ranking: :func:`mavroute.importance.attack_targets`).
    seed : int

    Returns
    -------
    list of (source, destination)
        When some pair qualifies, the first flow is cut by the attack and every flow survives
        it. Otherwise (or with ``k`` 0) relayed flows that survive it. Empty only when no pair
        needs a relay.
    """
    intact = _AllPairs(truth)

    @lru_cache(maxsize=None)
    def after(targets: tuple[int, ...]) -> _AllPairs:
        return _AllPairs(truth.with_attacked(targets))

    def acceptable(flows: list[Flow], need_cut: bool) -> bool:
        """Every flow survives the attack, and (``need_cut``) at least one is cut by it."""
        endpoints = {n for f in flows for n in f}
        targets = tuple(importance.attack_targets(truth, k, protected=endpoints))
        cut = any(set(intact.path(f)[1:-1]) & set(targets) for f in flows)
        return (cut or not need_cut) and all(after(targets).path(f) is not None for f in flows)

    rng = np.random.default_rng(seed)
    ids = [i for i in truth.ids if i not in truth.attacked]
    pairs = [(s, d) for s in ids for d in ids if s != d]
    relayed = [pairs[i] for i in rng.permutation(len(pairs))
               if len(intact.path(pairs[i]) or ()) >= 3]
    need_cut = k > 0
    first = next((f for f in relayed if acceptable([f], need_cut)), None) if need_cut else None
    if first is None:
        need_cut = False
        first = next((f for f in relayed if acceptable([f], False)), None)
        if first is None:
            return []
    chosen = [first]
    for flow in relayed:
        if len(chosen) >= n_flows:
            break
        if flow[1] not in {d for _, d in chosen} and acceptable(chosen + [flow], need_cut):
            chosen.append(flow)
    return chosen
