"""Packets along the pushed next hops, and what they measure (eq. (6)), sans-IO.

:func:`forward` carries one packet hop by hop: each UAV looks up its *own* table, and the hop
happens only over a live radio link of the simulator's ground truth (a
:class:`mavroute.topology.Topology` built from the true positions, queues and destroyed set).
A TTL bounds the walk, so tables that point in a circle show up as a counted loop instead of
a packet that never ends. With a :class:`~mavroute.control.multipath.Splitter` per UAV, a UAV
whose entry names several next hops (``serve --paths``) splits per packet by their weights
over the ones that are live radio links (per packet, not by flowlet: a trip here is
instantaneous, so nothing is reordered, and the weights are met exactly over every 255
packets); without, it uses the primary alone, as a receiver without multipath does. A delivered packet's delay is eq. (6) over the path it took, on the
same ground truth; :class:`FlowMeter` sets it beside the Dijkstra optimum of that instant.
"""

from __future__ import annotations

import enum
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from mavroute.control.multipath import Splitter
from mavroute.delay import path_delay_s
from mavroute.optimum import optimal_route
from mavroute.topology import Topology

from .routes import RouteTable

DEFAULT_TTL = 32
"""Hop limit of a packet. A 1 km swarm with a 500 m range needs a handful of hops."""


class Outcome(enum.Enum):
    """How a packet's trip ended."""

    DELIVERED = "delivered"
    NO_ROUTE = "no_route"
    """A UAV on the way had no usable entry for the destination."""
    LINK_DOWN = "link_down"
    """The next hop was not a live radio neighbour (destroyed, or out of range)."""
    LOOP = "loop"
    """The TTL ran out: the tables point in a circle."""


@dataclass(frozen=True, slots=True)
class Trip:
    """One packet: where it went and how it ended. ``delay_s`` is None unless delivered."""

    outcome: Outcome
    path: tuple[int, ...]
    delay_s: float | None = None


def forward(tables: Mapping[int, RouteTable], truth: Topology, source: int, destination: int,
            ttl: int = DEFAULT_TTL, splitters: Mapping[int, Splitter] | None = None) -> Trip:
    """Send one packet from ``source`` to ``destination`` along the UAVs' own tables.

    Parameters
    ----------
    tables : mapping sysid -> RouteTable
        What each UAV was told by the service.
    truth : Topology
        The simulator's ground truth; destroyed UAVs must be in ``truth.attacked``.
    ttl : int
        Hops allowed before the packet is declared looping.
    splitters : mapping sysid -> Splitter, optional
        Each UAV's split over the next hops of its entry (:func:`next_hop`); None: the
        primary alone.

    Examples
    --------
    >>> from mavroute.ids import SERVICE_COMPID as COMPID, SERVICE_SYSID as SYSID
    >>> from mavroute.link.events import RouteNextHop
    >>> from mavroute.topology import build_topology
    >>> truth = build_topology([1, 2, 3], [[0, 0, 0], [300, 0, 0], [600, 0, 0]], [1, 1, 1])
    >>> t = {i: RouteTable(i) for i in (1, 2, 3)}
    >>> _ = t[1].accept(RouteNextHop(SYSID, COMPID, 0, 1, 0, 1, 0, 3, 2, 2, 0), 0.0)
    >>> _ = t[2].accept(RouteNextHop(SYSID, COMPID, 0, 1, 0, 2, 0, 3, 3, 1, 0), 0.0)
    >>> forward(t, truth, 1, 3).path, forward(t, truth.with_attacked([2]), 1, 3).outcome
    ((1, 2, 3), <Outcome.LINK_DOWN: 'link_down'>)
    """
    path = [source]
    node = source
    for _ in range(ttl):
        if node == destination:
            break
        table = tables.get(node)
        splitter = None if splitters is None else splitters.get(node)
        hop = next_hop(table, truth, node, destination, splitter) if table is not None else None
        if hop is None:
            return Trip(Outcome.NO_ROUTE, tuple(path))
        if hop not in truth.ids or not truth.links[truth.index(node), truth.index(hop)]:
            return Trip(Outcome.LINK_DOWN, tuple(path + [hop]))
        path.append(hop)
        node = hop
    if node != destination:
        return Trip(Outcome.LOOP, tuple(path))
    return Trip(Outcome.DELIVERED, tuple(path), path_delay_s(truth.delay_s, truth.indices(path)))


def next_hop(table: RouteTable, truth: Topology, node: int, destination: int,
             splitter: Splitter | None = None) -> int | None:
    """Where ``node`` sends its next packet for ``destination``: the primary without a
    ``splitter``; with one, a pick by weight among its entry's next hops that are live links
    (a hop out of range gets no packet while another is in range; all out of range: the
    primary, which the caller finds down). None: no route.

    >>> from mavroute.ids import SERVICE_COMPID as COMPID, SERVICE_SYSID as SYSID
    >>> from mavroute.link.events import RouteNextHop
    >>> from mavroute.topology import build_topology
    >>> truth = build_topology([1, 2, 3, 4], [[0, 0, 0], [300, 200, 0], [300, -200, 0],
    ...                                        [600, 0, 0]], [1, 1, 1, 1])
    >>> t = RouteTable(1)
    >>> _ = t.accept(RouteNextHop(SYSID, COMPID, 0, 1, 0, 1, 0, 4, 2, 2, 0, False, (3,),
    ...                           (170, 85)), 0.0)
    >>> s = Splitter()
    >>> [next_hop(t, truth, 1, 4, s) for _ in range(3)], next_hop(t, truth, 1, 4)
    ([2, 3, 2], 2)
    >>> next_hop(t, truth.with_attacked([3]), 1, 4, s)  # 3 is down: all to 2
    2
    """
    if splitter is None:
        return table.next_hop(destination)
    hops, weights = table.next_hops(destination)
    if len(hops) <= 1:
        return hops[0] if hops else None
    at = truth.index(node)
    live = [(h, w) for h, w in zip(hops, weights)
            if h in truth.ids and truth.links[at, truth.index(h)]]
    if not live:
        return hops[0]
    if not any(w for _, w in live):
        return live[0][0]
    return splitter.pick(destination, [h for h, _ in live], [w for _, w in live])


@dataclass
class PhaseStats:
    """Counts and delays of one flow over one phase (before or after the attack)."""

    sent: int = 0
    outcomes: Counter = field(default_factory=Counter)
    delays_s: list[float] = field(default_factory=list)
    optimal_delays_s: list[float] = field(default_factory=list)
    """The Dijkstra optimum at the instant of each delivered packet, paired with delays_s."""
    last_path: tuple[int, ...] | None = None
    """The path of the latest delivered packet."""

    @property
    def delivered(self) -> int:
        return self.outcomes[Outcome.DELIVERED]

    @property
    def delivery_ratio(self) -> float | None:
        return self.delivered / self.sent if self.sent else None

    @property
    def mean_delay_s(self) -> float | None:
        return float(np.mean(self.delays_s)) if self.delays_s else None

    @property
    def mean_optimal_delay_s(self) -> float | None:
        return float(np.mean(self.optimal_delays_s)) if self.optimal_delays_s else None

    @property
    def mean_gap(self) -> float | None:
        """Mean relative excess of the delivered delay over the optimum (0.0 is optimal)."""
        if not self.delays_s:
            return None
        d, o = np.asarray(self.delays_s), np.asarray(self.optimal_delays_s)
        return float(np.mean(d / o - 1.0))

    def to_json(self) -> dict:
        return {"sent": self.sent, "delivered": self.delivered,
                "delivery_ratio": self.delivery_ratio,
                "lost": {o.value: n for o, n in sorted(self.outcomes.items(),
                                                       key=lambda kv: kv[0].value)
                         if o is not Outcome.DELIVERED},
                "mean_delay_s": self.mean_delay_s,
                "mean_optimal_delay_s": self.mean_optimal_delay_s,
                "mean_gap": self.mean_gap,
                "last_path": None if self.last_path is None else list(self.last_path)}


class FlowMeter:
    """Per-flow, per-phase delivery and delay measurement.

    Call :meth:`send` once per packet with the ground truth of that instant. The phase is a
    free label; the swarm uses ``"before"`` and ``"after"`` the attack.
    """

    def __init__(self):
        self.stats: dict[tuple[int, int], dict[str, PhaseStats]] = {}

    def send(self, phase: str, tables: Mapping[int, RouteTable], truth: Topology,
             flow: tuple[int, int], ttl: int = DEFAULT_TTL,
             optimal_delay_s: float | None = None,
             splitters: Mapping[int, Splitter] | None = None) -> Trip:
        """Forward one packet of ``flow`` and record it under ``phase``.

        ``optimal_delay_s`` may be passed in when the caller already ran Dijkstra on
        ``truth`` this instant; otherwise it is computed for a delivered packet.
        ``splitters``: each UAV's multipath split (:func:`forward`).
        """
        source, destination = flow
        trip = forward(tables, truth, source, destination, ttl, splitters)
        stats = self.phase(flow, phase)
        stats.sent += 1
        stats.outcomes[trip.outcome] += 1
        if trip.outcome is Outcome.DELIVERED:
            if optimal_delay_s is None:
                optimal_delay_s = optimal_route(truth.delay_s, truth.index(source),
                                                truth.index(destination)).delay_s
            stats.delays_s.append(trip.delay_s)
            stats.optimal_delays_s.append(optimal_delay_s)
            stats.last_path = trip.path
        return trip

    def phase(self, flow: tuple[int, int], phase: str) -> PhaseStats:
        return self.stats.setdefault(flow, {}).setdefault(phase, PhaseStats())

    def total(self, phase: str) -> PhaseStats:
        """All flows of ``phase`` pooled (counts only, plus the pooled delays)."""
        pooled = PhaseStats()
        for phases in self.stats.values():
            s = phases.get(phase)
            if s is None:
                continue
            pooled.sent += s.sent
            pooled.outcomes.update(s.outcomes)
            pooled.delays_s += s.delays_s
            pooled.optimal_delays_s += s.optimal_delays_s
        return pooled
