"""The next-hop tables pushed to the UAVs: one in-tree per destination.

Each destination has one table, target UAV -> the ROUTE_NEXT_HOP it was last pushed. All next
hops pushed for one destination form one in-tree (:func:`merge_paths`): a UAV on two flows'
paths gets one next hop, and following the pushed next hops from any UAV of the tree reaches
the destination without a loop. A flow's path is read from its destination's table
(:meth:`NextHopTables.path`); it is stored nowhere else.

Updates are make-before-break: a recompute's new entries come nearest the destination first,
so no UAV is told a next hop that has no entry yet. An entry whose UAV left every path (the
path moved) is not withdrawn at once: it drains (:meth:`NextHopTables.install`), pointing
straight into the new tree, until its queue can have drained (:func:`drain_bound_s`) or it
has no live link into the tree. An entry is withdrawn when it stops draining, and at once
when its flow is removed or its UAV is destroyed. Its UAV is sent ROUTE_NEXT_HOP with
next_hop 0 and the UNREACHABLE flag at the current route_version (receivers accept an equal
version), repeated like a new update and re-sent by the next :data:`WITHDRAW_REFRESHES`
refreshes. A withdrawal to a destroyed UAV waits until it is restored.

``route_version`` grows by one on every recompute (:func:`version_after`). The wall clock is
read once, for the first version of a run (:func:`version_floor`), so that versions keep
growing across a restart without a state directory; a clock step while the service runs
never moves them, and a floor more than :data:`MAX_VERSION_STEP` ahead of the restored
version is not followed. Past 2^32 - 1 versions wrap to 1: receivers compare them by the wrap
rule (:func:`~mavroute.link.events.route_version_older`). A new update is repeated ``repeats`` times
while it is current (so that one lost datagram does not cost a whole refresh period), and the
refresh re-sends every entry as it was pushed.
"""

from __future__ import annotations

import dataclasses
import math
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Sequence

import numpy as np

from ..ids import slot
from ..link.events import FLAG_UNREACHABLE, RouteUpdate
from .nodes import NodeTable
from .outgoing import Outgoing

UINT32_MAX = 0xFFFF_FFFF
VERSION_EPOCH_UNIX_S = 1_735_689_600
"""2025-01-01 00:00:00 UTC: route_version 0 of the wall-clock floor (:func:`version_floor`)."""
VERSIONS_PER_S = 10
"""Growth of the wall-clock floor of route_version: 10 per second reaches 2^32 - 1 in 13.6
years (mid 2038)."""
MAX_VERSION_STEP = 1 << 30
"""Most the first version of a run moves ahead of the restored one (under half the 32-bit
circle, so that receivers see it as newer by the wrap rule)."""
UNREACHABLE_DELAY_US = UINT32_MAX
"""est_delay_us of an UNREACHABLE update: no finite delay."""
WITHDRAW_REFRESHES = 3
"""Refreshes that re-send a withdrawal after it was first sent (a lost datagram heals), unless
the UAV gets a new entry for that destination first."""
DRAIN_SLACK = 2.0
"""Times the hop delay a draining UAV keeps its entry (:func:`drain_bound_s`)."""
DRAIN_MARGIN_S = 0.5
"""Seconds a draining UAV keeps its entry beyond its scaled hop delay: reports are late."""
DRAIN_KEEP_RATIO = 0.2
"""A draining UAV keeps its old next hop (no push) while the delay through it is at most this
much above the best hop into the tree; past it the entry moves to the best hop (a hop priced
up by its measured loss, such as one out of radio range, is left)."""
WITHDRAW_MEMORY = 512
"""Pending withdrawals kept at most (the oldest is forgotten first): a flood of attacks and
flows cannot grow them."""


def merge_paths(paths: Iterable[Sequence[int] | None], destination: int
                ) -> tuple[dict[int, int], list[list[int] | None]]:
    """Merge paths towards one destination into one loop-free next-hop table (an in-tree).

    Paths are taken in order. Each one claims the next hop of its UAVs until it meets a UAV
    that already has one; from there it follows the table. So a UAV never gets two next hops,
    every entry points to the destination or to a UAV with an entry, and no chain loops.

    Parameters
    ----------
    paths : iterable of sequences or None
        Each path runs from a source to ``destination``, loop-free; None is skipped.
    destination : int

    Returns
    -------
    (table, actual)
        ``table`` maps each UAV to its next hop; ``actual[k]`` is the path the table gives
        the k-th path's source (None where the input was None).

    Examples
    --------
    >>> table, actual = merge_paths([[1, 2, 3, 9], [4, 5, 3, 6, 9]], 9)
    >>> table
    {1: 2, 2: 3, 3: 9, 4: 5, 5: 3}
    >>> actual
    [[1, 2, 3, 9], [4, 5, 3, 9]]
    """
    table: dict[int, int] = {}
    actual: list[list[int] | None] = []
    for path in paths:
        if path is None:
            actual.append(None)
            continue
        taken: list[int] = []
        node = path[0]
        for k, node in enumerate(path):
            if node == destination or node in table:
                break
            table[node] = path[k + 1]
            taken.append(node)
        while node != destination:  # follow the table from the junction
            taken.append(node)
            node = table[node]
        taken.append(destination)
        actual.append(taken)
    return table, actual


def hops_first(updates: Sequence[RouteUpdate]) -> list[RouteUpdate]:
    """``updates`` (of one destination) reordered so that each comes after the updates of the
    UAVs its next hops lead to (the primary and the multipath alternates), else in order.

    >>> u = lambda t, *hops: RouteUpdate(t, 0, 9, hops[0], 1, 0, 1, alternates=hops[1:])
    >>> [x.target_system for x in hops_first([u(1, 2, 3), u(2, 9), u(3, 2)])]
    [2, 3, 1]
    """
    by_target = {u.target_system: u for u in updates}
    out: list[RouteUpdate] = []
    done: set[int] = set()
    started: set[int] = set()  # a loop (never pushed) could not hang it
    for first in updates:
        stack = [(first, False)]
        while stack:
            u, expanded = stack.pop()
            if u.target_system in done:
                continue
            if expanded:
                done.add(u.target_system)
                out.append(u)
                continue
            if u.target_system in started:
                continue
            started.add(u.target_system)
            stack.append((u, True))
            for hop in reversed((u.next_hop, *u.alternates)):
                ahead = by_target.get(hop)
                if ahead is not None and hop not in done and ahead is not u:
                    stack.append((ahead, False))
    return out


def remaining_delays_s(delay_s: np.ndarray, path: Sequence[int]) -> list[float]:
    """Delay from each UAV of ``path`` (sysids) to its end along the path, eq. (6)."""
    idx = [slot(n) for n in path]
    hops = delay_s[idx[:-1], idx[1:]]
    remaining = np.concatenate([np.cumsum(hops[::-1])[::-1], [0.0]])
    return [float(x) for x in remaining]


def drain_bound_s(hop_delay_s: float) -> float:
    """How long a UAV that left a path keeps its entry: :data:`DRAIN_SLACK` times the delay
    of its hop (its reported queue and itself sent at the link's rate, eq. (5)) plus
    :data:`DRAIN_MARGIN_S`.

    >>> drain_bound_s(0.1), drain_bound_s(float("inf"))
    (0.7, 0.5)
    """
    if not math.isfinite(hop_delay_s):
        return DRAIN_MARGIN_S
    return DRAIN_SLACK * max(0.0, hop_delay_s) + DRAIN_MARGIN_S


def into_tree(uav: int, tree: dict[int, RouteUpdate], destination: int, delay_s: np.ndarray,
              attacked: set[int]) -> tuple[int, float] | None:
    """The best hop from ``uav`` (not in ``tree``) straight into the in-tree ``tree`` of
    ``destination``: (next hop, delay to the destination through it), None when ``uav`` has no
    link to the destination or to a routed UAV of the tree. Loop-free: the tree never leads
    back to ``uav``. Destroyed UAVs are not taken.
    """
    best = None
    row = delay_s[slot(uav)]
    for hop in (destination, *tree):
        u = tree.get(hop)
        if hop in attacked or (u is not None and u.next_hop == 0):
            continue
        cost = float(row[slot(hop)]) + (0.0 if u is None else u.est_delay_us / 1e6)
        if math.isfinite(cost) and (best is None or cost < best[1]):
            best = (hop, cost)
    return best


def version_floor(wall_s: float) -> int:
    """The least route_version a recompute at UNIX time ``wall_s`` may carry.

    ``VERSIONS_PER_S`` per second since :data:`VERSION_EPOCH_UNIX_S`, clamped to 0..2^32 - 1.
    A service restarted without its state starts above every version its previous run
    pushed, unless that run recomputed faster than ``VERSIONS_PER_S`` per second over its
    last stretch (each version is ``max(last + 1, floor)``) or the clock stepped back.

    Examples
    --------
    >>> version_floor(VERSION_EPOCH_UNIX_S + 1.25), version_floor(0.0), version_floor(1e12)
    (12, 0, 4294967295)
    """
    floor = int((wall_s - VERSION_EPOCH_UNIX_S) * VERSIONS_PER_S)
    return min(UINT32_MAX, max(0, floor))


def version_after(last: int, floor: int = 0) -> int:
    """The route_version after ``last``: one more, or ``floor`` when that is ahead of ``last``
    by less than :data:`MAX_VERSION_STEP` on the 32-bit circle (any floor when ``last`` is 0,
    "none yet"); after 2^32 - 1 comes 1.

    Examples
    --------
    >>> version_after(7), version_after(7, 500), version_after(7, 3), version_after(0xFFFFFFFF)
    (8, 500, 8, 1)
    >>> version_after(0xFFFFFFFF, 600_000_000)  # after a clock far ahead, set right again
    600000000
    >>> version_after(600_000_000, 0xFFFFFFFF)  # a floor far ahead is not followed
    600000001
    >>> version_after(0, 2_000_000_000), version_after(0)
    (2000000000, 1)
    """
    if last == 0:
        return max(floor, 1)
    ahead = (floor - last) & UINT32_MAX
    step = ahead if 1 < ahead <= MAX_VERSION_STEP else 1
    return ((last + step) & UINT32_MAX) or 1


def delay_us(delay_s: float) -> int:
    """A delay as a uint32 count of microseconds (saturating)."""
    if not math.isfinite(delay_s):
        return UNREACHABLE_DELAY_US
    return min(UINT32_MAX - 1, max(0, round(delay_s * 1e6)))


class NextHopTables:
    """Per destination, target sysid -> the last ROUTE_NEXT_HOP pushed to it.

    Attributes
    ----------
    route_version : int
        Version of the last recompute (0 before the first).
    """

    def __init__(self, counters: Counter | None = None) -> None:
        self.counters = Counter() if counters is None else counters
        """``drain_kept`` (entries kept after their UAV left a path), ``drain_withdrawn``
        (those withdrawn later: drained, or no link into the tree), ``withdrawals`` (all)."""
        self.route_version = 0
        self._floor_read = False  # the wall clock gave this run's first version
        self._entries: dict[int, dict[int, RouteUpdate]] = {}
        self._repeat: dict[tuple[int, int], list] = {}  # (dest, target) -> [update, left]
        self._withdrawn: dict[tuple[int, int], list] = {}  # (dest, target) -> [update, left]
        self._unsent: list[RouteUpdate] = []  # withdrawals made outside a recompute
        self._drain_until: dict[tuple[int, int], float] = {}  # (dest, target) -> deadline

    def __len__(self) -> int:
        """Destinations with a table."""
        return len(self._entries)

    def next_version(self, wall_s: float | None = None) -> int:
        """Start a recompute: the route_version its updates carry.

        One more than the last (:func:`version_after`); the first of a run is at least
        :func:`version_floor` of ``wall_s`` (UNIX seconds; None: no floor) when that is less
        than :data:`MAX_VERSION_STEP` ahead, so versions keep growing across a restart
        without a state directory. Later calls ignore ``wall_s``: a wall clock stepped while
        the service runs (14 years ahead for a second, say) never moves the versions. They
        wrap from 2^32 - 1 to 1, never saturate: receivers compare them by the wrap rule.
        """
        floor = 0
        if wall_s is not None and not self._floor_read:
            self._floor_read = True
            floor = version_floor(wall_s)
        self.route_version = version_after(self.route_version, floor)
        return self.route_version

    # --- views -----------------------------------------------------------------------------

    def table(self, destination: int) -> dict[int, RouteUpdate]:
        """The current entries for ``destination``: target sysid -> its last pushed update."""
        return dict(self._entries.get(destination, {}))

    def hops(self) -> Iterator[tuple[int, int]]:
        """(target, next hop) of every hop of every entry, the multipath ones and the draining
        ones included (withdrawals have none)."""
        for entries in self._entries.values():
            for target, u in entries.items():
                if u.next_hop:
                    yield target, u.next_hop
                    for hop in u.alternates:
                        yield target, hop

    def entry(self, destination: int, target: int) -> RouteUpdate | None:
        """``target``'s current entry for ``destination``, or None."""
        return self._entries.get(destination, {}).get(target)

    def next_hops(self, destination: int) -> dict[int, int]:
        """target sysid -> next hop for ``destination`` (0 for UNREACHABLE)."""
        return {n: u.next_hop for n, u in self._entries.get(destination, {}).items()}

    def path(self, source: int, destination: int) -> list[int] | None:
        """The path the pushed next hops give ``source``; None when they give none."""
        entries = self._entries.get(destination)
        if not entries:
            return None
        path, node = [source], source
        while node != destination:
            update = entries.get(node)
            if update is None or update.next_hop == 0 or len(path) > len(entries):
                return None
            node = update.next_hop
            path.append(node)
        return path

    def tree(self, destination: int, sources: Iterable[int]) -> dict[int, RouteUpdate]:
        """The entries on the pushed paths of ``sources`` (a source with none: its own entry,
        e.g. UNREACHABLE), the primary in-tree that :meth:`install` keeps for kept flows."""
        entries = self._entries.get(destination, {})
        out = {}
        for s in sources:
            path = self.path(s, destination)
            for n in (path[:-1] if path else (s,)):
                if n in entries:
                    out[n] = entries[n]
        return out

    def updates(self, held: Callable[[int], bool] | None = None) -> list[RouteUpdate]:
        """Every current entry and every pending withdrawal (what a refresh re-sends).

        ``held(target)`` True leaves that UAV out (a destroyed or silent one): its entries are
        not returned, and its withdrawals are kept back until it is not held. Each withdrawal
        returned counts as one of its :data:`WITHDRAW_REFRESHES`.
        """
        out = [u for entries in self._entries.values() for u in entries.values()
               if held is None or not held(u.target_system)]
        for key, state in list(self._withdrawn.items()):
            update, left = state
            if held is not None and held(update.target_system):
                continue
            out.append(update)
            if left <= 1:
                del self._withdrawn[key]
            else:
                state[1] = left - 1
        return out

    def withdrawals(self) -> list[RouteUpdate]:
        """The withdrawals still to be re-sent (a view)."""
        return [state[0] for state in self._withdrawn.values()]

    def take_unsent(self) -> list[RouteUpdate]:
        """The withdrawals made since the last call by :meth:`keep` or :meth:`drop` (a flow
        was removed): send them now."""
        unsent, self._unsent = self._unsent, []
        return unsent

    def _withdraw(self, destination: int, old: dict[int, RouteUpdate], new: dict[int, RouteUpdate],
                  time_usec: int | None = None) -> list[RouteUpdate]:
        """Withdraw every entry of ``old`` that ``new`` does not hold; forget the withdrawals
        of UAVs that ``new`` gives an entry."""
        for target in new:
            self._withdrawn.pop((destination, target), None)
        out = []
        for target, before in old.items():
            if target in new or before.next_hop == 0:
                continue  # still routed, or told UNREACHABLE already
            u = RouteUpdate(target, 0, destination, 0, 0, UNREACHABLE_DELAY_US,
                            self.route_version, FLAG_UNREACHABLE,
                            before.time_usec if time_usec is None else time_usec)
            self._withdrawn.pop((destination, target), None)  # the newest last
            self._withdrawn[(destination, target)] = [u, WITHDRAW_REFRESHES]
            out.append(u)
        for target in old:
            if target not in new:
                self._drain_until.pop((destination, target), None)
        self.counters["withdrawals"] += len(out)
        while len(self._withdrawn) > WITHDRAW_MEMORY:
            del self._withdrawn[next(iter(self._withdrawn))]
        return out

    # --- changes ---------------------------------------------------------------------------

    def install(self, destination: int, kept: Sequence[int],
                fresh: Sequence[tuple[int, list[int] | None, int]], delay_s: np.ndarray,
                attacked: set[int], time_usec: int, now: float | None = None,
                spread: Callable[[dict, dict], dict] | None = None
                ) -> tuple[list[RouteUpdate], list[tuple[list[int] | None, float]]]:
        """Replace the table of ``destination`` with one in-tree of the kept and fresh routes,
        make-before-break.

        A UAV whose entry is on no route any more drains (:meth:`_drain`): it keeps an entry
        into the new tree until ``now`` plus its :func:`drain_bound_s` (kept from when it
        first left), then :meth:`expire_drained` withdraws it. It is withdrawn at once when
        it is destroyed or has no link into the tree, and always with ``now`` None.

        Parameters
        ----------
        kept : sources whose flows keep their routes (merged first, so they do not move).
        fresh : (source, learned path or None, flags) of the flows just recomputed.
        delay_s : the delay matrix the fresh paths were learned on (for est_delay_us and the
            links of the draining UAVs).
        attacked : sysids destroyed (an unreachable one is not told so).
        now : the router's clock, seconds (None: no draining).
        spread : multipath (:meth:`~mavroute.control.splits.Splits.spread`), optional:
            ``spread(tree, old)`` gives the entries of the primary in-tree ``tree`` with their
            further next hops and the UAVs those lead to, the unchanged ones as the same
            objects (of ``tree``, or of ``old`` the table before); the changed are pushed.

        Returns
        -------
        (updates, routes)
            The new ROUTE_NEXT_HOP updates, nearest the destination first (fewest
            ``hops_to_go``), then the withdrawals; and for each fresh flow the path the table
            now gives it with that path's delay (``inf`` when unreachable).
        """
        version = self.route_version
        kept_paths = [self.path(s, destination) for s in kept]
        _, actual = merge_paths(kept_paths + [p for _, p, _ in fresh], destination)
        old = self._entries.get(destination, {})
        new: dict[int, RouteUpdate] = {}
        for source, path in zip(kept, actual[:len(kept)]):
            for n in (path[:-1] if path else (source,)):
                if n in old:
                    new[n] = old[n]
        updates: list[RouteUpdate] = []
        routes: list[tuple[list[int] | None, float]] = []
        for (source, _, flags), path in zip(fresh, actual[len(kept):]):
            if path is None:
                routes.append((None, math.inf))
                if source not in attacked and source not in new:
                    u = RouteUpdate(source, 0, destination, 0, 0, UNREACHABLE_DELAY_US, version,
                                    flags | FLAG_UNREACHABLE, time_usec)
                    new[source] = u
                    updates.append(u)
                continue
            remaining = remaining_delays_s(delay_s, path)
            routes.append((path, remaining[0]))
            for k, n in enumerate(path[:-1]):
                if n in new:  # the junction: the rest is already installed
                    break
                u = RouteUpdate(n, 0, destination, path[k + 1], len(path) - 1 - k,
                                delay_us(remaining[k]), version, flags, time_usec)
                new[n] = u
                updates.append(u)
        if spread is not None:
            new = self._spread(new, old, updates, spread)
        for n in new:
            self._drain_until.pop((destination, n), None)  # on a route again
        if now is not None:
            updates += self._drain(destination, old, new, delay_s, attacked, time_usec, now)
        updates.sort(key=lambda u: u.hops_to_go)  # nearest the destination first
        if any(u.alternates for u in updates):
            updates = hops_first(updates)
        self._entries[destination] = new
        updates += self._withdraw(destination, old, new, time_usec)
        return updates, routes

    @staticmethod
    def _spread(tree: dict[int, RouteUpdate], old: dict[int, RouteUpdate],
                updates: list[RouteUpdate], spread: Callable[[dict, dict], dict]
                ) -> dict[int, RouteUpdate]:
        """The entries ``spread`` makes of ``tree``; each that changed replaces its update in
        ``updates`` (a fresh entry) or joins them."""
        entries = spread(tree, old)
        index = {id(u): k for k, u in enumerate(updates)}
        for target, u in entries.items():
            before = tree.get(target, old.get(target))
            if u is before:
                continue
            k = index.get(id(tree.get(target)))
            if k is not None:
                updates[k] = u
            else:
                updates.append(u)
        return entries

    def _drain(self, destination: int, old: dict[int, RouteUpdate], tree: dict[int, RouteUpdate],
               delay_s: np.ndarray, attacked: set[int], time_usec: int, now: float
               ) -> list[RouteUpdate]:
        """Add to ``tree`` an entry for each UAV of ``old`` on no route of it (a UAV that left
        a path, or one draining already) that is not destroyed, not past its deadline and has
        a link into ``tree`` (:func:`into_tree`); returns the entries that changed.

        The entry points straight into the tree, single-path (a multipath split's other hops
        are dropped: they may drain and go first), so the table stays loop-free: through its
        old next hop while that still leads in within :data:`DRAIN_KEEP_RATIO` of the best
        hop's delay (no push), else through the best (:func:`into_tree`); its deadline
        is set when the UAV first leaves: ``now`` plus :func:`drain_bound_s` of its hop.
        """
        changed: list[RouteUpdate] = []
        routed = dict(tree)  # the draining UAVs point into the routes only
        for target, before in old.items():
            if target in tree or before.next_hop == 0 or target in attacked:
                continue
            key = (destination, target)
            hop = into_tree(target, routed, destination, delay_s, attacked)
            ahead = routed.get(before.next_hop)
            if hop is not None and before.next_hop not in attacked and \
                    (before.next_hop == destination or (ahead is not None and ahead.next_hop)):
                old_s = float(delay_s[slot(target), slot(before.next_hop)]) + \
                    (0.0 if ahead is None else ahead.est_delay_us / 1e6)
                if old_s <= hop[1] * (1.0 + DRAIN_KEEP_RATIO):
                    hop = (before.next_hop, hop[1])  # its next hop still leads in: no push
            if hop is None or self._drain_until.get(key, math.inf) <= now:
                if key in self._drain_until:
                    self.counters["drain_withdrawn"] += 1
                continue
            next_hop, cost = hop
            if key not in self._drain_until:
                self.counters["drain_kept"] += 1
                self._drain_until[key] = now + drain_bound_s(
                    float(delay_s[slot(target), slot(next_hop)]))
            u = before
            if before.next_hop != next_hop:
                ahead = routed.get(next_hop)
                u = RouteUpdate(target, 0, destination, next_hop,
                                1 + (0 if ahead is None else ahead.hops_to_go), delay_us(cost),
                                self.route_version, 0, time_usec)
                changed.append(u)
            elif before.alternates:  # a split's other hops may be withdrawn first: drop them
                u = dataclasses.replace(before, alternates=(), weights=(),
                                        route_version=self.route_version, time_usec=time_usec)
                changed.append(u)
            tree[target] = u
        return changed

    def unlinked_hop(self, destination: int, delay_s: np.ndarray) -> bool:
        """True when an entry of ``destination`` has a hop (its next hop or a multipath one)
        with no link in ``delay_s`` (slot-indexed, ``inf``: no link)."""
        for target, u in self._entries.get(destination, {}).items():
            if u.next_hop and not all(math.isfinite(float(delay_s[slot(target), slot(h)]))
                                      for h in (u.next_hop, *u.alternates)):
                return True
        return False

    def destinations(self) -> list[int]:
        """The destinations with entries."""
        return list(self._entries)

    def next_drain_s(self) -> float | None:
        """When the next draining entry is due its withdrawal (None: none drains)."""
        return min(self._drain_until.values(), default=None)

    def expire_drained(self, now: float) -> list[RouteUpdate]:
        """Withdraw the draining entries whose deadline is ``now`` or past: their withdrawals."""
        out: list[RouteUpdate] = []
        for key, until in list(self._drain_until.items()):
            if until > now:
                continue
            destination, target = key
            entries = self._entries.get(destination, {})
            gone = {target: entries.pop(target)} if target in entries else {}
            del self._drain_until[key]
            self.counters["drain_withdrawn"] += 1
            out += self._withdraw(destination, gone, entries)
        return out

    def keep(self, destination: int, sources: Iterable[int]) -> None:
        """Keep only the entries on the paths of ``sources`` (a flow to ``destination`` was
        removed); the others are withdrawn (:meth:`take_unsent`)."""
        old = self._entries.get(destination, {})
        keep = {n for s in sources for n in (self.path(s, destination) or (s,))}
        todo = [n for n in keep if n in old]
        while todo:  # and the UAVs their further next hops (multipath) lead to
            u = old[todo.pop()]
            for hop in (u.next_hop, *u.alternates):
                if hop not in keep and hop in old:
                    keep.add(hop)
                    todo.append(hop)
        keep.discard(destination)
        new = self._entries[destination] = {n: u for n, u in old.items() if n in keep}
        self._unsent += self._withdraw(destination, old, new)

    def drop(self, destination: int) -> None:
        """Forget the table of ``destination`` (no flow to it is left); its entries are
        withdrawn (:meth:`take_unsent`)."""
        old = self._entries.pop(destination, {})
        self._unsent += self._withdraw(destination, old, {})

    # --- repeats ---------------------------------------------------------------------------

    def repeat(self, updates: Iterable[RouteUpdate], times: int) -> None:
        """Re-send each of ``updates`` ``times`` more times while it is current."""
        for u in updates:
            self._repeat[(u.destination, u.target_system)] = [u, times]

    def repeats_left(self) -> bool:
        return bool(self._repeat)

    def clear_repeats(self) -> None:
        """Forget pending repeats (a refresh re-sends every entry anyway)."""
        self._repeat.clear()

    def due_repeats(self) -> list[RouteUpdate]:
        """The new updates still due a repeat that are still the current entry (or the
        pending withdrawal)."""
        due = []
        for key, state in list(self._repeat.items()):
            update, left = state
            dest, target = key
            withdrawal = self._withdrawn.get(key)
            current = self._entries.get(dest, {}).get(target) is update or \
                (withdrawal is not None and withdrawal[0] is update)
            if current:
                due.append(update)
                left -= 1
            if left <= 0 or not current:
                del self._repeat[key]
            else:
                state[1] = left
        return due


def address(updates: Iterable[RouteUpdate], nodes: NodeTable, counters: Counter
            ) -> list[Outgoing]:
    """Pair updates with their UAV's learned address; skip destroyed or unheard ones.

    Counts ``route_updates`` (paired) and ``no_address`` (skipped: never heard).
    """
    out = []
    attacked = nodes.attacked
    for u in updates:
        if u.target_system in attacked:
            continue
        where = nodes.address(u.target_system)
        if where is None:
            counters["no_address"] += 1
            continue
        out.append(Outgoing(u, where))
    counters["route_updates"] += len(out)
    return out
