"""The simulated swarm on real sockets: one asyncio loop drives N UAVs and an attacker.

Each UAV has its own UDP endpoint on 127.0.0.1 and its own sysid (1..N). Every tick it sends
one datagram to the service holding GLOBAL_POSITION_INT (geodetic around ``origin``, alt MSL in
``alt_mm``) and QUEUE_STATUS, plus a HEARTBEAT at ``heartbeat_hz``; it keeps the latest
ROUTE_NEXT_HOP per destination (:mod:`sim.routes`). The attacker (its own sysid and endpoint)
sends ROUTE_ATTACK_NOTICE for its targets and retries until ROUTE_ATTACK_ACK
(:mod:`sim.attacker`). Flow packets are forwarded hop by hop on the UAVs' own tables over
the simulator's ground truth and measured there (:mod:`sim.traffic`), each UAV splitting per
packet by weight where its entry names several next hops (``serve --paths``); each reports the
hops it forwarded in ROUTE_HOP_REPORT (at most ``hop_report_hz`` a second per UAV), with the
delay of the ground truth's model, T_ij of eq. (5) on its true queue, or ``lost`` when the
next hop was gone.

Everything that decides is sans-IO and lives in the modules above; this one only moves
bytes and time. One loop, one tick task, no threads: sending is batched per tick, so N = 250
at 10 Hz is 2 500 datagrams a second.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np

from mavroute import importance
from mavroute.client import DEFAULT_TIMEOUT_S
from mavroute.control.multipath import Splitter
from mavroute.geo import LocalFrame
from mavroute.ids import MAX_UAV_SYSID, NOTIFIER_SYSID, SERVICE_SYSID, Flow
from mavroute.link.codec import Codec
from mavroute.link.transport import UdpEndpoint, open_udp, parse_endpoint
from mavroute.link.events import (
    ACTION_ADD,
    ACTION_REMOVE,
    AttackAck,
    FlowRequest,
    Heartbeat,
    HopReport,
    QueueReport,
    RouteNextHop,
)
from mavroute.optimum import optimal_route
from mavroute.scenario import generate
from mavroute.text import plural
from mavroute.topology import NetworkParams, Topology, build_topology

from .attacker import Attacker
from .mobility import Area, RandomWaypoint
from .recovery_clock import RecoveryClock
from .routes import RouteTable, follow_tables
from .telemetry import geodetic_fixes, gps_report, position_report
from .traffic import DEFAULT_TTL, FlowMeter, Outcome

DEFAULT_ORIGIN = (47.397742, 8.545594, 488.0)
"""lat deg, lon deg, alt m MSL: PX4 SITL's home (Zurich), a place every MAVLink tool knows."""
UAV_COMPID = 1  # MAV_COMP_ID_AUTOPILOT1
MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_INVALID, MAV_STATE_ACTIVE = 2, 8, 4
CHANGED_QUEUE_RANGE = (1, 5)
"""Queues (packets, inclusive) drawn by :attr:`SwarmConfig.queue_change_hz`: the scenario's."""


@dataclass(frozen=True)
class SwarmConfig:
    """Everything that shapes a simulated swarm. The defaults are the paper's setup."""

    nodes: int = 20
    seed: int = 0
    speed_mps: float = 0.0
    """Random-waypoint speed; 0 is a static swarm."""
    area: Area = Area()
    origin: tuple[float, float, float] = DEFAULT_ORIGIN
    service: str = "udpout:127.0.0.1:14550"
    """Where the routing service listens, as a ``udpout:HOST:PORT`` connection string."""
    telemetry_hz: float = 10.0
    """Rate of GLOBAL_POSITION_INT and QUEUE_STATUS per UAV."""
    telemetry_slots: int = 10
    """Each telemetry period is cut into this many ticks, and each UAV sends in its own one
    (UAV k in tick k mod slots). Real UAVs are not phase-locked: this keeps the swarm's
    datagrams from reaching the service in one burst that an attack notice queues behind."""
    telemetry_jitter: float = 0.0
    """Asynchronous telemetry: with a jitter > 0 each UAV sends at times of its own instead of
    in its slot, from a random first phase, each period ``(1 + u) / telemetry_hz`` with u
    drawn uniformly in [-jitter, jitter] per send, so the UAVs drift apart as real ones do.
    0 keeps the slots. In [0, 1)."""
    gps_noise_m: float = 0.0
    """Standard deviation, per axis (east, north, up), of the error of each reported fix, in
    metres (5 cm: RTK; 1 m: a consumer GNSS receiver). Each fix draws its own error; the
    ground truth keeps the true positions. 0 reports them exactly. With noise, each UAV also
    sends GPS_RAW_INT with its heartbeat, h_acc this sigma (the receiver's own estimate)."""
    queue_change_hz: float = 0.0
    """Queues that change: each UAV's queue is drawn again, uniformly in
    :data:`CHANGED_QUEUE_RANGE`, at random times, this often a second on average per UAV
    (Poisson); the ground truth and QUEUE_STATUS follow it. 0 keeps the scenario's queues."""
    heartbeat_hz: float = 1.0
    traffic_hz: float = 20.0
    """Packets per second of each flow, while measuring."""
    hop_report_hz: float = 10.0
    """Most ROUTE_HOP_REPORT a UAV sends a second: one per hop it forwarded, at least
    ``1 / hop_report_hz`` apart; the hops in between are not reported (counted in
    :attr:`SimulatedSwarm.hop_reports_skipped`). 0 sends none."""
    ttl: int = DEFAULT_TTL
    params: NetworkParams = NetworkParams()
    attacker_sysid: int = NOTIFIER_SYSID
    service_sysid: int = SERVICE_SYSID
    """The service's own sysid (``mavroute serve --sysid``); no UAV may use it."""
    retry_interval_s: float = 0.2
    """A ROUTE_FLOW add (no ACK) is re-sent this often until the source holds a route."""
    max_retries: int = 10
    """Re-sends of one ROUTE_FLOW add before it is given up."""
    notice_timeout_s: float = DEFAULT_TIMEOUT_S
    """The attacker gives a notice up this long after its first send without an ACK (its
    retries follow :class:`mavroute.client.NoticeExchange`, as ``mavroute notice``)."""
    signing_key: bytes | None = None
    """With a key every datagram is signed (the service then accepts notices and flows)."""
    signing_keys: Mapping[int, bytes] | None = field(default=None, repr=False)
    """Per-UAV keys (``mavroute serve --signing-keys``): UAV i signs with its own, the
    attacker with ``signing_key``. Every UAV needs one, and ``signing_key`` is needed."""

    def __post_init__(self):
        if not 1 <= self.nodes <= MAX_UAV_SYSID:
            raise ValueError(f"nodes must be in 1..{MAX_UAV_SYSID} (MAVLink sysids), "
                             f"got {self.nodes}")
        for name in ("attacker_sysid", "service_sysid"):
            if 1 <= getattr(self, name) <= self.nodes:
                raise ValueError(f"{name} {getattr(self, name)} is a UAV sysid (UAVs are "
                                 f"1..{self.nodes}); choose one above {self.nodes}")
        if self.attacker_sysid == self.service_sysid:
            raise ValueError("attacker_sysid and service_sysid must differ")
        if self.signing_keys is not None:
            missing = [i for i in range(1, self.nodes + 1) if i not in self.signing_keys]
            if missing:
                raise ValueError(f"signing keys: no key for UAV {missing[0]} (of "
                                 f"{len(missing)} without one; every UAV 1..{self.nodes} "
                                 f"signs with its own)")
            if self.signing_key is None:
                raise ValueError("signing keys need the ground key too (the attacker's "
                                 "notices; the service's --signing-key)")
        if parse_endpoint(self.service).mode != "udpout":
            raise ValueError(f"service {self.service!r}: give udpout:HOST:PORT, where the "
                             f"service listens")
        if not 0 <= self.telemetry_jitter < 1:
            raise ValueError(f"telemetry_jitter must be in [0, 1), got {self.telemetry_jitter}")
        for name in ("gps_noise_m", "queue_change_hz"):
            if not 0 <= getattr(self, name) < math.inf:
                raise ValueError(f"{name} must be >= 0 and finite, got {getattr(self, name)}")
        if self.telemetry_slots < 1:
            raise ValueError(f"telemetry_slots must be >= 1, got {self.telemetry_slots}")
        for name in ("telemetry_hz", "heartbeat_hz", "traffic_hz"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not 0 <= self.hop_report_hz < math.inf:
            raise ValueError(f"hop_report_hz must be >= 0, got {self.hop_report_hz}")


@dataclass
class SimUAV:
    """One simulated UAV: its sysid, codec, socket and own route table."""

    sysid: int
    codec: Codec
    table: RouteTable
    endpoint: UdpEndpoint | None = None
    silent: bool = False
    """Destroyed or failed: sends nothing, receives nothing, forwards nothing."""
    misaddressed: int = 0
    """ROUTE_NEXT_HOP messages that named another target_system."""


@dataclass
class AttackRecord:
    """One attack: its targets, when its notices went out, and its recovery clock."""

    targets: list[int]
    notice_sent_s: float
    clock: RecoveryClock
    truth_before: Topology = field(repr=False)


class RoutesTimeout(TimeoutError):
    """Some flows had no complete chain of next hops by the deadline.

    ``heard`` is how many ROUTE_NEXT_HOP the UAVs had received: 0 means the service never
    answered; more means it answers but routed none of ``missing`` (no path, or a UAV of the
    flow that it holds as attacked). ``heartbeats`` counts the service's HEARTBEATs the UAVs
    received: with ``heard`` 0, more than none means the service is up but sent no route.
    """

    def __init__(self, message: str, missing: list[Flow], heard: int, heartbeats: int = 0):
        super().__init__(message)
        self.missing = missing
        self.heard = heard
        self.heartbeats = heartbeats


class RoutesSettled(RoutesTimeout):
    """The service settled without routing every flow (:meth:`SimulatedSwarm.wait_routes`
    with ``settle_s``): each flow in ``missing`` was declared unreachable at its source or has
    no entry there, and no table changed for ``settle_s`` seconds. A :class:`RoutesTimeout`,
    raised before the deadline because waiting longer would not change the answer."""


def _flow_list(flows: Iterable[Flow]) -> str:
    return ", ".join(f"{s}->{d}" for s, d in flows)


class SimulatedSwarm:
    """N UAVs and an attacker talking MAVLink to one routing service over loopback.

    Use as ``async with SimulatedSwarm(config, flows) as swarm:``. Times are the event loop's
    monotonic clock in seconds.

    Parameters
    ----------
    config : SwarmConfig
    flows : iterable of (source, destination)
        Flows whose packets the swarm forwards and measures. ``announce`` sends a ROUTE_FLOW
        add for each from its source UAV at start; leave it False when the service was given
        the flows with ``--flow``.
    """

    def __init__(self, config: SwarmConfig = SwarmConfig(), flows: Iterable[Flow] = (),
                 announce: bool = False):
        self.config = config
        scenario = generate(config.nodes, config.seed, config.params,
                            area_m=config.area.size_m,
                            altitude_m=(config.area.altitude_min_m, config.area.altitude_max_m))
        self.ids: tuple[int, ...] = tuple(scenario.ids)
        self.queue_packets = np.array([n.queue for n in scenario.nodes], dtype=float)
        self.mobility = RandomWaypoint([[n.x, n.y, n.z] for n in scenario.nodes],
                                       config.speed_mps, np.random.default_rng(config.seed + 1),
                                       config.area)
        self.frame = LocalFrame(*config.origin)
        keys = config.signing_keys or {}
        self.uavs = {i: SimUAV(i, Codec(i, UAV_COMPID,
                                        signing_key=keys.get(i, config.signing_key)),
                               RouteTable(i)) for i in self.ids}
        self.tables: dict[int, RouteTable] = {i: u.table for i, u in self.uavs.items()}
        """Each UAV's own table, by sysid."""
        self.attacker = Attacker(Codec(config.attacker_sysid, 1, signing_key=config.signing_key),
                                 timeout_s=config.notice_timeout_s)
        self._attacker_endpoint: UdpEndpoint | None = None
        self.flows: list[Flow] = []
        self._announce_at_start = [tuple(f) for f in flows] if announce else []
        self._announcing: dict[Flow, list[float]] = {}
        """Flows added by ROUTE_FLOW whose source holds no route yet: [last sent, sends]."""
        for flow in flows:
            self._check_flow(flow)
            self.flows.append((int(flow[0]), int(flow[1])))
        self.meter = FlowMeter()
        self.splitters = {i: Splitter() for i in self.ids}
        """Each UAV's per-packet split over the next hops of its entries (``serve --paths``)."""
        self.phase: str | None = None
        """Label under which flow packets are measured; None sends no flow packets."""
        self.attacks: list[AttackRecord] = []
        self.acks: list[AttackAck] = []
        self.route_messages = 0
        self.service_heartbeats = 0
        """HEARTBEATs from the service's sysid that the UAVs received."""
        self._last_route_change_s = -math.inf
        """Loop time a ROUTE_NEXT_HOP last changed a UAV's table."""
        self._truth: Topology | None = None
        self._optimum: dict[Flow, float] = {}
        self._fixes_cache: np.ndarray | None = None
        self._changed: asyncio.Event | None = None
        self._tasks: list[asyncio.Task] = []
        self._started_s = 0.0
        self._last_tick_s = 0.0
        self._last_heartbeat_s = np.full(len(self.ids), -math.inf)
        self._slots = min(config.telemetry_slots, len(self.ids))
        self._slot = 0
        # each disturbance its own stream, so turning one on leaves the others' draws alone
        self._noise_rng = np.random.default_rng([config.seed, 2])
        self._telemetry_rng = np.random.default_rng([config.seed, 3])
        self._queue_rng = np.random.default_rng([config.seed, 4])
        self._queue_clock_s = 0.0  # swarm time the queue changes have run to
        self._queue_due_s = (self._queue_rng.exponential(1.0 / config.queue_change_hz,
                                                         len(self.ids))
                             if config.queue_change_hz > 0 else None)
        """Swarm time of each UAV's next queue change (its Poisson clock)."""
        self._next_telemetry_s = np.zeros(len(self.ids))
        """Loop time each UAV's next telemetry is due (asynchronous telemetry only)."""
        self.queue_changes = 0
        """Queues drawn again so far (:attr:`SwarmConfig.queue_change_hz`)."""
        self.ticks = 0
        """Ticks so far; a tick is one slot, so there are telemetry_hz * slots a second."""
        self.late_ticks = 0
        """Ticks that started later than one period after they were due (a loaded machine)."""
        self.hop_reports = 0
        """ROUTE_HOP_REPORT sent by the UAVs."""
        self.hop_reports_skipped = 0
        """Forwarded hops not reported (the UAV had reported one less than
        ``1 / hop_report_hz`` before)."""
        self._next_report_s = dict.fromkeys(self.ids, -math.inf)

    # --- life cycle -------------------------------------------------------------------

    async def __aenter__(self) -> "SimulatedSwarm":
        await self.start()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    async def start(self) -> None:
        """Open one endpoint per UAV and one for the attacker, then start ticking."""
        loop = asyncio.get_running_loop()
        self._changed = asyncio.Event()
        try:
            for uav in self.uavs.values():
                uav.endpoint = await self._open(lambda d, a, u=uav: self._on_uav_datagram(u, d, a))
            self._attacker_endpoint = await self._open(self._on_attacker_datagram)
        except BaseException:
            await self.close()
            raise
        self._started_s = self._last_tick_s = loop.time()
        self._queue_clock_s = 0.0
        period_s = 1.0 / self.config.telemetry_hz
        self._next_telemetry_s = self._started_s + self._telemetry_rng.uniform(
            0.0, period_s, len(self.ids))
        self._tick()  # the first telemetry goes out now, not one period later
        for flow in self._announce_at_start:
            self.announce_flow(flow)
        self._tasks = [asyncio.create_task(self._tick_forever(), name="sim-tick"),
                       asyncio.create_task(self._traffic_forever(), name="sim-traffic")]

    async def _open(self, on_datagram) -> UdpEndpoint:
        """A socket of its own for one sysid, connected to the service (ephemeral port)."""
        return await open_udp(self.config.service, on_datagram)

    async def close(self) -> None:
        """Stop ticking and close every socket. Safe to call twice."""
        tasks, self._tasks = self._tasks, []
        for task in tasks:
            task.cancel()
        for task in tasks:
            try:
                await task
            except asyncio.CancelledError:
                pass
        for endpoint in [u.endpoint for u in self.uavs.values()] + [self._attacker_endpoint]:
            if endpoint is not None:
                endpoint.close()

    @property
    def last_tick_s(self) -> float:
        """Loop time of the latest tick."""
        return self._last_tick_s

    @property
    def addresses(self) -> dict[int, tuple[str, int]]:
        """Each UAV's local (host, port), as the service should learn it."""
        return {i: tuple(u.endpoint.local_address[:2])
                for i, u in self.uavs.items() if u.endpoint is not None and not u.endpoint.closed}

    # --- flows --------------------------------------------------------------------------

    def _check_flow(self, flow: Flow) -> None:
        s, d = flow
        if s not in self.uavs or d not in self.uavs or s == d:
            raise ValueError(f"flow {s}:{d} must join two different UAVs of 1..{len(self.ids)}")

    def add_flow(self, flow: Flow, announce: bool = True) -> None:
        """Measure ``flow`` from now on; with ``announce``, send ROUTE_FLOW add from its source."""
        self._check_flow(flow)
        flow = (int(flow[0]), int(flow[1]))
        if flow not in self.flows:
            self.flows.append(flow)
        if announce:
            self.announce_flow(flow)

    def announce_flow(self, flow: Flow, action: int = ACTION_ADD) -> None:
        """Send ROUTE_FLOW (add or remove) for ``flow`` from its source UAV's endpoint.

        ROUTE_FLOW has no ACK, so an add is re-sent every ``retry_interval_s`` (at most
        ``max_retries`` times) until the source holds an entry for the destination.
        """
        self._send_flow(flow, action)
        if action == ACTION_ADD:
            self._announcing[flow] = [asyncio.get_running_loop().time(), 1]
        else:
            self._announcing.pop(flow, None)

    def _send_flow(self, flow: Flow, action: int) -> None:
        uav = self.uavs[flow[0]]
        uav.endpoint.send(uav.codec.encode(
            FlowRequest(uav.sysid, UAV_COMPID, flow[0], flow[1], action)))

    def _reannounce_flows(self, now: float) -> None:
        """Re-send ROUTE_FLOW add for flows whose source has still heard nothing."""
        for flow, state in list(self._announcing.items()):
            if self.uavs[flow[0]].table.entry(flow[1]) is not None:
                del self._announcing[flow]
            elif state[1] > self.config.max_retries:
                del self._announcing[flow]  # given up; wait_routes reports the flow
            elif now - state[0] >= self.config.retry_interval_s:
                self._send_flow(flow, ACTION_ADD)
                state[0], state[1] = now, state[1] + 1

    def remove_flow(self, flow: Flow, announce: bool = True) -> None:
        """Stop measuring ``flow``; with ``announce``, send ROUTE_FLOW remove."""
        if flow in self.flows:
            self.flows.remove(flow)
        if announce:
            self.announce_flow(flow, ACTION_REMOVE)

    # --- ground truth -------------------------------------------------------------------

    @property
    def started_s(self) -> float:
        """Loop time the swarm started (its mobility and queue clocks run from there)."""
        return self._started_s

    def truth(self) -> Topology:
        """The true swarm now: positions, queues, and every silent UAV destroyed."""
        if self._truth is None:
            silent = [i for i, u in self.uavs.items() if u.silent]
            self._truth = build_topology(self.ids, self.mobility.positions_m,
                                         self.queue_packets, self.config.params,
                                         attacked=silent)
            self._optimum = {}
        return self._truth

    def optimal_delay_s(self, flow: Flow) -> float:
        """Dijkstra's least end-to-end delay (eq. (6)) for ``flow`` on the ground truth now."""
        truth = self.truth()
        if flow not in self._optimum:
            self._optimum[flow] = optimal_route(truth.delay_s, truth.index(flow[0]),
                                                truth.index(flow[1])).delay_s
        return self._optimum[flow]

    def optimal_path(self, flow: Flow) -> list[int] | None:
        truth = self.truth()
        route = optimal_route(truth.delay_s, truth.index(flow[0]), truth.index(flow[1]))
        return None if route.path is None else truth.node_ids(route.path)

    def chain(self, flow: Flow):
        """The path the UAVs' tables describe for ``flow`` (see :func:`sim.routes.follow_tables`)."""
        return follow_tables(self.tables, *flow)

    # --- faults and attacks -------------------------------------------------------------

    def silence(self, sysid: int) -> None:
        """``sysid`` goes silent and stops forwarding (destroyed, or a fault without a notice)."""
        self.uavs[sysid].silent = True
        self._truth = None
        self._notify()

    def choose_targets(self, k: int) -> list[int]:
        """The top-``k`` NIRM UAVs of the ground truth, never a flow's source or destination."""
        protected = {n for flow in self.flows for n in flow}
        return importance.attack_targets(self.truth(), k, protected=protected)

    def attack(self, k: int = 3, targets: Iterable[int] | None = None) -> AttackRecord:
        """Destroy ``targets`` (default: the top-``k`` NIRM UAVs) and notify the service.

        The UAVs go silent at once. The notices go out now and are retried from the tick
        until acknowledged. If measuring, the phase switches to ``"after"``.
        """
        targets = self.choose_targets(k) if targets is None else [int(t) for t in targets]
        truth_before = self.truth()
        now = asyncio.get_running_loop().time()
        clock = RecoveryClock(now, targets, self.flows, self.tables)
        for t in targets:
            self.silence(t)
        self.attacker.notify(targets, now, time_usec=int(time.time() * 1e6))
        record = AttackRecord(targets, now, clock, truth_before)
        self.attacks.append(record)
        self._send_notices(now)
        if self.phase is not None:
            self.phase = "after"
        return record

    # --- waiting ------------------------------------------------------------------------

    def _notify(self) -> None:
        """Wake every :meth:`until` waiter (state changed)."""
        if self._changed is not None:
            self._changed.set()
            self._changed = asyncio.Event()

    async def until(self, predicate: Callable[[], bool], timeout_s: float,
                    what: str = "condition") -> None:
        """Return once ``predicate()`` holds; raise TimeoutError naming ``what`` after
        ``timeout_s``. The predicate is checked on every route arrival, ACK and tick."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while not predicate():
            self._raise_if_crashed()
            remaining = deadline - loop.time()
            if remaining <= 0:
                raise TimeoutError(f"timed out after {timeout_s:g} s waiting for {what}")
            try:
                await asyncio.wait_for(self._changed.wait(), remaining)
            except asyncio.TimeoutError:
                pass

    def _raise_if_crashed(self) -> None:
        """Re-raise the error of a tick or traffic task that died (a bug), not time out."""
        for task in self._tasks:
            if task.done() and not task.cancelled() and task.exception() is not None:
                raise RuntimeError(f"simulator task {task.get_name()} failed") \
                    from task.exception()

    def routed(self, flow: Flow) -> bool:
        """True when the tables carry ``flow`` from source to destination, loop-free."""
        return self.chain(flow).complete

    def settled_without_route(self, flow: Flow) -> bool:
        """True when ``flow``'s source holds no usable entry for its destination: the service
        declared it unreachable there, or sent the source nothing for it (an attacked source).
        A source with a usable entry whose chain breaks further on is not settled: the next
        refresh may bring the missing entry."""
        entry = self.tables[flow[0]].entry(flow[1])
        return entry is None or not entry.usable

    async def wait_routes(self, timeout_s: float = 10.0, flows: Iterable[Flow] | None = None,
                          settle_s: float | None = None):
        """Wait until every flow (default: all) has a complete chain of next hops.

        Raises :class:`RoutesTimeout` (a TimeoutError) naming the flows still without one.
        With ``settle_s``, gives up early with :class:`RoutesSettled` once the service has
        answered (some ROUTE_NEXT_HOP came in), every flow is routed or
        :meth:`settled_without_route`, and no table changed for ``settle_s`` seconds.
        """
        flows = list(self.flows if flows is None else flows)
        loop = asyncio.get_running_loop()

        def settled() -> bool:
            return (settle_s is not None and self.route_messages > 0
                    and loop.time() - self._last_route_change_s >= settle_s
                    and all(self.routed(f) or self.settled_without_route(f) for f in flows))

        def missing() -> list[Flow]:
            return [f for f in flows if not self.routed(f)]

        try:
            await self.until(lambda: all(self.routed(f) for f in flows) or settled(),
                             timeout_s, f"routes of flows {flows}")
        except TimeoutError:
            left = missing()
            raise RoutesTimeout(f"timed out after {timeout_s:g} s waiting for routes: "
                                f"{len(left)} of {plural(len(flows), 'flow')} without one "
                                f"({_flow_list(left)})", left, self.route_messages,
                                self.service_heartbeats) from None
        left = missing()
        if left:
            raise RoutesSettled(f"no route for {len(left)} of {plural(len(flows), 'flow')} "
                                f"({_flow_list(left)}), and nothing new from the service for "
                                f"{settle_s:g} s", left, self.route_messages,
                                self.service_heartbeats)

    async def wait_recovered(self, timeout_s: float = 10.0) -> AttackRecord:
        """Wait until every flow hit by the last attack has its recovered next hops."""
        record = self.attacks[-1]
        await self.until(lambda: record.clock.complete, timeout_s,
                         f"recovery from the attack on {record.targets}")
        return record

    async def wait_acked(self, timeout_s: float = 5.0) -> None:
        """Wait until every notice is acknowledged or out of retries."""
        loop = asyncio.get_running_loop()
        await self.until(lambda: self.attacker.settled(loop.time()), timeout_s, "attack ACKs")

    async def run_for(self, duration_s: float) -> None:
        """Let the swarm fly and (if measuring) send flow packets for ``duration_s``.

        Measurement windows are the one place a duration is the point, not a wait.
        """
        await asyncio.sleep(duration_s)
        self._raise_if_crashed()

    # --- incoming -----------------------------------------------------------------------

    def _on_uav_datagram(self, uav: SimUAV, data: bytes, addr) -> None:
        if uav.silent:
            return
        now = asyncio.get_running_loop().time()
        changed = False
        for event in uav.codec.receive(data, addr):
            if not isinstance(event, RouteNextHop):
                if isinstance(event, Heartbeat) and event.sysid == self.config.service_sysid:
                    self.service_heartbeats += 1
                continue
            if event.target_system != uav.sysid:
                uav.misaddressed += 1
                continue
            self.route_messages += 1
            changed |= uav.table.accept(event, now)
        if changed:
            self._last_route_change_s = now
            for record in self.attacks:
                record.clock.update(self.tables)
            self._notify()

    def _on_attacker_datagram(self, data: bytes, addr) -> None:
        now = asyncio.get_running_loop().time()
        acks = self.attacker.receive(data, addr, now)
        if acks:
            self.acks.extend(acks)
            self._notify()

    # --- the tick -----------------------------------------------------------------------

    async def _tick_forever(self) -> None:
        loop = asyncio.get_running_loop()
        telemetry_period_s = 1.0 / self.config.telemetry_hz
        period_s = telemetry_period_s / self._slots
        due_s = self._last_tick_s + period_s
        while True:
            await asyncio.sleep(max(0.0, due_s - loop.time()))
            now = loop.time()
            if now - due_s > telemetry_period_s:
                self.late_ticks += 1
                due_s = now  # skip missed ticks instead of bursting to catch up
            self._tick()
            due_s += period_s

    def _tick(self) -> None:
        """Move, send this slot's telemetry, retry notices and flow announcements."""
        now = asyncio.get_running_loop().time()
        dt_s = now - self._last_tick_s
        self._last_tick_s = now
        self.ticks += 1
        if self.config.speed_mps > 0 and dt_s > 0:
            self.mobility.step(dt_s)
            self._truth = None
        self._change_queues(dt_s)
        self._send_telemetry(now, self._due_members(now))
        self._send_notices(now)
        self._reannounce_flows(now)
        self._notify()

    def _due_members(self, now: float) -> np.ndarray:
        """The UAVs (indices) whose telemetry is due in this tick: this slot's, or with
        asynchronous telemetry those whose own next time has come (then drawn again)."""
        jitter = self.config.telemetry_jitter
        if jitter == 0:
            members = np.arange(self._slot, len(self.ids), self._slots)
            self._slot = (self._slot + 1) % self._slots
            return members
        members = np.flatnonzero(self._next_telemetry_s <= now)
        period_s = 1.0 / self.config.telemetry_hz
        later = self._next_telemetry_s[members] + period_s * (
            1.0 + self._telemetry_rng.uniform(-jitter, jitter, members.size))
        self._next_telemetry_s[members] = np.maximum(later, now)  # a late tick skips, not bursts
        return members

    def _change_queues(self, dt_s: float) -> None:
        """Run the queues' Poisson clocks ``dt_s`` on: each UAV whose clock fired draws its
        queue again, then its next gap. The changes are taken in the order of their times,
        so the queues at a swarm time do not depend on how the ticks cut it (two runs of one
        seed see the same queues at the same time since their start)."""
        due = self._queue_due_s
        if due is None or dt_s <= 0:
            return
        self._queue_clock_s += dt_s
        rng, mean_gap_s = self._queue_rng, 1.0 / self.config.queue_change_hz
        low, high = CHANGED_QUEUE_RANGE
        while True:
            k = int(np.argmin(due))
            if due[k] > self._queue_clock_s:
                break
            self.queue_packets[k] = rng.integers(low, high + 1)
            due[k] += rng.exponential(mean_gap_s)
            self.queue_changes += 1
            self._truth = None

    def _send_telemetry(self, now: float, members: np.ndarray) -> None:
        """One datagram per live UAV of ``members`` (indices): position and queue, and a
        heartbeat if due (with GPS_RAW_INT when the fixes have noise)."""
        heartbeat_due = now - self._last_heartbeat_s[members] >= 1.0 / self.config.heartbeat_hz
        self._last_heartbeat_s[members[heartbeat_due]] = now
        boot_ms = int((now - self._started_s) * 1000)
        positions, velocity = self.mobility.positions_m, self.mobility.velocity_mps
        fixes = self._fixes(members)
        lp = self.config.params.packet_bytes
        sigma_m = self.config.gps_noise_m
        for k, fix, heartbeat in zip(members.tolist(), fixes, heartbeat_due.tolist()):
            sysid = self.ids[k]
            uav = self.uavs[sysid]
            if uav.silent:
                continue
            codec = uav.codec
            datagram = codec.encode(position_report(sysid, UAV_COMPID, boot_ms, fix,
                                                    positions[k], velocity[k]))
            datagram += codec.encode(QueueReport(sysid, UAV_COMPID,
                                                 int(self.queue_packets[k]), lp))
            if heartbeat:
                datagram += codec.encode(Heartbeat(sysid, UAV_COMPID, MAV_TYPE_QUADROTOR,
                                                   MAV_AUTOPILOT_INVALID,
                                                   system_status=MAV_STATE_ACTIVE))
                if sigma_m > 0:
                    datagram += codec.encode(gps_report(sysid, UAV_COMPID, boot_ms * 1000, fix,
                                                        sigma_m))
            uav.endpoint.send(datagram)

    def _fixes(self, members: np.ndarray) -> np.ndarray:
        """Geodetic fixes of the UAVs ``members`` (indices) now, with their GPS error; a
        static swarm without one converts once."""
        sigma = self.config.gps_noise_m
        if sigma > 0:
            error = self._noise_rng.normal(0.0, sigma, (members.size, 3))
            return geodetic_fixes(self.frame, self.mobility.positions_m[members] + error)
        if self.config.speed_mps > 0:
            return geodetic_fixes(self.frame, self.mobility.positions_m[members])
        if self._fixes_cache is None:
            self._fixes_cache = geodetic_fixes(self.frame, self.mobility.positions_m)
        return self._fixes_cache[members]

    async def _traffic_forever(self) -> None:
        """One packet per flow every ``1 / traffic_hz`` s, evenly spaced, while measuring."""
        loop = asyncio.get_running_loop()
        period_s = 1.0 / self.config.traffic_hz
        due_s = loop.time() + period_s
        while True:
            await asyncio.sleep(max(0.0, due_s - loop.time()))
            due_s = max(due_s + period_s, loop.time())  # a late packet does not burst
            self._send_traffic()

    def _send_traffic(self) -> None:
        """Forward one packet of every flow along the UAVs' tables and record it."""
        if self.phase is None:
            return
        truth = self.truth()
        now = asyncio.get_running_loop().time()
        for flow in self.flows:
            trip = self.meter.send(self.phase, self.tables, truth, flow, self.config.ttl,
                                   optimal_delay_s=self.optimal_delay_s(flow),
                                   splitters=self.splitters)
            if self.config.hop_report_hz > 0:
                self._report_hops(trip, truth, flow[1], now)

    def _report_hops(self, trip, truth: Topology, destination: int, now: float) -> None:
        """Each UAV that forwarded ``trip`` reports its hop (ROUTE_HOP_REPORT), rate-bounded.

        A hop's delay is the ground truth's T_ij (eq. (5) on the sender's true queue): the
        delay the swarm charges the packet. The last hop of a trip that ended on a link that
        was down is reported lost.
        """
        path = trip.path
        lost_at = len(path) - 2 if trip.outcome is Outcome.LINK_DOWN else -1
        gap_s = 1.0 / self.config.hop_report_hz
        stamp = int(time.time() * 1e6)
        for k in range(len(path) - 1):
            sender, hop = path[k], path[k + 1]
            uav = self.uavs[sender]
            if uav.silent:
                continue
            if now < self._next_report_s[sender]:
                self.hop_reports_skipped += 1
                continue
            self._next_report_s[sender] = now + gap_s
            lost = k == lost_at
            delay_us = 0 if lost else min(0xFFFFFFFF, round(
                float(truth.delay_s[truth.index(sender), truth.index(hop)]) * 1e6))
            uav.endpoint.send(uav.codec.encode(HopReport(sender, UAV_COMPID, stamp, delay_us,
                                                         destination, hop, int(lost))))
            self.hop_reports += 1

    def _send_notices(self, now: float) -> None:
        for packet in self.attacker.due(now):
            self._attacker_endpoint.send(packet)
