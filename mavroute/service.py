"""The routing service: asyncio orchestration around the sans-IO core (DESIGN "Service behaviour").

Datagrams go to events (:class:`~mavroute.link.codec.Codec`), events go to state and routes
(:class:`~mavroute.router.Router` over a :class:`~mavroute.swarm.Swarm`), and route updates go
back to datagrams. This module only moves bytes and time between them:

- ingestion runs in the endpoint's datagram callback: decode, apply, send ACKs;
- one task runs recomputes, one at a time, each in a worker thread so that ingestion keeps
  draining while the learner works (a recompute at N = 250 takes milliseconds to tens of
  milliseconds);
- one task ticks the router (timeouts, link-change debounce, repeats, refresh), flushes the
  tlog and logs a status line;
- with ``state_dir``, one task saves the state (:mod:`mavroute.state`) after every change that
  a restart must not lose, at most once per ``state_save_interval_s`` (Q-tables at most once
  per ``q_save_interval_s``), in a thread of its own.

The service never dies from a packet: the codec counts what it cannot parse, an exception
while handling one event is logged (rate-limited), counted in ``handler_errors`` and that event
dropped, and the timer and recompute tasks survive a failing step the same way.

Attack notices are never lost: the sender retries until it gets a ROUTE_ATTACK_ACK, and with a
state directory an ACCEPTED or DUPLICATE ack is held until the state that contains the notice
is on disk. The recompute does not wait for the disk; only the ack does.

Use it in-process::

    service = RoutingService(ServiceConfig(listen="udpin:127.0.0.1:0", flows=((1, 5),)))
    await service.start()
    host, port = service.local_address
    ...
    await service.stop()
"""

from __future__ import annotations

import asyncio
import logging
import signal
import time
from collections import Counter
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from .geo import LocalFrame
from .ids import SERVICE_COMPID, SERVICE_SYSID
from .link.codec import Codec
from .link.events import (
    ACCEPTED,
    DUPLICATE,
    MSG_GLOBAL_POSITION_INT,
    MSG_HEARTBEAT,
    MSG_QUEUE_STATUS,
    MSG_ROUTE_ATTACK_NOTICE,
    MSG_ROUTE_FLOW,
    AttackAck,
    AttackNotice,
    FlowRequest,
    Heartbeat,
    PositionReport,
    QueueReport,
    Refused,
)
from .link.tlog import TlogWriter, packet_length
from .link.transport import UdpEndpoint, open_udp
from .logutil import LogLimiter
from .router import (
    DEFAULT_DEBOUNCE_S,
    DEFAULT_MAX_FLOWS,
    DEFAULT_REFRESH_S,
    DEFAULT_REPEAT_INTERVAL_S,
    DEFAULT_REPEATS,
    Flow,
    Outgoing,
    Router,
    RouterConfig,
)
from .state import StateStore
from .swarm import DEFAULT_MAX_SPEED_MPS, DEFAULT_NODE_TIMEOUT_S, DEFAULT_QUEUE_PACKETS, Swarm
from .topology import NetworkParams

logger = logging.getLogger("mavroute.service")

DEFAULT_LISTEN = "udpin:127.0.0.1:14550"
DEFAULT_STATUS_S = 10.0
DEFAULT_TICK_S = 0.02
TLOG_FLUSH_S = 1.0
RECEIVE_BUFFER_BYTES = 4 << 20
"""Asked of the OS for the listening socket, so a burst survives a busy moment."""
STATE_SAVE_INTERVAL_S = 0.02
"""Least time between two state saves (a burst of changes is saved once)."""
Q_SAVE_INTERVAL_S = 1.0
"""Least time between two saves of the Q-tables (the larger part, and only a warm start)."""
STATE_RETRY_S = 1.0
"""Wait after a failed save before the next try."""
MAX_DATAGRAM_BYTES = 1472
"""Largest datagram sent: an Ethernet MTU's UDP payload, so none is fragmented on the way."""
MAX_HELD_ACKS = 4096
"""ACKs waiting for the disk; beyond this the oldest is dropped (its sender retries)."""
_WAKES = (AttackNotice, FlowRequest, Refused)
"""Events after which a recompute may be due at once."""
_MSG_IDS = {Heartbeat: MSG_HEARTBEAT, PositionReport: MSG_GLOBAL_POSITION_INT,
            QueueReport: MSG_QUEUE_STATUS, AttackNotice: MSG_ROUTE_ATTACK_NOTICE,
            FlowRequest: MSG_ROUTE_FLOW}
"""Message id of each event, for error messages."""


@dataclass(frozen=True)
class ServiceConfig:
    """Everything ``mavroute serve`` takes; the fields mirror its flags."""

    listen: str = DEFAULT_LISTEN
    origin: LocalFrame | None = None
    """ENU origin; None takes the first fix."""
    flows: tuple[Flow, ...] = ()
    sysid: int = SERVICE_SYSID
    compid: int = SERVICE_COMPID
    o_min_m: float = NetworkParams().o_min_m
    o_max_m: float = NetworkParams().o_max_m
    default_queue: float = DEFAULT_QUEUE_PACKETS
    node_timeout_s: float = DEFAULT_NODE_TIMEOUT_S
    signing_key: bytes | None = None
    """32-byte MAVLink 2 key; with it, notices and flow changes must be signed."""
    accept_unsigned_telemetry: bool = True
    """With a key, still accept unsigned HEARTBEAT, GLOBAL_POSITION_INT and QUEUE_STATUS
    (``--require-signed-telemetry`` sets False). Signed telemetry is always verified."""
    max_speed_mps: float | None = DEFAULT_MAX_SPEED_MPS
    """Fixes implying a faster jump are dropped (``too_fast``); None turns the check off."""
    max_flows: int = DEFAULT_MAX_FLOWS
    tlog_path: str | Path | None = None
    state_dir: str | Path | None = None
    state_save_interval_s: float = STATE_SAVE_INTERVAL_S
    q_save_interval_s: float = Q_SAVE_INTERVAL_S
    debounce_s: float = DEFAULT_DEBOUNCE_S
    refresh_s: float = DEFAULT_REFRESH_S
    repeats: int = DEFAULT_REPEATS
    """Re-sends of each new ROUTE_NEXT_HOP, ``repeat_interval_s`` apart (loss heals fast)."""
    repeat_interval_s: float = DEFAULT_REPEAT_INTERVAL_S
    status_s: float = DEFAULT_STATUS_S
    """Period of the status log line; 0 turns it off."""
    algorithm: str = "sarsa-lambda"
    episodes: int | None = None
    seed: int = 0
    tick_s: float = DEFAULT_TICK_S
    """Timer resolution: timeouts, debounce and refresh fire within this of their time."""
    learn_in_thread: bool = True
    """Run recomputes in a worker thread (False: on the event loop, for debugging)."""
    receive_buffer_bytes: int = RECEIVE_BUFFER_BYTES

    def router_config(self) -> RouterConfig:
        return RouterConfig(sysid=self.sysid, compid=self.compid, algorithm=self.algorithm,
                            episodes=self.episodes, seed=self.seed, debounce_s=self.debounce_s,
                            refresh_s=self.refresh_s, repeats=self.repeats,
                            repeat_interval_s=self.repeat_interval_s, max_flows=self.max_flows,
                            signing_required=self.signing_key is not None)

    def network_params(self) -> NetworkParams:
        return NetworkParams(o_min_m=self.o_min_m, o_max_m=self.o_max_m)


def build_core(config: ServiceConfig, clock: Callable[[], float] = time.time,
               state: dict | None = None) -> tuple[Codec, Router]:
    """The sans-IO part of the service, shared with :mod:`mavroute.replay`.

    ``state`` is what :meth:`mavroute.state.StateStore.load` returned. Its flows come first,
    in their saved order, then the flows of ``config`` that are new. Raises ValueError for a
    malformed state.
    """
    codec = Codec(config.sysid, config.compid, signing_key=config.signing_key,
                  accept_unsigned_telemetry=config.accept_unsigned_telemetry, clock=clock)
    swarm = Swarm(config.network_params(), origin=config.origin,
                  default_queue_packets=config.default_queue,
                  node_timeout_s=config.node_timeout_s, own_sysid=config.sysid,
                  max_speed_mps=config.max_speed_mps)
    router = Router(swarm, config.router_config())
    if state is not None:
        codec.restore_signing_state(state.get("signing", {}))
        router.restore({**state.get("router", {}), "q": state.get("q", {})})
    for source, destination in config.flows:
        try:
            router.add_flow(source, destination)
        except ValueError as exc:
            if state is None:
                raise
            logger.warning("--flow %d:%d not added: %s", source, destination, exc)
    return codec, router


class RoutingService:
    """The MAVLink routing service on one UDP port.

    Parameters
    ----------
    config : ServiceConfig
    clock : callable
        UNIX time in seconds (default :func:`time.time`). It stamps the tlog and
        ROUTE_NEXT_HOP.time_usec and drives every timer, as log time drives a replay.

    Attributes
    ----------
    codec : Codec
        ``codec.drops`` counts dropped frames by reason, ``codec.decoded`` accepted messages.
    router : Router
        ``router.flows``, ``router.route_version``, ``router.table(dest)``,
        ``router.reports`` (the recompute log lines) and ``router.counters``.
    counters : collections.Counter
        Service counters: ``datagrams_in``, ``messages_out``, ``send_failed``,
        ``encode_failed``, ``handler_errors`` (events dropped by an internal error),
        ``recompute_failed``, ``timer_errors``, ``tlog_unrecorded``, and with a state
        directory ``state_saves``, ``state_save_failed``, ``state_set_aside`` (corrupt files
        renamed at start) and ``acks_dropped`` (held ACKs dropped when too many waited).
    sent : list of Outgoing or None
        When ``record_sent=True``, every message sent, in order (tests and demos).
    """

    def __init__(self, config: ServiceConfig = ServiceConfig(),
                 clock: Callable[[], float] = time.time, record_sent: bool = False):
        self.config = config
        self.clock = clock
        self.codec, self.router = build_core(config, clock)
        self.counters: Counter[str] = Counter()
        self.sent: list[Outgoing] | None = [] if record_sent else None
        self._endpoint: UdpEndpoint | None = None
        self._tlog: TlogWriter | None = None
        self._tasks: list[asyncio.Task] = []
        self._wake = asyncio.Event()
        self._executor: ThreadPoolExecutor | None = None
        self._stopped = asyncio.Event()
        self._started = False
        self._errors = LogLimiter(logger)
        self._store: StateStore | None = None
        self._state_wake = asyncio.Event()
        self._state_executor: ThreadPoolExecutor | None = None
        self._durable_version = -1  # router.state_version on disk; -1: nothing saved yet
        self._q_saved_version = -1  # router.route_version whose Q-tables are on disk
        self._next_q_save_s = -float("inf")
        self._held: list[tuple[int, Outgoing]] = []  # (state_version, ACK) waiting for disk

    # --- lifecycle -------------------------------------------------------------------------

    async def start(self) -> None:
        """Open the socket (and the tlog), start the timer and recompute tasks."""
        if self._started:
            raise RuntimeError("RoutingService.start() called twice")
        self._started = True
        cfg = self.config
        try:
            if cfg.state_dir is not None:
                self._store = StateStore(cfg.state_dir)  # OSError when another service has it
                self._restore()
            if cfg.tlog_path is not None:
                self._tlog = TlogWriter(cfg.tlog_path, autoflush=False)
            self._endpoint = await open_udp(cfg.listen, self._on_datagram,
                                            receive_buffer_bytes=cfg.receive_buffer_bytes)
        except BaseException:
            self._close_files()
            raise
        if cfg.learn_in_thread:
            self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="mavroute-learn")
        if self._store is not None:
            self._state_executor = ThreadPoolExecutor(max_workers=1,
                                                      thread_name_prefix="mavroute-state")
        self._tasks = [asyncio.create_task(self._recompute_loop(), name="mavroute-recompute"),
                       asyncio.create_task(self._timer_loop(), name="mavroute-timer")]
        if self._store is not None:
            self._tasks.append(asyncio.create_task(self._state_loop(), name="mavroute-state"))
            self._state_wake.set()  # the first save: flows given on the command line
        host, port = self.local_address[:2]
        bound = f"udpin:{host}:{port}"
        asked = "" if bound == cfg.listen else f" (--listen {cfg.listen})"
        signing = "off"
        if cfg.signing_key:
            signing = "required for notices and flows, " + (
                "unsigned telemetry accepted" if cfg.accept_unsigned_telemetry
                else "required for telemetry too")
        logger.info("listening on %s%s, sysid %d compid %d, %d flow(s), O_min %g m, "
                    "O_max %g m, signing %s", bound, asked, cfg.sysid, cfg.compid,
                    len(self.router.flows), cfg.o_min_m, cfg.o_max_m, signing)
        self._wake.set()  # flows given on the command line (or restored) are due at once

    def _restore(self) -> None:
        """Load the state directory into a new core; a malformed state is set aside."""
        store, cfg = self._store, self.config
        state = store.load()  # None when absent or set aside (reported there)
        restored = False
        if state is not None:
            try:
                self.codec, self.router = build_core(cfg, self.clock, state)
                restored = True
            except ValueError as exc:
                store.set_aside(store.path, f"{store.path}: {exc}")
                self.codec, self.router = build_core(cfg, self.clock)  # start clean
        self.counters["state_set_aside"] = len(store.set_aside_paths)
        if restored:
            router = self.router
            logger.info("state restored from %s: %d flow(s), attacked %s, Q-tables for %d "
                        "destination(s), route v%d", store.directory, len(router.flows),
                        sorted(router.swarm.attacked), len(router.q_destinations()),
                        router.route_version)

    async def stop(self) -> None:
        """Stop the tasks, save the state, close the socket, flush and close the tlog.

        Safe to call twice.
        """
        tasks, self._tasks = self._tasks, []
        for task in tasks:
            task.cancel()
        for task in tasks:
            try:
                await task
            except asyncio.CancelledError:
                pass
            except Exception:  # noqa: BLE001 - already logged by the task; stop regardless
                logger.exception("task %s failed", task.get_name())
        if self._store is not None and self._state_executor is not None:
            await self._save_state(final=True)
            self._state_executor.shutdown(wait=True)
            self._state_executor = None
        if self._endpoint is not None:
            self._endpoint.close()
        if self._executor is not None:
            self._executor.shutdown(wait=True, cancel_futures=True)
            self._executor = None
        self._close_files()
        self._stopped.set()

    async def wait_stopped(self) -> None:
        """Return once :meth:`stop` has finished."""
        await self._stopped.wait()

    @property
    def local_address(self) -> tuple:
        """The bound (host, port); with port 0 in ``--listen``, the port the OS chose."""
        if self._endpoint is None:
            raise RuntimeError("the service is not started")
        return self._endpoint.local_address

    @property
    def endpoint(self) -> UdpEndpoint | None:
        """The UDP endpoint (traffic and send-error counters), once started."""
        return self._endpoint

    async def wait_for(self, predicate: Callable[[], bool], timeout_s: float,
                       poll_s: float = 0.005) -> bool:
        """Wait until ``predicate()`` is true; False when ``timeout_s`` passes first."""
        deadline = time.monotonic() + timeout_s
        while not predicate():
            if time.monotonic() >= deadline:
                return False
            await asyncio.sleep(poll_s)
        return True

    def drops(self) -> Counter:
        """Everything dropped, by reason: the codec's frames and the swarm's events."""
        return self.codec.drops + self.router.swarm.drops

    def status_line(self) -> str:
        """One line: UAVs, flows, route version, traffic, notices by result, refused flows,
        drops by reason, duplicate-address reports, internal errors and state saves."""
        now = self.clock()
        swarm, router = self.router.swarm, self.router
        live = swarm.live_sysids(now)
        drops = ", ".join(f"{k} {v}" for k, v in sorted(self.drops().items()) if v) or "none"
        c, own = router.counters, self.counters
        conflicts = ", ".join(f"{s} from {a}" for s, a in sorted(swarm.address_conflicts.items()))
        line = (f"status: {len(live)} uavs live, {len(swarm.attacked)} attacked, "
                f"{len(router.flows)} flows, route v{router.route_version}, "
                f"{c['recomputes']} recomputes | rx {own['datagrams_in']} datagrams, "
                f"tx {own['messages_out']} messages | notices accepted "
                f"{c['notices_accepted']} duplicate {c['notices_duplicate']} rejected "
                f"{c['notices_rejected']} unknown {c['notices_unknown']} replayed "
                f"{c['notices_replayed']} | flows refused "
                f"{c['flows_refused']} | drops: {drops} | duplicate addresses: "
                f"{conflicts or 'none'} | errors {own['handler_errors']}")
        if self._store is not None:
            line += (f" | state saves {own['state_saves']} failed {own['state_save_failed']}"
                     f" set aside {own['state_set_aside']}")
        return line

    # --- ingestion (runs in the datagram callback) ----------------------------------------

    def _on_datagram(self, data: bytes, addr) -> None:
        now = self.clock()
        self.counters["datagrams_in"] += 1
        if self._tlog is not None:
            self._record(data, now)
        events = self.codec.receive(data, addr)
        if not events:
            return
        router = self.router
        version = router.state_version
        wake = False
        for event in events:
            try:
                out = router.receive(event, addr, now)
            except Exception:  # noqa: BLE001 - one bad event must not stop the service
                self._event_failed(event, addr, now)
                continue
            if out:
                self._send_acks(out, now)
            if type(event) in _WAKES:
                wake = True
        if wake:
            self._wake.set()
        if router.state_version != version and self._store is not None:
            self._state_wake.set()

    def _event_failed(self, event, addr, now: float) -> None:
        """Count and log (rate-limited, with the traceback) an event whose handler raised."""
        self.counters["handler_errors"] += 1
        msgid = getattr(event, "msgid", None) or _MSG_IDS.get(type(event), "?")
        self._errors.log(logging.ERROR, ("event", type(event)), now,
                         "internal error handling %s (msgid %s) from sysid %s at %s: dropped "
                         "(%d so far)", type(event).__name__, msgid, getattr(event, "sysid", "?"),
                         addr, self.counters["handler_errors"], exc_info=True)

    def _send_acks(self, out: list[Outgoing], now: float) -> None:
        """Send the router's replies; with a state directory, an ACK saying a notice is
        applied (ACCEPTED, DUPLICATE) waits until the state holding it is on disk."""
        version = self.router.state_version
        if self._store is None or version == self._durable_version:
            self._send(out, now)
            return
        for item in out:
            event = item.event
            if isinstance(event, AttackAck) and event.result in (ACCEPTED, DUPLICATE):
                self._held.append((version, item))
                if len(self._held) > MAX_HELD_ACKS:
                    del self._held[0]
                    self.counters["acks_dropped"] += 1
            else:
                self._send([item], now)

    def _release_acks(self, durable_version: int) -> None:
        """Send the held ACKs whose state is on disk."""
        ready = [item for version, item in self._held if version <= durable_version]
        if ready:
            self._held = [(v, item) for v, item in self._held if v > durable_version]
            self._send(ready, self.clock())

    def _send(self, out: Iterable[Outgoing], now: float) -> None:
        """Encode each message; send the packets for one address joined in datagrams of at
        most :data:`MAX_DATAGRAM_BYTES`.

        One datagram is never reordered against itself, so a UAV that checks signatures
        accepts every packet of it (two datagrams swapped on the way would make it refuse
        the older one as a replay), and a burst costs one send per UAV.
        """
        by_address: dict = {}
        for item in out:
            try:
                data = self.codec.encode(item.event)
            except (ValueError, TypeError) as exc:
                self.counters["encode_failed"] += 1
                logger.error("cannot encode %r: %s", item.event, exc)
                continue
            if self._tlog is not None:
                self._tlog.write(data, int(now * 1e6))
            by_address.setdefault(item.address, []).append(data)
            if self.sent is not None:
                self.sent.append(item)
        for address, packets in by_address.items():
            datagram: list[bytes] = []
            size = 0
            for packet in packets:
                if datagram and size + len(packet) > MAX_DATAGRAM_BYTES:
                    self._send_datagram(datagram, address)
                    datagram, size = [], 0
                datagram.append(packet)
                size += len(packet)
            self._send_datagram(datagram, address)

    def _send_datagram(self, packets: list[bytes], address) -> None:
        """One datagram of ``packets``; counts each packet sent or failed."""
        endpoint = self._endpoint
        if endpoint is not None and endpoint.send(b"".join(packets), address):
            self.counters["messages_out"] += len(packets)
        else:
            self.counters["send_failed"] += len(packets)

    def _record(self, data: bytes, now: float) -> None:
        """Write each whole MAVLink packet of a received datagram to the tlog."""
        stamp = int(now * 1e6)
        i, n = 0, len(data)
        while i < n:
            length = packet_length(data, i)
            if length == 0 or i + length > n:
                self.counters["tlog_unrecorded"] += 1  # not a packet: a tlog cannot hold it
                return
            self._tlog.write(data[i:i + length], stamp)
            i += length

    # --- tasks -----------------------------------------------------------------------------

    async def _recompute_loop(self) -> None:
        """Run every due recompute, one at a time; wake on notices, flows and ticks."""
        loop = asyncio.get_running_loop()
        while True:
            await self._wake.wait()
            self._wake.clear()
            while (job := self.router.start_recompute(self.clock())) is not None:
                try:
                    if self._executor is not None:
                        result = await loop.run_in_executor(self._executor, job.run)
                    else:
                        result = job.run()
                except asyncio.CancelledError:
                    self.router.abandon(job)
                    raise
                except Exception:  # noqa: BLE001 - keep serving; the flows stay due
                    self.router.abandon(job)
                    self.counters["recompute_failed"] += 1
                    logger.exception("recompute (%s) failed", job.reason)
                    await asyncio.sleep(self.config.debounce_s)
                    continue
                now = self.clock()
                try:
                    out = self.router.finish_recompute(result, now)
                except Exception:  # noqa: BLE001 - a bug installing routes must not stop us
                    self.router.abandon(job)
                    self.counters["recompute_failed"] += 1
                    logger.exception("installing recompute (%s) failed", job.reason)
                    await asyncio.sleep(self.config.debounce_s)
                    continue
                self._send(out, now)
                if self._store is not None:
                    self._state_wake.set()

    async def _timer_loop(self) -> None:
        """Tick the router, flush the tlog and log the status line, every ``tick_s``."""
        cfg = self.config
        next_flush = self.clock()
        next_status = next_flush + cfg.status_s
        while True:
            await asyncio.sleep(cfg.tick_s)
            now = self.clock()
            try:
                out = self.router.tick(now)
                if out:
                    self._send(out, now)
                if self.router.due(now):
                    self._wake.set()
                if self._store is not None and self._state_due(now):
                    self._state_wake.set()
                if self._tlog is not None and now >= next_flush:
                    self._tlog.flush()
                    next_flush = now + TLOG_FLUSH_S
                if cfg.status_s > 0 and now >= next_status:
                    next_status = now + cfg.status_s
                    logger.info("%s", self.status_line())
            except Exception:  # noqa: BLE001 - the timer must keep ticking
                self.counters["timer_errors"] += 1
                self._errors.log(logging.ERROR, "timer", now, "timer step failed",
                                 exc_info=True)

    # --- state (with --state-dir) ----------------------------------------------------------

    def _state_due(self, now: float) -> bool:
        """True when something is not on disk yet: a change, or Q-tables past their interval."""
        router = self.router
        return router.state_version != self._durable_version or (
            router.route_version != self._q_saved_version and now >= self._next_q_save_s)

    async def _state_loop(self) -> None:
        """Save the state whenever it changed, at most once per ``state_save_interval_s``."""
        while True:
            await self._state_wake.wait()
            self._state_wake.clear()
            saved = await self._save_state()
            await asyncio.sleep(self.config.state_save_interval_s if saved else STATE_RETRY_S)

    async def _save_state(self, final: bool = False) -> bool:
        """Write the state in the state thread, then send the ACKs it makes durable.

        The snapshot is taken here, on the event loop, so it is consistent. Returns False
        when the disk refused (logged and counted; the held ACKs are sent anyway, since
        the notice is applied and holding them would only make their senders retry).
        """
        router, now = self.router, self.clock()
        version, route_version = router.state_version, router.route_version
        with_q = route_version != self._q_saved_version and (final or now >= self._next_q_save_s)
        if version == self._durable_version and not with_q:
            return True
        snapshot = router.snapshot(q=with_q)
        q = snapshot.pop("q", None)
        state = {"router": snapshot, "signing": self.codec.signing_state()}
        loop = asyncio.get_running_loop()
        try:
            await loop.run_in_executor(self._state_executor, self._store.save, state, q)
        except Exception as exc:  # noqa: BLE001 - a full disk must not stop routing
            self.counters["state_save_failed"] += 1
            self._errors.log(logging.ERROR, "state save", now, "cannot save the state in %s: "
                             "%s", self._store.directory, exc)
            self._release_acks(version)
            return False
        self.counters["state_saves"] += 1
        self._durable_version = version
        if with_q:
            self._q_saved_version = route_version
            self._next_q_save_s = now + self.config.q_save_interval_s
        self._release_acks(version)
        return True

    def _close_files(self) -> None:
        if self._tlog is not None:
            self._tlog.close()
            self._tlog = None
        if self._store is not None:
            self._store.close()  # releases the directory's lock


async def serve(config: ServiceConfig, stop: asyncio.Event | None = None) -> RoutingService:
    """Run the service until ``stop`` is set (or the task is cancelled), then stop cleanly."""
    service = RoutingService(config)
    await service.start()
    try:
        if stop is None:
            stop = asyncio.Event()
        await stop.wait()
    finally:
        await service.stop()
        logger.info("stopped: %s", service.status_line())
    return service


def run_service(config: ServiceConfig) -> int:
    """``mavroute serve``: run until SIGINT or SIGTERM, then stop cleanly; returns 0.

    Raises OSError (naming the endpoint) when the socket cannot be opened.
    """
    async def main() -> None:
        loop = asyncio.get_running_loop()
        stop = asyncio.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        await serve(config, stop)

    asyncio.run(main())
    return 0
