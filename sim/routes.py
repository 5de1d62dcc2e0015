"""What each UAV knows: its own table of the latest ROUTE_NEXT_HOP per destination, sans-IO.

A UAV keeps one entry per destination. A message with an older ``route_version`` than the
entry it holds is dropped (the dialect's rule); an equal version is a refresh and keeps the
time the entry first arrived, so recovery is timed by the first copy, not by a re-send.
An entry holds every next hop the message named (the multipath extension: the primary and up
to two alternates) with their split weights in 255ths; :meth:`RouteTable.next_hop` is the
primary alone (a receiver without multipath), :meth:`RouteTable.next_hops` the whole set.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass

from mavroute.link.events import (FLAG_RECOVERED, FLAG_UNREACHABLE, RouteNextHop,
                                  route_version_older, split_weights)


@dataclass(frozen=True, slots=True)
class RouteEntry:
    """One UAV's route to one destination, as last pushed by the service."""

    destination: int
    next_hop: int
    hops_to_go: int
    est_delay_us: int
    route_version: int
    flags: int
    received_s: float
    """Monotonic time this version (with this next hop) first arrived."""
    alternates: tuple[int, ...] = ()
    """The further next hops of the multipath extension (none for a single path)."""
    weights: tuple[int, ...] = ()
    """Split weights of ``(next_hop, *alternates)`` in 255ths as sent; () for none."""

    @property
    def hops(self) -> tuple[int, ...]:
        """Every next hop, the primary first; () when there is no route."""
        return (self.next_hop, *self.alternates) if self.usable else ()

    @property
    def split(self) -> tuple[int, ...]:
        """The weight of each of :attr:`hops` (all on the primary when none were sent)."""
        return split_weights(self.hops, self.weights)

    @property
    def usable(self) -> bool:
        """False when the service said there is no route (next hop 0 or UNREACHABLE)."""
        return self.next_hop != 0 and not self.flags & FLAG_UNREACHABLE

    @property
    def recovered(self) -> bool:
        return bool(self.flags & FLAG_RECOVERED)


class RouteTable:
    """The next-hop table of one UAV."""

    def __init__(self, sysid: int):
        self.sysid = sysid
        self._entries: dict[int, RouteEntry] = {}
        self.accepted = 0
        self.dropped_old = 0
        """ROUTE_NEXT_HOP messages ignored for carrying an older route_version."""
        self.arrivals: Counter[int] = Counter()
        """ROUTE_NEXT_HOP messages heard per destination, refreshes and old ones included."""
        self.last_arrival_s: dict[int, float] = {}

    def accept(self, msg: RouteNextHop, received_s: float) -> bool:
        """Apply ``msg`` unless it is older than the entry held. True when the table changed."""
        self.arrivals[msg.destination] += 1
        self.last_arrival_s[msg.destination] = received_s
        old = self._entries.get(msg.destination)
        if old is not None and route_version_older(msg.route_version, old.route_version):
            self.dropped_old += 1
            return False
        self.accepted += 1
        new = RouteEntry(msg.destination, msg.next_hop, msg.hops_to_go, msg.est_delay_us,
                         msg.route_version, msg.flags, received_s, tuple(msg.alternates),
                         tuple(msg.weights))
        if old is not None and _same_route(old, new):
            return False  # a refresh: keep the first arrival time
        self._entries[msg.destination] = new
        return True

    def entry(self, destination: int) -> RouteEntry | None:
        return self._entries.get(destination)

    def next_hop(self, destination: int) -> int | None:
        """Where this UAV forwards a packet for ``destination``; None when it has no route."""
        entry = self._entries.get(destination)
        return entry.next_hop if entry is not None and entry.usable else None

    def next_hops(self, destination: int) -> tuple[tuple[int, ...], tuple[int, ...]]:
        """Every next hop for ``destination`` (the primary first) and its split weight in
        255ths; ``((), ())`` when this UAV has no route."""
        entry = self._entries.get(destination)
        if entry is None or not entry.usable:
            return (), ()
        return entry.hops, entry.split

    def destinations(self) -> list[int]:
        return sorted(self._entries)

    def __len__(self) -> int:
        return len(self._entries)


def _same_route(a: RouteEntry, b: RouteEntry) -> bool:
    return (a.route_version, a.next_hop, a.hops_to_go, a.flags, a.alternates, a.weights) == \
        (b.route_version, b.next_hop, b.hops_to_go, b.flags, b.alternates, b.weights)


@dataclass(frozen=True, slots=True)
class Chain:
    """The path the pushed tables describe from a source, hop by hop, without the radio.

    ``path`` starts at the source. ``complete`` is True when it reaches the destination;
    ``loop`` when a UAV appears twice (the tables point in a circle).
    """

    path: list[int]
    complete: bool
    loop: bool


def follow_tables(tables: Mapping[int, RouteTable], source: int, destination: int) -> Chain:
    """Walk the next hops each UAV holds for ``destination``, starting at ``source``.

    The walk stops at the destination, at a UAV without a usable entry, or at the first UAV
    seen twice. It checks only what the service pushed; :func:`sim.traffic.forward` also
    checks that each hop is a live radio link.

    Examples
    --------
    >>> from mavroute.ids import SERVICE_COMPID as COMPID, SERVICE_SYSID as SYSID
    >>> from mavroute.link.events import RouteNextHop
    >>> t = {i: RouteTable(i) for i in (1, 2, 3)}
    >>> hop = lambda at, nh: RouteNextHop(SYSID, COMPID, 0, 1, 0, at, 0, 3, nh, 1, 0)
    >>> push = lambda at, nh: t[at].accept(hop(at, nh), 0.0)
    >>> _ = push(1, 2), push(2, 3)
    >>> follow_tables(t, 1, 3)
    Chain(path=[1, 2, 3], complete=True, loop=False)
    """
    path, seen = [source], {source}
    node = source
    while node != destination:
        table = tables.get(node)
        hop = table.next_hop(destination) if table is not None else None
        if hop is None:
            return Chain(path, False, False)
        path.append(hop)
        if hop in seen:
            return Chain(path, False, True)
        seen.add(hop)
        node = hop
    return Chain(path, True, False)
