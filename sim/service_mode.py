"""The service itself as a routing mode of the field world: its sans-IO engine, in-process.

:class:`ServiceMode` runs :class:`mavroute.control.engine.Engine` (the core of ``mavroute
serve``) inside a :class:`sim.world.FieldWorld` and talks to it in MAVLink bytes, as the UAVs
would over the air, with the world's simulated seconds as the engine's clock:

- every fix the ground station receives (noisy, late, or lost by the world) becomes the UAV's
  GLOBAL_POSITION_INT (:func:`sim.telemetry.position_report`);
- every ``queue_period_s`` each UAV sends QUEUE_STATUS with the packets queued at it now
  (``world.queue_packets``) and their airtime (``queued_work_us``: ``world.work_s``, the
  unfinished work link state advertises), unless ``queue_period_s`` is None (the service is never told the
  queues and prices them at its default) or ``queue_report`` says something else (a liar);
- every hop a UAV forwarded becomes its ROUTE_HOP_REPORT (:func:`sim.hop_report.hop_report`),
  unless ``report_hops`` is False;
- every ``tick_s`` the engine's timed work runs (timeouts, link checks, drift checks, repeats,
  refresh) and every due recompute runs at once; its ROUTE_NEXT_HOP messages are decoded into
  one :class:`sim.routes.RouteTable` per UAV, which :meth:`ServiceMode.next_hop` reads. With
  several next hops (``serve --paths``: the multipath extension) a UAV splits per packet by
  their weights (:class:`mavroute.control.multipath.Splitter`, smooth weighted round robin)
  over those that are its radio neighbours now; a hop out of range gets no packet until it is
  back, and when none is a neighbour the packet waits for the primary like a single path's;
- a UAV whose next hop is not its radio neighbour now (a link the service still believes in,
  from fixes a few metres off) reports that hop lost (ROUTE_HOP_REPORT ``lost`` 1, as a radio
  whose transmission got no acknowledgement would, and as :class:`sim.swarm.SimulatedSwarm`
  reports a hop over a link that was down), at most once every ``unreachable_report_s`` per
  next hop, so the measured loss prices that link out of the routes.

Control traffic costs what it costs every mode of the world: each QUEUE_STATUS, hop report,
ROUTE_FLOW and ROUTE_NEXT_HOP crosses the world's control channel (:mod:`sim.control`: late,
lossy; the fixes are the world's telemetry, already late and lossy), and a recompute takes the
CPU time it really took (measured) in simulated time: its pushes leave that long after it
started. Attack notices reach the engine through :meth:`ServiceMode.receive_notice`, which the
caller drives over the same channel. The messages are counted by kind
(:attr:`ServiceMode.messages`, a lost one too) and in :attr:`control_messages` (a notice and
its ACK by their sender, the field experiment's attacker, once per send).

``learning`` is ``"model"`` (``serve --learning model``: routes learned on the model of fixes and
QUEUE_STATUS, with the measured hop delays replacing the model's cost where fresh) or
``"online"`` (``serve --learning online``: Q-values learned from the measured hop delays).
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import replace

import numpy as np

from mavroute.control.config import LEARNING_MODES
from mavroute.control.engine import DEFAULT_TICK_S
from mavroute.control.multipath import Splitter
from mavroute.geo import LocalFrame
from mavroute.ids import is_uav_sysid
from mavroute.link.codec import Codec
from mavroute.link.events import ACTION_ADD, FlowRequest, QueueReport, RouteNextHop
from mavroute.rl.online import EXPLORE_FRACTION

from .hop_report import hop_report, lost_hop_report
from .modes import RoutingMode
from .routes import RouteTable
from .telemetry import geodetic_fixes, position_report

DEFAULT_QUEUE_PERIOD_S = 0.5
"""QUEUE_STATUS period of each UAV (the field world's default for this mode)."""
DEFAULT_UNREACHABLE_REPORT_S = 0.05
"""Least time between two lost reports of one UAV for one next hop out of its radio range (a
held packet asks again every 50 ms: :attr:`sim.world.FieldConfig.route_retry_s` of the field
experiment)."""
FLOW_REASK_S = 0.2
"""A UAV still without an entry this long after its ROUTE_FLOW asks again (then after twice
as long each time, up to :data:`FLOW_REASK_MAX_S`): a few control-channel latencies."""
FLOW_REASK_MAX_S = 3.2
EPOCH_S = 1_700_000_000.0
"""The wall-clock instant of world time 0 (UNIX seconds), for time_usec stamps."""
EPOCH_USEC = round(EPOCH_S * 1e6)
ORIGIN = LocalFrame(47.3977419, 8.5455938, 488.0)
"""Where the world's ENU origin is on the globe (the fixes are geodetic)."""
UAV_COMPID = 1


class ServiceMode(RoutingMode):
    """``mavroute serve``'s engine as a :class:`~sim.modes.RoutingMode` of a field world.

    Parameters
    ----------
    learning : {"model", "online"}
        ``serve --learning``.
    flows : iterable of (source, destination), optional
        World indices of the flows the service routes from the start (``--flow``). A packet
        at a UAV with no entry for its destination asks for one: the UAV sends ROUTE_FLOW
        (uav, destination) (``auto_flows``), and asks again while it still has none,
        :data:`FLOW_REASK_S` after the first ask and twice as long after each further one, up
        to :data:`FLOW_REASK_MAX_S` (a lost request or a lost push; the service answers an
        ask with the entry it has for the UAV); once it has a usable entry, the next time it
        has none (a withdrawal, UNREACHABLE) it asks at once, with the waits from the start.
        The packet waits or is dropped as the world says (``no_route``).
    ids : sequence of int, optional
        The sysid of each world index; default ``index + 1``. Never the service's sysid.
    explore : float
        ``serve --explore``: the fraction of pushes the online mode may send over a
        non-greedy next hop (0: none).
    queue_period_s : float or None
        QUEUE_STATUS period; None sends none (the service never learns the queues).
    queue_report : callable, optional
        ``queue_report(uav, now_s) -> packets``: what a UAV says is queued (default: the
        truth, ``world.queue_packets(uav)``). A lying UAV for the tests.
    report_hops : bool
        Send a ROUTE_HOP_REPORT for the hops a UAV forwards.
    hop_report_hz : float, optional
        Most reports a UAV sends a second (one per forwarded hop, at least
        ``1 / hop_report_hz`` apart, as :class:`sim.swarm.SimulatedSwarm` bounds them; the hops
        in between are not reported and counted in ``messages["hop_unreported"]``, not a
        control message). None reports every hop.
    auto_flows : bool
        See ``flows``.
    tick_s : float
        Period of the engine's timed work.
    config : ServiceConfig, optional
        The service's settings; ``learning`` and ``explore`` of this constructor override
        its own. Default: ``ServiceConfig(heartbeat_s=0, learn_in_thread=False)`` with the
        world's O_min/O_max when its links are radio links.
    paths : int, optional
        ``serve --paths``: next hops per (UAV, destination); None keeps the config's (the
        service's default). 1 is the paper's single next hop.
    online_params : mavroute.rl.online.OnlineParams, optional
        The online learner's alpha, gamma, lambda (``serve`` has no flag for them; its
        defaults are these' defaults); ``explore`` above still applies.
    cpu_clock : callable, optional
        What a recompute's CPU time is read from (default ``time.process_time``: the time
        it really took, so that repeats of a seed differ by it). A constant makes every
        recompute take no simulated time and a run repeat bit for bit (for tests).
    unreachable_report_s : float or None
        Least time between two lost reports of one UAV for one next hop that is not its radio
        neighbour when a packet needs it (sent only with ``report_hops``); None sends none, and
        the service learns of such a link only from the fixes.

    Attributes
    ----------
    engine : Engine
    tables : dict
        World index -> :class:`~sim.routes.RouteTable` of what the service pushed to it.
    messages : collections.Counter
        Control messages by kind: ``fix``, ``queue``, ``hop_report``, ``flow`` (sent to the
        service) and ``push`` (ROUTE_NEXT_HOP received by a UAV).
    unreachable_reports : int
        Of the ``hop_report`` messages, the lost reports of next hops out of radio range.
    """

    name = "service"

    def __init__(self, learning: str = "model", *, flows: Iterable[tuple[int, int]] = (),
                 ids: Sequence[int] | None = None, explore: float = 0.0,
                 queue_period_s: float | None = DEFAULT_QUEUE_PERIOD_S,
                 queue_report: Callable[[int, float], int] | None = None,
                 report_hops: bool = True, auto_flows: bool = True,
                 tick_s: float = DEFAULT_TICK_S, config=None, online_params=None,
                 hop_report_hz: float | None = None, paths: int | None = None,
                 cpu_clock: Callable[[], float] = time.process_time,
                 unreachable_report_s: float | None = DEFAULT_UNREACHABLE_REPORT_S):
        super().__init__()
        if learning not in LEARNING_MODES:
            raise ValueError(f"learning must be one of {', '.join(LEARNING_MODES)}, "
                             f"got {learning!r}")
        if explore not in EXPLORE_FRACTION:
            raise ValueError(f"explore must be in [0, 1], got {explore}")
        if queue_period_s is not None and not queue_period_s > 0:
            raise ValueError(f"queue_period_s must be > 0 or None, got {queue_period_s}")
        if not tick_s > 0:
            raise ValueError(f"tick_s must be > 0, got {tick_s}")
        if paths is not None and not 1 <= int(paths) <= 3:
            raise ValueError(f"paths must be 1, 2 or 3 (ROUTE_NEXT_HOP carries up to 3 next "
                             f"hops), got {paths}")
        self.paths = None if paths is None else int(paths)
        self.learning = learning
        self.name = f"service_{learning}"
        self.explore = float(explore)
        self.initial_flows = tuple((int(s), int(d)) for s, d in flows)
        self.ids = None if ids is None else [int(i) for i in ids]
        self.queue_period_s = queue_period_s
        self.queue_report = queue_report
        self.report_hops = report_hops
        if hop_report_hz is not None and not hop_report_hz > 0:
            raise ValueError(f"hop_report_hz must be > 0 or None, got {hop_report_hz}")
        self.hop_report_hz = hop_report_hz
        self._next_report_s: dict[int, float] = {}
        if unreachable_report_s is not None and not unreachable_report_s > 0:
            raise ValueError(f"unreachable_report_s must be > 0 or None, "
                             f"got {unreachable_report_s}")
        self.unreachable_report_s = unreachable_report_s
        self._next_unreachable_s: dict[tuple[int, int], float] = {}
        self.unreachable_reports = 0
        self.auto_flows = auto_flows
        self.tick_s = float(tick_s)
        self._config = config
        self.online_params = online_params
        self._cpu_clock = cpu_clock
        self.messages: Counter[str] = Counter()
        self.fix_bytes = 0
        """Bytes of the GLOBAL_POSITION_INT frames the UAVs sent (not on the control channel)."""
        self.recompute_cpu_s = 0.0
        """CPU time of every recompute so far (each delays its pushes by its own)."""
        self.engine = None
        self.tables: dict[int, RouteTable] = {}
        self._asked: dict[tuple[int, int], tuple[float, float]] = {
            f: (FLOW_REASK_MAX_S, FLOW_REASK_MAX_S) for f in self.initial_flows}
        """(uav, destination) -> (when the UAV may ask again, the wait after that) while it
        has no usable entry: of the flows the service was given (their sources ask only if
        none came in the first :data:`FLOW_REASK_MAX_S`), and of those it asked for."""

    @property
    def control_bytes(self) -> int:
        """The encoded bytes of every control message: the fixes' and the control channel's
        (pushes, QUEUE_STATUS, hop reports, flow requests, notices and their ACKs)."""
        return self.fix_bytes + (0 if self.world is None else self.world.control.total_bytes)

    # --- setting up --------------------------------------------------------------------

    def attach(self, world) -> None:
        from mavroute.control.engine import Engine, ServiceConfig

        super().attach(world)
        if world.links.positions_m is None:
            raise ValueError("ServiceMode needs a world with positions (RadioLinks): the "
                             "service builds its links from the UAVs' fixes")
        if not world.config.telemetry_period_s > 0:
            raise ValueError("ServiceMode needs telemetry (FieldConfig.telemetry_period_s > 0): "
                             "the service knows a UAV only from its fixes")
        n = world.n
        ids = self.ids if self.ids is not None else list(range(1, n + 1))
        if len(ids) != n or len(set(ids)) != n:
            raise ValueError(f"ids must be {n} distinct sysids, got {ids}")
        config = self._config
        if config is None:
            params = getattr(world.links, "params", None)
            config = ServiceConfig(heartbeat_s=0.0, learn_in_thread=False,
                                   **({} if params is None else
                                      {"o_min_m": params.o_min_m, "o_max_m": params.o_max_m}))
        config = _with_learning(config, self.learning, self.explore)
        config = _with_paths(config, self.paths)
        bad = [i for i in ids if not is_uav_sysid(i, config.sysid)]
        if bad:
            raise ValueError(f"ids {bad} cannot be UAV sysids (the service is {config.sysid})")
        self.ids = ids
        self.index = {sysid: i for i, sysid in enumerate(ids)}
        self.config = config
        online_params = None
        if self.online_params is not None:
            if config.learning != "online":
                raise ValueError("online_params needs learning='online'")
            online_params = replace(self.online_params, explore=self.explore)
        self.engine = Engine(replace(config, origin=ORIGIN, flows=tuple(
            (ids[s], ids[d]) for s, d in self.initial_flows)),
            clock=lambda: EPOCH_S + world.now_s, online_params=online_params)
        self.tables = {i: RouteTable(ids[i]) for i in range(n)}
        self._splitters = [Splitter() for _ in range(n)]
        self._codecs = [Codec(sysid, UAV_COMPID) for sysid in ids]
        self._uav_rx = Codec(254, UAV_COMPID)
        """Decodes what the service sends (one decoder stands for every UAV's radio)."""
        self._boot_ms = 0
        world.every(self.tick_s, self._tick, start_s=world.now_s)
        if self.queue_period_s is not None:
            world.every(self.queue_period_s, self._send_queues)

    def add_flow(self, source: int, destination: int) -> None:
        """Ask the service to route ``source -> destination`` (world indices): a ROUTE_FLOW.
        The next ask of this flow waits :data:`FLOW_REASK_S`, doubling up to
        :data:`FLOW_REASK_MAX_S` (see ``flows``)."""
        ids = self.ids
        _, wait_s = self._asked.get((source, destination), (0.0, FLOW_REASK_S))
        now_s = self.world.now_s if self.world is not None else 0.0
        self._asked[(source, destination)] = (now_s + wait_s, min(2 * wait_s, FLOW_REASK_MAX_S))
        self._send(source, FlowRequest(ids[source], UAV_COMPID, ids[source], ids[destination],
                                       ACTION_ADD), "flow")

    # --- the four hooks ----------------------------------------------------------------

    def next_hop(self, uav: int, destination: int, now_s: float) -> int | None:
        """The next hop of this packet: the split's pick among the next hops in range."""
        hops = self._hops(uav, destination, now_s)
        if hops is None:
            return None
        near, weights = hops
        return self._splitters[uav].pick(destination, near, weights)

    def provisional_hop(self, uav: int, destination: int, now_s: float) -> int | None:
        """The heaviest next hop in range, without counting a pick of the split."""
        hops = self._hops(uav, destination, now_s)
        if hops is None:
            return None
        near, weights = hops
        return near[max(range(len(near)), key=weights.__getitem__)]

    def _hops(self, uav: int, destination: int, now_s: float):
        """(next hops of ``uav`` for ``destination`` that are its radio neighbours now, their
        weights); the primary alone when none is in range (each reported unreachable); None
        without a route (the UAV then asks for a flow: :meth:`_may_ask`)."""
        table = self.tables[uav]
        hops, weights = table.next_hops(self.ids[destination])
        if not hops:
            if self.auto_flows and self._may_ask(uav, destination, now_s):
                self.add_flow(uav, destination)
            return None
        if self._asked:
            self._asked.pop((uav, destination), None)  # the waits start again next time
        index = self.index
        primary = index.get(hops[0])
        linked = self.world.links.linked
        near = [(index[h], w) for h, w in zip(hops, weights)
                if h in index and linked(uav, index[h])]
        if not near:
            for h in hops:
                if h in index:
                    self._report_unreachable(uav, index[h], destination, now_s)
            return None if primary is None else ((primary,), (1,))
        return tuple(h for h, _ in near), tuple(w for _, w in near)

    def _may_ask(self, uav: int, destination: int, now_s: float) -> bool:
        """True when ``uav``, without a usable entry for ``destination``, should send a
        ROUTE_FLOW now: it has not asked since it last had one, or its wait is over."""
        asked = self._asked.get((uav, destination))
        return asked is None or now_s >= asked[0]

    def _report_unreachable(self, uav: int, next_hop: int, destination: int,
                            now_s: float) -> None:
        """``uav`` could not reach ``next_hop`` (not its radio neighbour now): a lost
        ROUTE_HOP_REPORT, at most once every ``unreachable_report_s`` for that link."""
        if not self.report_hops or self.unreachable_report_s is None:
            return
        key = (uav, next_hop)
        if now_s < self._next_unreachable_s.get(key, -1.0):
            return
        self._next_unreachable_s[key] = now_s + self.unreachable_report_s
        self.unreachable_reports += 1
        report = lost_hop_report(uav, next_hop, destination, now_s, self.ids,
                                 epoch_usec=EPOCH_USEC, compid=UAV_COMPID)
        self._send(uav, report, "hop_report")

    def on_hop(self, hop, now_s: float) -> None:
        if self.report_hops:
            if self.hop_report_hz is not None:
                if now_s < self._next_report_s.get(hop.uav, -1.0):
                    self.messages["hop_unreported"] += 1
                    return
                self._next_report_s[hop.uav] = now_s + 1.0 / self.hop_report_hz
            report = hop_report(hop, self.ids, epoch_usec=EPOCH_USEC, compid=UAV_COMPID)
            self._send(hop.uav, report, "hop_report")

    def on_fix(self, fix, now_s: float) -> None:
        position = np.asarray(fix.position_m, dtype=float)
        lat_lon_alt = geodetic_fixes(ORIGIN, position[None, :])[0]
        boot_ms = max(0, round(fix.sent_s * 1000))
        report = position_report(self.ids[fix.uav], UAV_COMPID, boot_ms, lat_lon_alt, position,
                                 (0.0, 0.0, 0.0))
        self._send(fix.uav, report, "fix")

    # --- the exchange ------------------------------------------------------------------

    def _send(self, uav: int, event, kind: str) -> None:
        """UAV ``uav`` sends ``event`` to the service (one datagram): a fix at once (the world
        delayed it already), anything else over the control channel."""
        self.messages[kind] += 1
        self.control_messages += 1
        data = self._codecs[uav].encode(event)
        if kind == "fix":
            self.fix_bytes += len(data)
            self._receive(uav, data)
        else:
            self.world.control.send(kind, lambda t: self._receive(uav, data),
                                    size_bytes=len(data))

    def _receive(self, uav: int, data: bytes) -> None:
        now = self.world.now_s
        outbox = self.engine.receive(data, ("uav", uav), now)
        self._deliver(outbox.messages, now)

    def receive_notice(self, data: bytes, sender, now_s: float) -> list:
        """An encoded attack notice from ``sender`` reached the service: the engine takes it
        and its pushes go out; returns what the engine sent back to ``sender`` (the ACK)."""
        outbox = self.engine.receive(data, sender, now_s)
        self.messages["notice"] += 1  # arrivals; the sender counts each send in control_messages
        self._deliver(outbox.messages, now_s)
        return [m for m in outbox.messages if m.address == sender]

    def _send_queues(self, now_s: float) -> None:
        world = self.world
        for uav in range(world.n):
            if uav in world.links.down:
                continue
            if self.queue_report is None:  # the truth: its packets and their airtime
                packets = world.queue_packets(uav)
                work_us = min(round(world.work_s(uav) * 1e6), 0xFFFFFFFF)
            else:  # a liar's packets, airtime not given
                packets, work_us = self.queue_report(uav, now_s), 0
            packets = min(max(0, int(packets)), 0xFFFF)
            self._send(uav, QueueReport(self.ids[uav], UAV_COMPID, packets,
                                        world.config.packet_bytes, work_us), "queue")

    def _tick(self, now_s: float) -> None:
        engine = self.engine
        out = engine.tick(now_s)
        self._deliver(out.messages, now_s)
        if out.recompute_due:
            start = self._cpu_clock()
            messages = engine.recompute_now(now_s).messages
            cpu_s = self._cpu_clock() - start
            self.recompute_cpu_s += cpu_s
            if messages:
                self.world.call_at(now_s + cpu_s, lambda t: self._deliver(messages, t))

    def _deliver(self, messages, now_s: float) -> None:
        """Encode the service's messages; each ROUTE_NEXT_HOP crosses the control channel to
        its UAV's table."""
        if not messages:
            return
        for datagram in self.engine.datagrams(messages, now_s):
            address = datagram.address
            if not (isinstance(address, tuple) and address[0] == "uav"):
                continue
            uav = address[1]
            for packet in datagram.packets:
                for event in self._uav_rx.receive(packet, "service"):
                    if isinstance(event, RouteNextHop):
                        self.messages["push"] += 1
                        self.control_messages += 1
                        target = self.index.get(event.target_system)
                        table = self.tables.get(target if target is not None else uav)
                        if table is not None:
                            self.world.control.send(
                                "push", lambda t, table=table, e=event: table.accept(e, t),
                                size_bytes=len(packet))

    # --- views -------------------------------------------------------------------------

    def route(self, source: int, destination: int) -> list[int] | None:
        """The path the pushed tables give from ``source`` (world indices), or None."""
        from .routes import follow_tables

        tables = {self.ids[i]: t for i, t in self.tables.items()}
        chain = follow_tables(tables, self.ids[source], self.ids[destination])
        return [self.index[s] for s in chain.path] if chain.complete else None


def _with_paths(config, paths: int | None):
    """``config`` with ``paths`` next hops per (UAV, destination); None keeps its own."""
    if paths is None:
        return config
    if "paths" in getattr(config, "__dataclass_fields__", {}):
        return replace(config, paths=paths)
    if paths != 1:
        raise ValueError("this ServiceConfig has no paths field (serve --paths): it routes "
                         "over one next hop")
    return config


def _with_learning(config, learning: str, explore: float):
    """``config`` with the learning mode and exploration of this mode, where it has them."""
    fields = getattr(config, "__dataclass_fields__", {})
    changes = {}
    if "learning" in fields:
        changes["learning"] = learning
    elif learning != "model":
        raise ValueError("this ServiceConfig has no learning field: the online mode needs it")
    if "explore" in fields:
        changes["explore"] = explore
    return replace(config, **changes)
