"""A field world that differs from the service's model, on purpose and seeded, sans-IO.

:class:`FieldWorld` is a discrete-event simulation over simulated seconds: no clock, no socket.
Drive it with :meth:`FieldWorld.run_until` or :meth:`FieldWorld.step`. What differs from the
model of :mod:`mavroute.topology` (where a hop costs eq. (5) on a queue it is told):

- every UAV has a real FIFO queue (:mod:`sim.queueing`) filled by the traffic it forwards, and a
  packet's service time there (its hop is chosen as it reaches the head of the queue) is ``8 l_p / R_ij`` of the hop it takes (eq. (4), (5)), plus the
  propagation ``d_ij / c``; flows that share a UAV delay each other;
- packets are lost with the SNR-dependent probability of :mod:`sim.loss` (on or off);
- UAVs fly random waypoints (:mod:`sim.mobility`); the fixes they report carry Gaussian GPS
  noise, a fraction of them is lost and the rest arrives late (:class:`FieldConfig`);
- the ground truth is kept: every packet carries Dijkstra's delay on the true state at its
  creation (:meth:`FieldWorld.true_delay_matrix_s`), to compare with the delay it really took.

Who decides the next hop is a :class:`sim.modes.RoutingMode`, asked when a packet reaches a
UAV; it hears about every hop (:meth:`~sim.modes.RoutingMode.on_hop`), every delivery and every
received fix. The links are a :class:`RadioLinks` (positions, radio, loss) or a
:class:`FixedLinks` (a fixed graph with given transmission times, for Boyan and Littman's grid).
"""

from __future__ import annotations

import bisect
import heapq
import itertools
import math
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from mavroute.channel import SPEED_OF_LIGHT_M_S, shannon_rate_bps, snr
from mavroute.delay import BITS_PER_BYTE
from mavroute.optimum import optimal_route
from mavroute.topology import NetworkParams, clear_attacked, distance_matrix_m, geometric_links

from .control import ControlChannel, ControlConfig
from .loss import LossModel
from .mobility import RandomWaypoint
from .queueing import NodeQueue, Packet

# ---------------------------------------------------------------------------- records


@dataclass(frozen=True, slots=True)
class HopRecord:
    """What a UAV measured of one hop it forwarded (the content of a ROUTE_HOP_REPORT).

    ``delay_s`` runs from the packet's enqueue at ``uav`` to its receipt at ``next_hop``; it is
    0 when the packet was lost on the hop.
    """

    time_s: float
    """When the hop ended: receipt at ``next_hop``, or the end of the lost transmission."""
    uav: int
    next_hop: int
    destination: int
    packet_id: int
    queue_s: float
    """q: time in ``uav``'s queue before its transmission began."""
    transmission_s: float
    propagation_s: float
    lost: bool

    @property
    def delay_s(self) -> float:
        return 0.0 if self.lost else self.queue_s + self.transmission_s + self.propagation_s


@dataclass(frozen=True, slots=True)
class Delivery:
    """A delivered packet, its measured delay and the true optimum at its creation."""

    packet_id: int
    source: int
    destination: int
    created_s: float
    delivered_s: float
    hops: int
    optimum_s: float
    zero_load_optimum_s: float = float("nan")
    """Dijkstra's delay at creation with every queue empty: the same for every mode."""
    path: tuple[int, ...] = ()
    """The UAVs it crossed, source to destination."""

    @property
    def delay_s(self) -> float:
        return self.delivered_s - self.created_s


@dataclass(frozen=True, slots=True)
class ReportedFix:
    """A position fix as the ground station receives it: noisy, late, or never."""

    uav: int
    sent_s: float
    received_s: float
    position_m: tuple[float, float, float]


# ---------------------------------------------------------------------------- links


class FixedLinks:
    """A fixed graph: the links never move, each with a given transmission time.

    Parameters
    ----------
    n : int
        Number of nodes, indexed 0..n-1.
    edges : iterable of (i, j)
        Undirected links.
    transmission_s : float
        Service time of every hop (one packet on the air), in seconds.
    propagation_s : float
        Added to every hop after its transmission.
    loss_probability : float
        Probability that a hop loses the packet.

    Examples
    --------
    >>> links = FixedLinks(3, [(0, 1), (1, 2)])
    >>> links.neighbours(1), links.transmission_s(0, 1, 512)
    ((0, 2), 1.0)
    """

    moving = False
    positions_m = None

    def __init__(self, n: int, edges: Iterable[tuple[int, int]], transmission_s: float = 1.0,
                 propagation_s: float = 0.0, loss_probability: float = 0.0):
        if n < 1:
            raise ValueError(f"need at least one node, got {n}")
        if transmission_s <= 0 or propagation_s < 0 or not 0 <= loss_probability <= 1:
            raise ValueError("transmission_s must be > 0, propagation_s >= 0, loss in [0, 1]")
        self.n = n
        self.adjacency = np.zeros((n, n), dtype=bool)
        for i, j in edges:
            if not (0 <= i < n and 0 <= j < n) or i == j:
                raise ValueError(f"bad link ({i}, {j}) for {n} nodes")
            self.adjacency[i, j] = self.adjacency[j, i] = True
        self._transmission_s = float(transmission_s)
        self._propagation_s = float(propagation_s)
        self._loss = float(loss_probability)
        self.down: set[int] = set()
        self.version = 0
        self._refresh()

    def _refresh(self) -> None:
        self.version += 1
        adj = clear_attacked(self.adjacency.copy(), self.down)
        self.links = adj
        self._neighbours = tuple(tuple(np.flatnonzero(row).tolist()) for row in adj)
        self._neighbour_sets = tuple(frozenset(nb) for nb in self._neighbours)

    def neighbours(self, i: int) -> tuple[int, ...]:
        return self._neighbours[i]

    def linked(self, i: int, j: int) -> bool:
        return j in self._neighbour_sets[i]

    def transmission_s(self, i: int, j: int, packet_bytes: int) -> float:
        return self._transmission_s

    def propagation_s(self, i: int, j: int) -> float:
        return self._propagation_s

    def loss_probability(self, i: int, j: int, packet_bytes: int) -> float:
        return self._loss

    def transmission_matrix_s(self, packet_bytes: int) -> np.ndarray:
        """(n, n) service time of each linked hop, ``inf`` where there is no link."""
        return np.where(self.links, self._transmission_s + self._propagation_s, np.inf)

    def destroy(self, i: int) -> None:
        self.down.add(i)
        self._refresh()

    def advance(self, dt_s: float) -> None:
        """Nothing moves."""


class RadioLinks:
    """Links from true positions: the O_min/O_max rule, Shannon rate and SNR-based loss.

    Parameters
    ----------
    mobility : RandomWaypoint
        The true positions (advanced by :meth:`advance`).
    params : NetworkParams
        Link rule and radio (the paper's defaults).
    loss : LossModel
        The loss curve; ``LossModel(enabled=False)`` for lossless links.

    Examples
    --------
    >>> import numpy as np
    >>> m = RandomWaypoint([[0, 0, 130], [500, 0, 130]], 0.0, np.random.default_rng(0))
    >>> links = RadioLinks(m)
    >>> round(links.transmission_s(0, 1, 512) * 1e6, 1)   # 4096 bit / 61.1 Mbit/s
    67.1
    """

    def __init__(self, mobility: RandomWaypoint, params: NetworkParams = NetworkParams(),
                 loss: LossModel = LossModel()):
        self.mobility = mobility
        self.params = params
        self.loss = loss
        self.n = mobility.n
        self.moving = mobility.speed_mps > 0
        """False for a static swarm: the world schedules no mobility steps."""
        self.down: set[int] = set()
        self.version = 0
        """Bumped whenever the links or their rates may have changed."""
        self._refresh()

    @property
    def positions_m(self) -> np.ndarray:
        return self.mobility.positions_m

    def _refresh(self) -> None:
        self.version += 1
        p = self.params
        self.distance_m = distance_matrix_m(self.mobility.positions_m)
        links = clear_attacked(geometric_links(self.distance_m, p.o_min_m, p.o_max_m), self.down)
        self.links = links
        d = np.where(links, self.distance_m, 1.0)
        self.rate_bps = np.where(links, shannon_rate_bps(d, p.channel), 0.0)
        self.per = np.where(links, self.loss.per(snr(d, p.channel), p.packet_bytes), 1.0)
        self._neighbours = tuple(tuple(np.flatnonzero(row).tolist()) for row in links)
        self._neighbour_sets = tuple(frozenset(nb) for nb in self._neighbours)

    def neighbours(self, i: int) -> tuple[int, ...]:
        return self._neighbours[i]

    def linked(self, i: int, j: int) -> bool:
        return j in self._neighbour_sets[i]

    def transmission_s(self, i: int, j: int, packet_bytes: int) -> float:
        """8 l_p / R_ij of eq. (5), at the current distance."""
        return packet_bytes * BITS_PER_BYTE / float(self.rate_bps[i, j])

    def propagation_s(self, i: int, j: int) -> float:
        return float(self.distance_m[i, j]) / SPEED_OF_LIGHT_M_S

    def loss_probability(self, i: int, j: int, packet_bytes: int) -> float:
        if packet_bytes == self.params.packet_bytes:
            return float(self.per[i, j])
        return float(self.loss.per(snr(self.distance_m[i, j], self.params.channel),
                                   packet_bytes))

    def transmission_matrix_s(self, packet_bytes: int) -> np.ndarray:
        """(n, n) transmission plus propagation time of each linked hop, ``inf`` elsewhere."""
        with np.errstate(divide="ignore"):
            tx = packet_bytes * BITS_PER_BYTE / self.rate_bps
        return np.where(self.links, tx + self.distance_m / SPEED_OF_LIGHT_M_S, np.inf)

    def destroy(self, i: int) -> None:
        self.down.add(i)
        self._refresh()

    def advance(self, dt_s: float) -> None:
        self.mobility.step(dt_s)
        self._refresh()


# ---------------------------------------------------------------------------- the world


@dataclass(frozen=True, slots=True)
class FieldConfig:
    """How the field world behaves. Defaults: the paper's packet, and a realistic field."""

    packet_bytes: int = 512
    """l_p of eq. (12)."""
    ttl_hops: int = 32
    """Hops a packet may take before it is dropped as looping."""
    queue_limit_packets: int | None = None
    """Drop-tail limit of each UAV's queue; None is unbounded (Boyan and Littman)."""
    mobility_step_s: float = 0.1
    """How often positions (and so links, rates and loss) are updated."""
    track_optimum: bool = True
    """Compute Dijkstra on the true state for every packet at its creation."""
    keep_hops: bool = False
    """Keep every :class:`HopRecord` in :attr:`FieldWorld.hops` (the ROUTE_HOP_REPORT feed)."""
    decide_at: str = "head"
    """When a UAV picks a packet's next hop: "head", as the packet starts to be sent (Boyan and
    Littman: the freshest estimates), or "arrival", as it joins the queue. With "head" the hop
    asked at arrival is provisional: it prices the queue's unfinished work and drops packets
    that have no route at all."""
    telemetry_period_s: float = 0.0
    """Fix period of each UAV; 0 sends no telemetry."""
    gps_sigma_m: float = 0.0
    """Standard deviation of the Gaussian noise on each axis of a reported fix."""
    telemetry_loss: float = 0.0
    """Fraction of fixes (GLOBAL_POSITION_INT) that never arrive."""
    telemetry_latency_s: float = 0.0
    """Fixed delay of every fix that arrives."""
    telemetry_jitter_s: float = 0.0
    """Extra uniform delay in [0, jitter) on top of the latency."""
    control: ControlConfig = ControlConfig()
    """Latency and loss of every control message (:mod:`sim.control`); free by default."""
    route_wait_s: float = 0.0
    """How long a UAV keeps a packet it was forwarded and has no usable next hop for (no route,
    a next hop that is not its radio neighbour now, a link that went down) before dropping it;
    the same rule for every mode. 0 drops at once. A source drops its own packets at once."""
    route_retry_s: float = 0.05
    """While it keeps such a packet, how often the UAV asks its mode again."""

    def __post_init__(self):
        if self.packet_bytes <= 0 or self.ttl_hops <= 0 or self.mobility_step_s <= 0:
            raise ValueError("packet_bytes, ttl_hops and mobility_step_s must be > 0")
        if self.queue_limit_packets is not None and self.queue_limit_packets < 1:
            raise ValueError("queue_limit_packets must be >= 1 or None")
        if self.decide_at not in ("head", "arrival"):
            raise ValueError(f"decide_at must be 'head' or 'arrival', got {self.decide_at!r}")
        if not 0 <= self.telemetry_loss <= 1:
            raise ValueError(f"telemetry_loss must be in [0, 1], got {self.telemetry_loss}")
        if min(self.telemetry_period_s, self.gps_sigma_m, self.telemetry_latency_s,
               self.telemetry_jitter_s) < 0:
            raise ValueError("telemetry times and gps_sigma_m must be >= 0")
        if not (self.route_wait_s >= 0 and self.route_retry_s > 0):
            raise ValueError("route_wait_s must be >= 0 and route_retry_s > 0")


_CREATE, _ARRIVE, _TX_DONE, _CALL = 0, 1, 2, 3
DROP_REASONS = ("no_route", "not_a_neighbour", "link_down", "queue_full", "ttl", "lost",
                "destroyed")
STRANDING = ("no_route", "not_a_neighbour", "link_down")
"""Drops that strand a packet when they happen at a UAV other than its source: it was
forwarded there and then found no usable next hop (counted in ``counters["stranded"]``)."""


class FieldWorld:
    """The field world: links, one queue per UAV, traffic, a routing mode and the truth.

    Parameters
    ----------
    links : FixedLinks or RadioLinks
    mode : sim.modes.RoutingMode
        Chooses next hops; attached to this world at construction.
    config : FieldConfig
    seed : int
        Seeds the traffic, the losses and the telemetry, each from its own stream, so two
        modes run on the same seed see the same arrivals and the same fix noise (the flight is
        the mobility's own seeded generator; loss draws follow the hops each mode takes).

    Examples
    --------
    >>> from sim.modes import ShortestPath
    >>> world = FieldWorld(FixedLinks(3, [(0, 1), (1, 2)]), ShortestPath())
    >>> world.send(0, 2, at_s=0.0); world.send(1, 2, at_s=0.5)
    >>> world.run_until(10.0)
    >>> [(d.source, d.delay_s, d.optimum_s) for d in world.deliveries]
    [(1, 1.0, 1.0), (0, 2.5, 2.0)]
    """

    def __init__(self, links, mode, config: FieldConfig = FieldConfig(), seed: int = 0):
        self.links = links
        self.mode = mode
        self.config = config
        self.n = links.n
        self.now_s = 0.0
        traffic_ss, loss_ss, telemetry_ss, mode_ss, control_ss = \
            np.random.SeedSequence(seed).spawn(5)
        self._traffic_rng = np.random.default_rng(traffic_ss)
        self._loss_rng = np.random.default_rng(loss_ss)
        self._telemetry_rng = np.random.default_rng(telemetry_ss)
        self.mode_rng = np.random.default_rng(mode_ss)
        """A stream a mode may draw from (exploration), independent of the world's."""
        self.control_rng = np.random.default_rng(control_ss)
        """The control channel's and the hellos' stream."""
        self.control = ControlChannel(self, config.control, self.control_rng)
        self._zero_load: dict[int, np.ndarray] = {}
        self._zero_load_version = -1
        self.queues = [NodeQueue(config.queue_limit_packets) for _ in range(self.n)]
        self._held: list[list[Packet]] = [[] for _ in range(self.n)]
        """Packets each UAV keeps aside for want of a usable next hop (``route_wait_s``)."""
        self._retry_due: set[int] = set()
        self.deliveries: list[Delivery] = []
        self.hops: list[HopRecord] = []
        self.counters: Counter[str] = Counter()
        self.reported_positions_m = np.full((self.n, 3), np.nan)
        """Latest fix received of each UAV (nan until one arrives)."""
        self.reported_at_s = np.full(self.n, np.nan)
        self._events: list = []
        self._created_times_s: list[float] = []
        self._periodic = 0
        self._seq = itertools.count()
        self._packet_ids = itertools.count()
        if links.moving:
            self._at(config.mobility_step_s, _CALL, self._move)
        if config.telemetry_period_s > 0 and links.positions_m is not None:
            self._at(0.0, _CALL, self._telemetry)
        mode.attach(self)

    # ------------------------------------------------------------ scheduling and driving
    def _at(self, time_s: float, kind: int, a, b=None) -> None:
        heapq.heappush(self._events, (time_s, next(self._seq), kind, a, b))

    def every(self, period_s: float, callback: Callable[[float], None],
              start_s: float | None = None) -> None:
        """Call ``callback(now_s)`` every ``period_s`` seconds, first at ``start_s``."""
        if period_s <= 0:
            raise ValueError(f"period must be > 0 s, got {period_s}")
        self._periodic += 1

        def tick(now_s: float) -> None:
            callback(now_s)
            self._at(now_s + period_s, _CALL, tick)

        self._at(self.now_s + period_s if start_s is None else start_s, _CALL, tick)

    def call_at(self, time_s: float, callback: Callable[[float], None]) -> None:
        """Call ``callback(now_s)`` once at ``time_s`` (an attack, a measurement)."""
        self._at(time_s, _CALL, callback)

    def send(self, source: int, destination: int, at_s: float | None = None) -> None:
        """Create one packet from ``source`` to ``destination`` at ``at_s`` (default now)."""
        for node in (source, destination):
            if not 0 <= node < self.n:
                raise ValueError(f"node {node} is not in 0..{self.n - 1}")
        if source == destination:
            raise ValueError("a packet needs a destination other than its source")
        self._at(self.now_s if at_s is None else at_s, _CREATE, source, destination)

    def poisson_traffic(self, rate_pps: float, until_s: float,
                        pairs: Sequence[tuple[int, int]] | None = None,
                        start_s: float | None = None) -> None:
        """Poisson arrivals at ``rate_pps`` packets/s in total, from ``start_s`` to ``until_s``.

        Each packet goes between a pair drawn uniformly from ``pairs``, or between two distinct
        nodes drawn uniformly when ``pairs`` is None.
        """
        if rate_pps <= 0:
            raise ValueError(f"rate must be > 0 packets/s, got {rate_pps}")
        rng = self._traffic_rng
        if pairs is not None and not pairs:
            raise ValueError("pairs is empty")

        def arrival(now_s: float) -> None:
            if pairs is None:
                src = int(rng.integers(self.n))
                dst = int(rng.integers(self.n - 1))
                dst += dst >= src
            else:
                src, dst = pairs[int(rng.integers(len(pairs)))]
            self._create(src, dst, now_s)
            nxt = now_s + rng.exponential(1.0 / rate_pps)
            if nxt <= until_s:
                self._at(nxt, _CALL, arrival)

        first = (self.now_s if start_s is None else start_s) + rng.exponential(1.0 / rate_pps)
        if first <= until_s:
            self._at(first, _CALL, arrival)

    def run_until(self, time_s: float) -> None:
        """Process every event up to and including ``time_s``; the clock ends at ``time_s``.

        With moving links, telemetry or a periodic callback (:meth:`every`) the world always has
        a next event, so ``time_s`` must be finite there; otherwise the world runs dry, and
        ``math.inf`` means "until every packet is delivered or dropped".
        """
        if math.isinf(time_s) and (self.links.moving or self.config.telemetry_period_s > 0
                                   or self._periodic):
            raise ValueError("run_until(inf) would never end: mobility, telemetry or a "
                             "periodic callback is on")
        events = self._events
        while events and events[0][0] <= time_s:
            t, _, kind, a, b = heapq.heappop(events)
            self.now_s = t
            if kind == _ARRIVE:
                self._arrive(a, b[0], t, b[1])
            elif kind == _TX_DONE:
                self._tx_done(a, t)
            elif kind == _CREATE:
                self._create(a, b, t)
            else:
                a(t)
        self.now_s = max(self.now_s, time_s)

    def step(self, dt_s: float) -> None:
        """Advance the world by ``dt_s`` seconds."""
        self.run_until(self.now_s + dt_s)

    # ------------------------------------------------------------ what a UAV can know locally
    def neighbours(self, uav: int) -> tuple[int, ...]:
        """The UAVs ``uav`` can reach now (what it hears on its own radio)."""
        return self.links.neighbours(uav)

    def queue_packets(self, uav: int) -> int:
        return self.queues[uav].queue_packets

    def work_s(self, uav: int) -> float:
        """Seconds until everything now queued at ``uav`` has been sent."""
        return self.queues[uav].work_s(self.now_s)

    def transmission_s(self, uav: int, next_hop: int) -> float:
        return self.links.transmission_s(uav, next_hop, self.config.packet_bytes)

    # ------------------------------------------------------------ ground truth
    def true_delay_matrix_s(self) -> np.ndarray:
        """T_ij on the true state: unfinished work at i + transmission + propagation of i-j.

        The first term is the queueing delay a packet joining i now would see (exactly when
        every hop of i has the same rate, or with decide_at="arrival"; otherwise the waiting
        packets are priced at the hops provisionally chosen for them). On later hops the queues
        will have moved, so Dijkstra on this matrix is the optimum of the
        instant, as the service's model defines it (eq. (5)-(7)) but with true queues and rates.
        """
        work = np.array([q.work_s(self.now_s) for q in self.queues])
        return work[:, None] + self.links.transmission_matrix_s(self.config.packet_bytes)

    def true_optimum_s(self, source: int, destination: int) -> float:
        """Dijkstra's delay from ``source`` to ``destination`` on the true state now."""
        return optimal_route(self.true_delay_matrix_s(), source, destination).delay_s

    def zero_load_optimum_s(self, source: int, destination: int) -> float:
        """Dijkstra's delay from ``source`` to ``destination`` now with every queue empty
        (transmission and propagation only): a denominator no routing mode can change."""
        if self._zero_load_version != self.links.version:
            self._zero_load.clear()
            self._zero_load_version = self.links.version
        row = self._zero_load.get(source)
        if row is None:
            from scipy.sparse import csr_matrix
            from scipy.sparse.csgraph import dijkstra

            hop_s = self.links.transmission_matrix_s(self.config.packet_bytes)
            rows, cols = np.nonzero(np.isfinite(hop_s))
            graph = csr_matrix((hop_s[rows, cols], (rows, cols)), shape=hop_s.shape)
            row = self._zero_load[source] = dijkstra(graph, indices=source)
        return float(row[destination])

    def destroy(self, uav: int) -> None:
        """``uav`` is gone: its links vanish and the packets queued there are dropped."""
        self.links.destroy(uav)
        for _ in self.queues[uav].clear() + self._held[uav]:
            self.counters["dropped_destroyed"] += 1
        self._held[uav] = []

    # ------------------------------------------------------------ the packet's life
    def _drop(self, reason: str, packet: Packet | None = None, node: int | None = None) -> None:
        self.counters["dropped_" + reason] += 1
        if packet is not None and node != packet.source and reason in STRANDING:
            self.counters["stranded"] += 1

    def _create(self, source: int, destination: int, now_s: float) -> None:
        packet = Packet(next(self._packet_ids), source, destination, now_s)
        if self.config.track_optimum:
            packet.optimum_s = self.true_optimum_s(source, destination)
            packet.zero_load_optimum_s = self.zero_load_optimum_s(source, destination)
        self.counters["created"] += 1
        self._created_times_s.append(now_s)
        self._arrive(packet, source, now_s, None)

    def _arrive(self, packet: Packet, node: int, now_s: float, hop: HopRecord | None) -> None:
        if hop is not None:
            self.counters["data_hops"] += 1
            self.mode.on_hop(hop, now_s)
        if node in self.links.down:
            self._drop("destroyed")
            return
        if node in packet.path:
            self.counters["looped_hops"] += 1
        packet.path.append(node)
        if node == packet.destination:
            self.counters["delivered"] += 1
            self.deliveries.append(Delivery(packet.packet_id, packet.source, node,
                                            packet.created_s, now_s, len(packet.path) - 1,
                                            packet.optimum_s, packet.zero_load_optimum_s,
                                            tuple(packet.path)))
            self.mode.on_delivered(packet, now_s)
            return
        if len(packet.path) > self.config.ttl_hops:
            self._drop("ttl")
            return
        self._route(packet, node, now_s)

    def _route(self, packet: Packet, node: int, now_s: float) -> None:
        """Give ``packet`` at ``node`` its (provisional) next hop and queue it there; without a
        usable one, hold it or drop it (:meth:`_no_hop`)."""
        mode = self.mode
        choose = mode.next_hop if self.config.decide_at == "arrival" else mode.provisional_hop
        nxt = choose(node, packet.destination, now_s)
        if nxt is None or not self.links.linked(node, nxt):
            self._no_hop(packet, node, now_s, "no_route" if nxt is None else "not_a_neighbour")
            return
        if packet.held_until_s is not None:
            packet.held_until_s = None
            self.counters["held_routed"] += 1
        packet.next_hop = nxt
        packet.service_s = self.links.transmission_s(node, nxt, self.config.packet_bytes)
        queue = self.queues[node]
        if not queue.push(packet, now_s):
            self._drop("queue_full")
            return
        if queue.in_service is None:
            self._start(node, now_s)

    def _no_hop(self, packet: Packet, node: int, now_s: float, reason: str) -> None:
        """``node`` has no usable next hop for ``packet``: if it was forwarded here, keep it
        aside for up to ``route_wait_s``, asking the mode again every ``route_retry_s`` (the
        first retry past the wait drops it); drop it for ``reason`` at once at its source or
        when the wait is 0. (Holding a source's own packets behind a route that has not come
        releases them in bursts into a loaded swarm: at 400 packets/s it tripled the service's
        mean delay.)"""
        cfg = self.config
        if cfg.route_wait_s <= 0 or node == packet.source:
            self._drop(reason, packet, node)
            return
        if packet.held_until_s is None:
            packet.held_until_s = now_s + cfg.route_wait_s
            self.counters["held"] += 1
        elif now_s >= packet.held_until_s:
            packet.held_until_s = None
            self._drop(reason, packet, node)
            return
        self._held[node].append(packet)
        if node not in self._retry_due:
            self._retry_due.add(node)
            self._at(now_s + cfg.route_retry_s, _CALL, lambda t, u=node: self._retry_held(u, t))

    def _retry_held(self, node: int, now_s: float) -> None:
        """Ask the mode again for each packet ``node`` holds (oldest first)."""
        self._retry_due.discard(node)
        held, self._held[node] = self._held[node], []
        for packet in held:
            self._route(packet, node, now_s)

    def _start(self, node: int, now_s: float) -> None:
        """Send the head of ``node``'s queue, asking the mode for its hop now (decide_at="head")
        or keeping the hop chosen at arrival unless that link broke; a head with no usable hop
        is dropped and the next one tried."""
        queue = self.queues[node]
        at_head = self.config.decide_at == "head"
        while (packet := queue.head()) is not None:
            nxt = packet.next_hop
            if at_head or not self.links.linked(node, nxt):
                nxt = self.mode.next_hop(node, packet.destination, now_s)
                if nxt is None or not self.links.linked(node, nxt):
                    queue.pop_head()
                    self._no_hop(packet, node, now_s, "no_route" if nxt is None else "link_down")
                    continue
                if nxt != packet.next_hop:
                    if not at_head:
                        self.counters["rerouted"] += 1
                    packet.next_hop = nxt
                    queue.reprice_head(self.links.transmission_s(node, nxt,
                                                                 self.config.packet_bytes))
            if self.links.moving:
                queue.reprice_head(self.links.transmission_s(node, nxt, self.config.packet_bytes))
            queue.start(now_s)
            self._at(queue.busy_until_s, _TX_DONE, node)
            return

    def _tx_done(self, node: int, now_s: float) -> None:
        queue = self.queues[node]
        if queue.in_service is None:  # the UAV was destroyed while sending
            return
        packet = queue.finish()
        nxt = packet.next_hop
        lp = self.config.packet_bytes
        lost = self._loss_rng.random() < self.links.loss_probability(node, nxt, lp)
        prop = self.links.propagation_s(node, nxt)
        hop = HopRecord(now_s + (0.0 if lost else prop), node, nxt, packet.destination,
                        packet.packet_id, packet.started_s - packet.enqueued_s,
                        packet.service_s, prop, lost)
        if self.config.keep_hops:
            self.hops.append(hop)
        if lost:
            self.counters["data_hops"] += 1
            self._drop("lost")
            self.mode.on_hop(hop, now_s)
        else:
            self._at(now_s + prop, _ARRIVE, packet, (nxt, hop))
        self._start(node, now_s)

    # ------------------------------------------------------------ mobility and telemetry
    def _move(self, now_s: float) -> None:
        self.links.advance(self.config.mobility_step_s)
        self._at(now_s + self.config.mobility_step_s, _CALL, self._move)

    def _telemetry(self, now_s: float) -> None:
        cfg = self.config
        rng = self._telemetry_rng
        true_m = self.links.positions_m
        for uav in range(self.n):
            if uav in self.links.down:
                continue
            if rng.random() < cfg.telemetry_loss:
                self.counters["telemetry_lost"] += 1
                continue
            noisy = true_m[uav] + rng.normal(0.0, cfg.gps_sigma_m, 3) if cfg.gps_sigma_m \
                else true_m[uav].copy()
            delay = cfg.telemetry_latency_s + cfg.telemetry_jitter_s * rng.random()
            fix = ReportedFix(uav, now_s, now_s + delay, tuple(float(v) for v in noisy))
            self._at(now_s + delay, _CALL, lambda t, fix=fix: self._receive_fix(fix))
        self._at(now_s + cfg.telemetry_period_s, _CALL, self._telemetry)

    def _receive_fix(self, fix: ReportedFix) -> None:
        if np.isnan(self.reported_at_s[fix.uav]) or fix.sent_s >= self.reported_at_s[fix.uav]:
            self.reported_positions_m[fix.uav] = fix.position_m
            self.reported_at_s[fix.uav] = fix.sent_s
        self.counters["telemetry_received"] += 1
        self.mode.on_fix(fix, self.now_s)

    # ------------------------------------------------------------ results
    def in_flight(self) -> int:
        """Packets created and neither delivered nor dropped yet."""
        return sum(q.queue_packets for q in self.queues) + sum(map(len, self._held)) + sum(
            1 for e in self._events if e[2] == _ARRIVE)

    def summary(self, since_s: float = 0.0) -> dict:
        """Delivery ratio, delays and control cost of the packets created at ``since_s`` or later.

        The ratio counts, among the packets created since ``since_s``, those delivered; packets
        still queued when the run stopped count as not delivered. Delays are of the delivered
        ones; ``over_zero_load`` is the mean of delay / zero-load optimum - 1 (the headline: its
        denominator does not depend on the mode), ``over_optimum`` the mean of delay / true
        optimum at creation - 1 (a diagnostic: the sender's queue, which the mode fills, is
        in its denominator).
        """
        done = [d for d in self.deliveries if d.created_s >= since_s]
        delays = np.array([d.delay_s for d in done])
        optimum = np.array([d.optimum_s for d in done])
        created = self._created_since(since_s)
        out = {
            "created": created,
            "delivered": len(done),
            "delivery_ratio": len(done) / created if created else float("nan"),
            "mean_delay_s": float(delays.mean()) if len(done) else float("nan"),
            "p95_delay_s": float(np.percentile(delays, 95)) if len(done) else float("nan"),
            "mean_hops": float(np.mean([d.hops for d in done])) if done else float("nan"),
            "control_messages": self.mode.control_messages,
            "dropped": {r: self.counters["dropped_" + r] for r in DROP_REASONS},
            "in_flight": self.in_flight(),
        }
        zero = np.array([d.zero_load_optimum_s for d in done])
        zok = np.isfinite(zero) & (zero > 0)
        out["over_zero_load"] = float(np.mean(delays[zok] / zero[zok] - 1.0)) if zok.any() \
            else float("nan")
        out["stranded"] = self.counters["stranded"]
        ok = np.isfinite(optimum) & (optimum > 0)
        out["over_optimum"] = float(np.mean(delays[ok] / optimum[ok] - 1.0)) if ok.any() \
            else float("nan")
        return out

    def _created_since(self, since_s: float) -> int:
        return len(self._created_times_s) - bisect.bisect_left(self._created_times_s, since_s)
