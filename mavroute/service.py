"""The routing service: asyncio orchestration around the sans-IO core (DESIGN "Service behaviour").

Datagrams go to events (:class:`~mavroute.link.codec.Codec`), events go to state and routes
(:class:`~mavroute.router.Router` over a :class:`~mavroute.swarm.Swarm`), and route updates go
back to datagrams. This module only moves bytes and time between them:

- ingestion runs in the endpoint's datagram callback: decode, apply, send ACKs;
- one task runs recomputes, one at a time, each in a worker thread so that ingestion keeps
  draining while the learner works (a recompute at N = 250 takes milliseconds to tens of
  milliseconds);
- one task ticks the router (timeouts, link-change debounce, refresh), flushes the tlog and
  logs a status line.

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
import socket
import time
from collections import Counter
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from .geo import LocalFrame
from .link.codec import Codec
from .link.events import AttackNotice, FlowRequest, Refused
from .link.tlog import TlogWriter, packet_length
from .link.transport import UdpEndpoint, open_udp
from .router import DEFAULT_DEBOUNCE_S, DEFAULT_REFRESH_S, Flow, Outgoing, Router, RouterConfig
from .swarm import DEFAULT_NODE_TIMEOUT_S, DEFAULT_QUEUE_PACKETS, Swarm
from .topology import NetworkParams

logger = logging.getLogger("mavroute.service")

DEFAULT_LISTEN = "udpin:127.0.0.1:14550"
DEFAULT_STATUS_S = 10.0
DEFAULT_TICK_S = 0.02
TLOG_FLUSH_S = 1.0
RECEIVE_BUFFER_BYTES = 4 << 20
"""Asked of the OS for the listening socket, so a burst survives a busy moment."""
_WAKES = (AttackNotice, FlowRequest, Refused)
"""Events after which a recompute may be due at once."""


@dataclass(frozen=True)
class ServiceConfig:
    """Everything ``mavroute serve`` takes; the fields mirror its flags."""

    listen: str = DEFAULT_LISTEN
    origin: LocalFrame | None = None
    """ENU origin; None takes the first fix."""
    flows: tuple[Flow, ...] = ()
    sysid: int = 245
    compid: int = 191
    o_min_m: float = NetworkParams().o_min_m
    o_max_m: float = NetworkParams().o_max_m
    default_queue: float = DEFAULT_QUEUE_PACKETS
    node_timeout_s: float = DEFAULT_NODE_TIMEOUT_S
    signing_key: bytes | None = None
    """32-byte MAVLink 2 key; with it, notices and flow changes must be signed."""
    tlog_path: str | Path | None = None
    state_dir: str | Path | None = None
    debounce_s: float = DEFAULT_DEBOUNCE_S
    refresh_s: float = DEFAULT_REFRESH_S
    status_s: float = DEFAULT_STATUS_S
    """Period of the status log line; 0 turns it off."""
    algorithm: str = "sarsa-lambda"
    episodes: int | None = None
    seed: int = 0
    tick_s: float = DEFAULT_TICK_S
    """Timer resolution: timeouts, debounce and refresh fire within this of their time."""
    learn_in_thread: bool = True
    """Run recomputes in a worker thread (False: on the event loop, for debugging)."""

    def router_config(self) -> RouterConfig:
        return RouterConfig(sysid=self.sysid, compid=self.compid, algorithm=self.algorithm,
                            episodes=self.episodes, seed=self.seed, debounce_s=self.debounce_s,
                            refresh_s=self.refresh_s, signing_required=self.signing_key is not None)

    def network_params(self) -> NetworkParams:
        return NetworkParams(o_min_m=self.o_min_m, o_max_m=self.o_max_m)


def build_core(config: ServiceConfig, clock: Callable[[], float] = time.time
               ) -> tuple[Codec, Router]:
    """The sans-IO part of the service, shared with :mod:`mavroute.replay`."""
    codec = Codec(config.sysid, config.compid, signing_key=config.signing_key, clock=clock)
    swarm = Swarm(config.network_params(), origin=config.origin,
                  default_queue_packets=config.default_queue,
                  node_timeout_s=config.node_timeout_s, own_sysid=config.sysid)
    return codec, Router(swarm, config.router_config(), flows=config.flows)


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
        ``encode_failed``, ``recompute_failed``, ``tlog_unrecorded``.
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

    # --- lifecycle -------------------------------------------------------------------------

    async def start(self) -> None:
        """Open the socket (and the tlog), start the timer and recompute tasks."""
        if self._started:
            raise RuntimeError("RoutingService.start() called twice")
        self._started = True
        cfg = self.config
        if cfg.state_dir is not None:
            Path(cfg.state_dir).mkdir(parents=True, exist_ok=True)
            logger.warning("--state-dir %s: persistence is not implemented yet; the state "
                           "(attacked set, flows, Q-values) is not saved", cfg.state_dir)
        if cfg.tlog_path is not None:
            self._tlog = TlogWriter(cfg.tlog_path, autoflush=False)
        if cfg.learn_in_thread:
            self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="mavroute-learn")
        try:
            self._endpoint = await open_udp(cfg.listen, self._on_datagram)
        except BaseException:
            self._close_files()
            raise
        _grow_receive_buffer(self._endpoint)
        self._tasks = [asyncio.create_task(self._recompute_loop(), name="mavroute-recompute"),
                       asyncio.create_task(self._timer_loop(), name="mavroute-timer")]
        host, port = self.local_address[:2]
        bound = f"udpin:{host}:{port}"
        asked = "" if bound == cfg.listen else f" (--listen {cfg.listen})"
        logger.info("listening on %s%s, sysid %d compid %d, %d flow(s), O_min %g m, "
                    "O_max %g m, signing %s", bound, asked, cfg.sysid, cfg.compid,
                    len(cfg.flows), cfg.o_min_m, cfg.o_max_m,
                    "required" if cfg.signing_key else "off")
        self._wake.set()  # flows given on the command line are due at once

    async def stop(self) -> None:
        """Stop the tasks, close the socket, flush and close the tlog. Safe to call twice."""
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

    def status_line(self) -> str:
        """One line: UAVs, flows, route version, traffic and the codec's drops by reason."""
        now = self.clock()
        swarm, router = self.router.swarm, self.router
        live = swarm.live_sysids(now)
        drops = ", ".join(f"{k} {v}" for k, v in sorted(self.codec.drops.items())) or "none"
        c = router.counters
        return (f"status: {len(live)} uavs live, {len(swarm.attacked)} attacked, "
                f"{len(router.flows)} flows, route v{router.route_version}, "
                f"{c['recomputes']} recomputes | rx {self.counters['datagrams_in']} datagrams, "
                f"tx {self.counters['messages_out']} messages | notices accepted "
                f"{c['notices_accepted']} duplicate {c['notices_duplicate']} rejected "
                f"{c['notices_rejected']} unknown {c['notices_unknown']} | drops: {drops}")

    # --- ingestion (runs in the datagram callback) ----------------------------------------

    def _on_datagram(self, data: bytes, addr) -> None:
        now = self.clock()
        self.counters["datagrams_in"] += 1
        if self._tlog is not None:
            self._record(data, now)
        events = self.codec.receive(data, addr)
        if not events:
            return
        receive = self.router.receive
        wake = False
        for event in events:
            out = receive(event, addr, now)
            if out:
                self._send(out, now)
            if type(event) in _WAKES:
                wake = True
        if wake:
            self._wake.set()

    def _send(self, out: Iterable[Outgoing], now: float) -> None:
        endpoint = self._endpoint
        for item in out:
            try:
                data = self.codec.encode(item.event)
            except (ValueError, TypeError) as exc:
                self.counters["encode_failed"] += 1
                logger.error("cannot encode %r: %s", item.event, exc)
                continue
            if self._tlog is not None:
                self._tlog.write(data, int(now * 1e6))
            if endpoint is not None and endpoint.send(data, item.address):
                self.counters["messages_out"] += 1
            else:
                self.counters["send_failed"] += 1
            if self.sent is not None:
                self.sent.append(item)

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
                self._send(self.router.finish_recompute(result, now), now)

    async def _timer_loop(self) -> None:
        """Tick the router, flush the tlog and log the status line, every ``tick_s``."""
        cfg = self.config
        next_flush = self.clock()
        next_status = next_flush + cfg.status_s
        while True:
            await asyncio.sleep(cfg.tick_s)
            now = self.clock()
            out = self.router.tick(now)
            if out:
                self._send(out, now)
            if self.router.due(now):
                self._wake.set()
            if self._tlog is not None and now >= next_flush:
                self._tlog.flush()
                next_flush = now + TLOG_FLUSH_S
            if cfg.status_s > 0 and now >= next_status:
                logger.info("%s", self.status_line())
                next_status = now + cfg.status_s

    def _close_files(self) -> None:
        if self._tlog is not None:
            self._tlog.close()
            self._tlog = None


def _grow_receive_buffer(endpoint: UdpEndpoint) -> None:
    """Ask for a larger socket receive buffer (the OS may grant less; that is fine)."""
    transport = getattr(endpoint, "_transport", None)
    sock = transport.get_extra_info("socket") if transport is not None else None
    if sock is None:
        return
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
    except OSError as exc:
        logger.debug("SO_RCVBUF %d refused: %s", RECEIVE_BUFFER_BYTES, exc)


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
