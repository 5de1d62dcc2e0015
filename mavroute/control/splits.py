"""The service's multipath part (``serve --paths K``, K > 1): next-hop sets and split weights.

The learner's in-tree of each destination stays the primary (``next_hop`` of every entry, the
path of every flow). Over it, :class:`Splits` gives each UAV that traffic can reach up to K
next hops, loop-free (:func:`~mavroute.control.multipath.next_hop_sets`: each strictly closer
to the destination in the cost to go along the primary tree, or Dijkstra's off it), and their
weights (:func:`~mavroute.control.multipath.gallager_step`; when the steps come is the
:class:`~mavroute.control.install.Installer`'s). An entry carries only the hops of nonzero weight
(ROUTE_NEXT_HOP's extension), so while all traffic stays on the primary the pushed table is
the single-path one byte for byte; a UAV off the primary tree gets an entry only once a
nonzero weight leads to it. Weights are not saved: after a restart they start on the primary.

:meth:`Splits.plan` computes a destination's sets and weights (pure, on the job's matrices);
:meth:`Splits.spread` turns a plan into the entries of the table, keeping the very objects of
the entries that did not change (so they are not pushed again) and remembering the weights.
"""

from __future__ import annotations

import dataclasses
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from ..ids import SLOT_IDS, slot
from ..link.events import RouteUpdate, split_weights
from . import multipath as mp
from .tables import delay_us


@dataclass(frozen=True)
class Plan:
    """One destination's next-hop sets and weights, in slot indices (:mod:`multipath`)."""

    destination: int
    """Its sysid."""
    sets: mp.Sets
    weights: mp.Weights
    potential_s: np.ndarray
    """The cost to go of every slot (the entries' est_delay_us off the primary tree)."""
    used: tuple[int, ...]
    """The slots that traffic from the primary tree reaches over hops of nonzero weight."""


def hop_marginal_s(delay_s: np.ndarray, inputs) -> np.ndarray:
    """The marginal delay of every hop (:func:`.multipath.hop_marginal_delay_s`) of a job's
    priced ``delay_s`` (model or measured delays), with each link's transmission time and
    propagation from the job's ``inputs`` (:class:`~mavroute.control.nodes.DelayInputs`)."""
    g = inputs.link_geometry()
    size = len(delay_s)
    transmission = np.full((size, size), np.inf)
    propagation = np.zeros((size, size))
    cells = np.ix_(g.slots, g.slots)
    transmission[cells] = mp.transmission_s(g.distance_m, g.links, inputs.params,
                                            inputs.packet_bytes)
    propagation[cells] = mp.propagation_s(g.distance_m)
    return mp.hop_marginal_delay_s(delay_s, transmission, propagation)


class Splits:
    """Per destination, the weights of each UAV's next hops (sysids), as last pushed.

    Parameters
    ----------
    paths : int
        K, next hops per (UAV, destination) at most; 1 turns the part off.
    counters : collections.Counter
        The router's: ``weight_moves`` (entries whose weights a step changed).
    """

    def __init__(self, paths: int, counters: Counter | None = None):
        self.paths = paths
        self.counters = Counter() if counters is None else counters
        self._weights: dict[int, dict[int, dict[int, int]]] = {}
        """destination -> UAV -> {hop: weight} (the UAVs with an entry from a plan)."""

    @property
    def enabled(self) -> bool:
        return self.paths > 1

    def plan(self, destination: int, tree: Mapping[int, RouteUpdate], delay_s: np.ndarray,
             marginal_s: np.ndarray | None) -> Plan:
        """The sets over the primary ``tree`` (UAV -> its entry) and their weights: carried
        over from the last :meth:`spread` where a UAV's primary stayed (a UAV whose learner
        chose another next hop sends all on it), then one Gallager step on ``marginal_s``
        (None: no step)."""
        dest = slot(destination)
        primary = {slot(n): slot(u.next_hop) for n, u in tree.items() if u.next_hop}
        potential = mp.cost_to_go(delay_s, dest, primary)
        sets = mp.next_hop_sets(delay_s, dest, self.paths, primary)
        had = {}  # the weights of each UAV whose primary stayed (a new one takes all)
        for uav, hw in self._weights.get(destination, {}).items():
            hops = sets.get(slot(uav))
            if hops and SLOT_IDS[hops[0]] == next(iter(hw)):
                had[slot(uav)] = {slot(h): w for h, w in hw.items()}
        weights = mp.carry_weights(sets, had)
        if marginal_s is not None:
            weights = mp.gallager_step(sets, weights, marginal_s, dest)
        used = mp.used_nodes(sets, sorted(primary), weights)
        return Plan(destination, sets, weights, potential, tuple(used))

    def moved(self, plan: Plan, tree: Mapping[int, RouteUpdate]) -> bool:
        """True when :meth:`spread` of ``plan`` over ``tree`` would split some UAV's traffic
        otherwise than the last spread did (a push is due)."""
        def split(weights):
            return {uav: tuple(hw.items()) for uav, hw in weights.items() if len(hw) > 1}

        had = self._weights.get(plan.destination, {})
        return split(_splits(plan, tree)) != split(had)

    def spread(self, plan: Plan, tree: Mapping[int, RouteUpdate],
               old: Mapping[int, RouteUpdate], version: int, time_usec: int
               ) -> dict[int, RouteUpdate]:
        """The entries of ``plan``'s destination: ``tree``'s (the primary), each with its
        hops of nonzero weight, and one for every UAV off the tree that a nonzero weight leads
        to. An entry that did not change is the very object of ``tree`` (or, off the tree, of
        ``old``); a changed one carries ``version`` and ``time_usec``."""
        destination = plan.destination
        out = dict(tree)
        hops_to_go: dict[int, int] = {slot(destination): 0}
        remembered = _splits(plan, tree)
        for uav, pushed in remembered.items():
            node = slot(uav)
            alternates = tuple(pushed)[1:]
            weights = tuple(pushed.values()) if alternates else ()
            base = tree.get(uav)
            if base is not None:
                if (base.alternates, base.weights) != (alternates, weights):
                    self.counters["weight_moves"] += 1
                    base = dataclasses.replace(base, alternates=alternates, weights=weights,
                                               route_version=version, time_usec=time_usec)
                out[uav] = base
                continue
            entry = RouteUpdate(uav, 0, destination, next(iter(pushed)),
                                _hops_to_go(plan, node, hops_to_go),
                                delay_us(float(plan.potential_s[node])), version, 0,
                                time_usec, alternates, weights)
            before = old.get(uav)
            if before is not None and _same_split(before, entry):
                entry = before
            out[uav] = entry
        for uav, base in tree.items():
            if uav not in remembered and base.alternates:  # single-path again
                self.counters["weight_moves"] += 1
                out[uav] = dataclasses.replace(base, alternates=(), weights=(),
                                               route_version=version, time_usec=time_usec)
        self._weights[destination] = remembered
        return out

    @staticmethod
    def view(table: Mapping[int, RouteUpdate]) -> dict[str, list[list[int]]]:
        """target -> [[hop, weight], ...] of one destination's entries (for /api/state)."""
        return {str(t): [[h, w] for h, w in zip(_hops(u), split_weights(_hops(u), u.weights))]
                for t, u in sorted(table.items())}


def _hops(u: RouteUpdate) -> tuple[int, ...]:
    return () if u.next_hop == 0 else (u.next_hop, *u.alternates)


def _splits(plan: Plan, tree: Mapping[int, RouteUpdate]) -> dict[int, dict[int, int]]:
    """UAV -> {hop: weight} as :meth:`Splits.spread` pushes them: for each used UAV its
    primary and its hops of nonzero weight; a UAV of ``tree`` whose learner's hop is not the
    set's first (zero hop delays) is left single-path, out of the result."""
    out = {}
    for node in plan.used:
        uav = SLOT_IDS[node]
        pushed = _pushed(plan, node)
        base = tree.get(uav)
        if base is not None and base.next_hop and next(iter(pushed)) != base.next_hop:
            continue
        out[uav] = pushed
    return out


def _pushed(plan: Plan, node: int) -> dict[int, int]:
    """hop sysid -> weight of ``node``'s set as pushed: the primary, then the hops of nonzero
    weight."""
    hops, weights = plan.sets[node], plan.weights[node]
    out = {SLOT_IDS[hops[0]]: weights[0]}
    out.update((SLOT_IDS[h], w) for h, w in zip(hops[1:], weights[1:]) if w > 0)
    return out


def _hops_to_go(plan: Plan, node: int, memo: dict[int, int]) -> int:
    """Hops from ``node`` to the destination along the first hop of each set."""
    chain = []
    while node not in memo:
        chain.append(node)
        node = plan.sets[node][0]
    count = memo[node]
    for n in reversed(chain):
        count += 1
        memo[n] = count
    return count


def _same_split(a: RouteUpdate, b: RouteUpdate) -> bool:
    return (a.next_hop, a.hops_to_go, a.flags, a.alternates, a.weights) == \
        (b.next_hop, b.hops_to_go, b.flags, b.alternates, b.weights)
