"""The routing service: asyncio orchestration around the sans-IO core.

The sans-IO :class:`~mavroute.control.engine.Engine` turns datagrams into events, state, routes
and datagrams to send (the replay drives the same engine). This module only moves bytes and
time between it and the world:

- ingestion runs in the endpoint's datagram callback: the engine decodes and applies, the ACKs
  go out, and the engine's outbox says whether to wake the recompute task or the timer;
- one task runs recomputes, one at a time, each in a worker thread (the delay matrix, the
  learner and the optimality gap of the log line, the gap after the new routes are sent) so
  that ingestion keeps draining while the learner works. A job of a few flows (an attack
  usually cuts one or two) with the built-in learner first runs on the event loop within
  :data:`INLINE_BUDGET_S` of CPU time, which spares the two thread hand-offs on the way to
  the recovered routes; one that needs more is abandoned there and run in the worker thread
  (ingestion waits at most the budget and one episode), and one whose fixes moved since the
  last job (a flying swarm) goes there at once, since building the geometry and the delay
  matrix takes most of the budget;
- one task sleeps until the engine's next deadline (timeouts, link check, debounce, repeats,
  refresh), the tlog flush or the status line, or until ingestion brings a deadline forward;
- with ``state_dir``, one task saves the state (:mod:`mavroute.state`) after every change that
  a restart must not lose, at most once per ``state_save_interval_s``, in a thread of its
  own; the Q-tables that changed follow at most once per ``q_save_interval_s`` and at most
  :data:`Q_SAVE_BYTES_PER_S` on average (:mod:`mavroute.control.saving` decides).

The service never dies from a packet: the codec counts what it cannot parse, an exception
while handling one event is logged (rate-limited), counted in ``handler_errors`` and that event
dropped, and the timer and recompute tasks survive a failing step the same way. A task that
dies all the same is logged at once and restarted; one that keeps dying stops the service
with an error (:attr:`RoutingService.failed`, exit status 1), never silently.

Clocks: every interval, timeout, rate and deadline runs on a monotonic clock; the wall clock
only stamps (tlog records, ROUTE_NEXT_HOP.time_usec, signing), so a stepped wall clock moves
no timer. A refused tlog write stops recording, never routing.

Attack notices are never lost: the sender retries until it gets a ROUTE_ATTACK_ACK, and with a
state directory an ACCEPTED or DUPLICATE ack is held until the state.json that contains the
notice is on disk (never the Q-tables: those are written apart, best-effort). A save the disk
refuses releases nothing: it is tried again, and the sender's retries are answered once it
succeeds. The recompute does not wait for the disk; only the ack does. The engine holds them
(:mod:`mavroute.control.durable`); the service tells it when a state is on disk.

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
import math
import signal
import time
from collections import Counter
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor

from .control.engine import (
    DEFAULT_LISTEN,
    DEFAULT_STATUS_S,
    DEFAULT_TICK_S,
    MAX_DATAGRAM_BYTES,
    Q_SAVE_INTERVAL_S,
    RECEIVE_BUFFER_BYTES,
    STATE_SAVE_INTERVAL_S,
    Engine,
    Outbox,
    ServiceConfig,
)
from .control.outgoing import Outgoing
from .control.placement import (  # noqa: F401 - re-exported
    INLINE,
    INLINE_BUDGET_S,
    INLINE_MAX_FLOWS,
    NEW_GEOMETRY,
    WORKER,
    job_placement,
)
from .control.recompute import OverBudget, RecomputeJob
from .control.saving import Q_SAVE_BYTES_PER_S, SavePolicy  # noqa: F401 - re-exported
from .control.view import status_line
from .http import HttpServer
from .link.tlog import TlogWriter
from .link.wire import split_frames
from .link.transport import UdpEndpoint, open_udp
from .logutil import LogLimiter
from .state import StateStore
from .text import plural

__all__ = ["DEFAULT_LISTEN", "DEFAULT_STATUS_S", "DEFAULT_TICK_S", "MAX_DATAGRAM_BYTES",
           "Q_SAVE_INTERVAL_S", "RECEIVE_BUFFER_BYTES", "STATE_SAVE_INTERVAL_S",
           "RoutingService", "ServiceConfig", "run_service", "serve"]

logger = logging.getLogger("mavroute.service")

TLOG_FLUSH_S = 1.0
STATE_RETRY_S = 1.0
"""Wait after a failed save before the next try."""
MAX_TASK_RESTARTS = 5
TASK_RESTART_WINDOW_S = 60.0
"""A task that dies is restarted at once, at most MAX_TASK_RESTARTS times in this window;
once more and the service stops with an error (``mavroute serve`` exits 1)."""


class AnchoredClock:
    """Monotonic seconds that read as UNIX seconds: the wall clock at construction plus the
    monotonic time since. A step of the wall clock later moves nothing.

    >>> clock = AnchoredClock(lambda: 5.0, lambda: 1_700_000_000.0)
    >>> clock()
    1700000000.0
    """

    def __init__(self, monotonic: Callable[[], float], wall: Callable[[], float]):
        self._monotonic = monotonic
        self._offset_s = wall() - monotonic()

    def __call__(self) -> float:
        return self._monotonic() + self._offset_s


async def wait_event(event: asyncio.Event, timeout_s: float | None) -> bool:
    """Wait until ``event`` is set or ``timeout_s`` passed (None: no limit); True if set.

    Not ``asyncio.wait_for``: on Python 3.11 it swallows a cancellation that arrives as the
    event is set, and a task that loops on it then never stops.
    """
    try:
        async with asyncio.timeout(timeout_s):
            await event.wait()
    except TimeoutError:
        return False
    return True


class RoutingService:
    """The MAVLink routing service on one UDP port.

    Parameters
    ----------
    config : ServiceConfig
    clock : callable, optional
        One clock for both roles below (tests that step time by hand); None takes
        ``monotonic`` and ``wall``.
    monotonic : callable
        Seconds that never go back (default :func:`time.monotonic`): every interval,
        timeout, rate and deadline of the service runs on it (:attr:`clock`).
    wall : callable
        UNIX seconds (default :func:`time.time`), for timestamps only: the tlog records,
        ROUTE_NEXT_HOP.time_usec and the codec's signing clock. A step of the wall clock
        (NTP, an operator, a bad RTC) moves no timer.
    record_sent : bool
        Keep every message sent in :attr:`sent` (tests and demos).
    learn : callable, optional
        The learner (default :func:`mavroute.rl.learn_route`; see
        :class:`~mavroute.control.router.Router`).

    Attributes
    ----------
    engine : Engine
        The sans-IO core, driven through its public verbs only (:attr:`router` is a handle
        for tests).
    counters : collections.Counter
        ``datagrams_in``, ``messages_out``, ``send_failed``, ``encode_failed``,
        ``handler_errors`` (events dropped by an internal error), ``recompute_failed``,
        ``recomputes_inline`` (small recomputes done on the event loop),
        ``recomputes_over_budget`` (small ones moved to the worker thread),
        ``recomputes_new_geometry`` (small ones run in the worker thread at once because the
        fixes moved since the last job: they build the geometry),
        ``timer_errors``, ``tlog_unrecorded``, ``tlog_failed`` (a tlog write refused: recording
        stopped), and with a state directory ``state_saves``,
        ``state_save_failed`` (state.json refused: the ACKs it holds wait), ``q_saves``,
        ``q_save_failed``, ``state_set_aside`` (corrupt files renamed at start) and
        ``acks_dropped`` (held ACKs dropped when too many waited).
    sent : list of Outgoing or None
        When ``record_sent=True``, every message sent, in order (tests and demos).
    clock : callable
        The engine's time: monotonic seconds, anchored to the wall clock at construction
        (so they read as UNIX seconds until the wall clock is stepped).
    wall : callable
        The wall clock.
    """

    def __init__(self, config: ServiceConfig = ServiceConfig(),
                 clock: Callable[[], float] | None = None, record_sent: bool = False,
                 learn: Callable | None = None, *,
                 monotonic: Callable[[], float] = time.monotonic,
                 wall: Callable[[], float] = time.time):
        self.config = config
        if clock is not None:
            monotonic = wall = clock
        self.wall = wall
        self.clock = clock if clock is not None else AnchoredClock(monotonic, wall)
        self._learn = learn
        self.engine = Engine(config, wall, learn=learn, hold_acks=config.state_dir is not None)
        self.counters: Counter[str] = self.engine.counters
        self.sent: list[Outgoing] | None = [] if record_sent else None
        self._endpoint: UdpEndpoint | None = None
        self._tlog: TlogWriter | None = None
        self._tasks: dict[str, asyncio.Task] = {}
        self._restarts: dict[str, list[float]] = {}  # task name -> monotonic restart times
        self._stopping = False
        self.failure: str | None = None
        """Why the service stopped itself (a task kept dying), or None."""
        self.failed = asyncio.Event()
        """Set when a task died more often than :data:`MAX_TASK_RESTARTS` allows."""
        self._wake = asyncio.Event()
        self._prepare_wake = asyncio.Event()
        self._timer_wake = asyncio.Event()
        self._timer_due_s = -math.inf  # the deadline the timer task sleeps towards
        self._executor: ThreadPoolExecutor | None = None
        self.inline_budget_s = INLINE_BUDGET_S
        """CPU seconds a small recompute may run on the event loop (0: always the worker)."""
        self._started = False
        self._errors = LogLimiter(logger)
        self._store: StateStore | None = None
        self._state_wake = asyncio.Event()
        self._state_executor: ThreadPoolExecutor | None = None
        self._saving = SavePolicy(config.q_save_interval_s)
        self.http: HttpServer | None = None
        """The live view's server (``http`` in the config), once started."""
        self._tlog_stopped: str | None = None  # why recording stopped (a write failed)

    @property
    def codec(self):
        """The engine's :class:`~mavroute.link.codec.Codec` (``drops``, ``decoded``)."""
        return self.engine.codec

    @property
    def router(self):
        """The engine's :class:`~mavroute.control.router.Router`, for tests and debugging
        only: the service itself drives the engine through its public verbs."""
        return self.engine.router  # the one exception tests/test_driver_protocol.py allows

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
            if cfg.tlog is not None:
                self._tlog = TlogWriter(cfg.tlog, autoflush=False)
            self._endpoint = await open_udp(cfg.listen, None, on_batch=self._on_datagrams,
                                            receive_buffer_bytes=cfg.receive_buffer_bytes)
        except BaseException:
            self._close_files()
            raise
        await self._start_http()
        if cfg.learn_in_thread:
            self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="mavroute-learn")
        if self._store is not None:
            self._state_executor = ThreadPoolExecutor(max_workers=1,
                                                      thread_name_prefix="mavroute-state")
        self._spawn("mavroute-recompute", self._recompute_loop)
        if self._executor is not None and cfg.prepare > 0:
            self._spawn("mavroute-prepare", self._prepare_loop)
        self._spawn("mavroute-timer", self._timer_loop)
        if self._store is not None:
            self._spawn("mavroute-state", self._state_loop)
            self._state_wake.set()  # the first save: flows given on the command line
        host, port = self.local_address[:2]
        bound = f"udpin:{host}:{port}"
        asked = "" if bound == cfg.listen else f" (--listen {cfg.listen})"
        signing = "off"
        if cfg.signing_key:
            signing = "required for notices, flows and hop reports, " + (
                "unsigned telemetry accepted" if cfg.accept_unsigned_telemetry
                else "required for telemetry too")
            if cfg.signing_keys:
                signing += (f"; {plural(len(cfg.signing_keys), 'UAV')} with keys of their own, "
                            f"which must sign everything")
        logger.info("listening on %s%s, sysid %d compid %d, %s, O_min %g m, "
                    "O_max %g m, signing %s", bound, asked, cfg.sysid, cfg.compid,
                    plural(len(self.engine.flows()), "flow"), cfg.o_min_m, cfg.o_max_m,
                    signing)
        if cfg.signing_key:  # read before logging was set up: say here what it was
            logger.info("%s", getattr(cfg.signing_key, "source", "signing key given as bytes"))
        if cfg.signing_keys:
            logger.info("%s; only the ground key (--signing-key) signs notices",
                        getattr(cfg.signing_keys, "source", "signing keys given in code"))
            for warning in getattr(cfg.signing_keys, "warnings", ()):
                logger.warning("%s", warning)
        self._wake.set()  # flows given on the command line (or restored) are due at once

    async def _start_http(self) -> None:
        """With ``http`` in the config, serve the live view and the API (:mod:`mavroute.http`).

        Raises OSError naming the address when it cannot be bound (the UDP socket and the
        files opened so far are closed first).
        """
        if self.config.http is None:
            return
        self.http = HttpServer(lambda: self.engine, self.clock, *self.config.http,
                               allow_hosts=self.config.http_allow_hosts)
        try:
            await self.http.start()
        except BaseException:
            self.http = None
            self._endpoint.close()
            self._close_files()
            raise

    def _restore(self) -> None:
        """Load the state directory into a new engine; a malformed state is set aside."""
        store, cfg = self._store, self.config
        state = store.load()  # None when absent or set aside (reported there)
        restored = False
        if state is not None:
            try:
                self.engine = Engine(cfg, self.wall, state, learn=self._learn, hold_acks=True)
                restored = True
            except (ValueError, TypeError, KeyError, OverflowError) as exc:
                # a value the store's checks let through but the router or codec refuses
                store.set_aside(store.path, f"{store.path}: {exc}")
                self.engine = Engine(cfg, self.wall, learn=self._learn,  # start clean
                                     hold_acks=True)
        self.counters = self.engine.counters
        self.counters["state_set_aside"] = len(store.set_aside_paths)
        if restored:
            engine = self.engine
            logger.info("state restored from %s: %s, attacked %s, Q-tables for %s, "
                        "route v%d", store.directory, plural(len(engine.flows()), "flow"),
                        sorted(engine.nodes.attacked),
                        plural(len(engine.q_destinations()), "destination"),
                        engine.route_version)

    async def stop(self) -> None:
        """Stop the tasks, save the state, close the socket, flush and close the tlog.

        Safe to call twice.
        """
        self._stopping = True
        tasks, self._tasks = list(self._tasks.values()), {}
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
        if self.http is not None:
            await self.http.stop()
        if self._endpoint is not None:
            self._endpoint.close()
        if self._executor is not None:
            self._executor.shutdown(wait=True, cancel_futures=True)
            self._executor = None
        self._close_files()

    @property
    def local_address(self) -> tuple:
        """The bound (host, port); with port 0 in ``--listen``, the port the OS chose."""
        if self._endpoint is None:
            raise RuntimeError("the service is not started")
        return self._endpoint.local_address

    @property
    def store(self) -> StateStore | None:
        """The state directory's store (with ``state_dir``), once started."""
        return self._store

    @property
    def held_acks(self) -> int:
        """ACKs waiting for the state that holds their notice to reach the disk."""
        return self.engine.held_acks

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
        """Everything dropped, by reason: the codec's frames, the node table's events and
        ``flood`` (datagrams the endpoint dropped unread: their source had too much waiting)."""
        drops = self.engine.drops()
        if self._endpoint is not None and self._endpoint.flood_drops:
            drops["flood"] += self._endpoint.flood_drops
        return drops

    def status_line(self) -> str:
        """One line (:func:`~mavroute.control.view.status_line`: UAVs, flows, route version,
        traffic, notices by result, refused flows, drops by reason, duplicate-address reports,
        internal errors), then the tlog and the state saves."""
        line, own = status_line(self.engine, self.clock(), self.drops()), self.counters
        if self.config.tlog is not None:
            line += (f" | tlog stopped after {plural(own['tlog_failed'], 'failed write')}: "
                     f"{self._tlog_stopped}" if self._tlog_stopped else " | tlog recording")
        if self._store is not None:
            line += (f" | state saves {own['state_saves']} failed {own['state_save_failed']}"
                     f" set aside {own['state_set_aside']} | q saves {own['q_saves']} failed "
                     f"{own['q_save_failed']}, {self._store.bytes_written} bytes written")
        return line

    # --- ingestion (runs in the datagram callback) ----------------------------------------

    def _on_datagrams(self, batch: list) -> None:
        """One round of the endpoint: every datagram at one ``now``, one outbox."""
        now = self.clock()
        for data, _ in batch:
            if self._tlog is None:  # none, or a write failed and recording stopped
                break
            self._record(data)
        out = self.engine.receive_many(batch, now)  # ACKs of applied notices wait for the disk
        if out.messages:
            self._send(out.messages, now)
        self._follow(out)

    def _follow(self, out: Outbox) -> None:
        """Wake the task that the outbox asks for."""
        if out.recompute_due:
            self._wake.set()
        if out.state_changed and self._store is not None:
            self._state_wake.set()
        if out.prepare_due:
            self._prepare_wake.set()
        if out.next_deadline_s is not None and out.next_deadline_s < self._timer_due_s:
            self._timer_wake.set()

    def _send(self, out: Iterable[Outgoing], now: float) -> None:
        """Send the messages, one datagram per address (:meth:`Engine.datagrams`)."""
        stamp = self._wall_usec()
        for datagram in self.engine.datagrams(out, now):
            if self._tlog is not None:
                self._tlog_write(datagram.packets, stamp)
            if self.sent is not None:
                self.sent.extend(datagram.messages)
            endpoint = self._endpoint
            n = len(datagram.packets)
            if endpoint is not None and endpoint.send(b"".join(datagram.packets),
                                                      datagram.address):
                self.counters["messages_out"] += n
            else:
                self.counters["send_failed"] += n

    def _wall_usec(self) -> int:
        """The wall clock in microseconds, for tlog records."""
        return int(self.wall() * 1e6)

    def _record(self, data: bytes) -> None:
        """Write each whole MAVLink packet of a received datagram to the tlog
        (:func:`~mavroute.link.wire.split_frames`); what is not one is counted."""
        packets, whole = split_frames(data)
        if not whole:
            self.counters["tlog_unrecorded"] += 1  # not a packet: a tlog cannot hold it
        if packets:
            self._tlog_write(packets, self._wall_usec())

    def _tlog_write(self, packets: list[bytes], stamp: int) -> None:
        """Record ``packets``; a failing tlog stops recording, never routing."""
        try:
            for packet in packets:
                self._tlog.write(packet, stamp)
        except (OSError, ValueError) as exc:
            self._stop_recording(exc)

    def _tlog_flush(self) -> None:
        try:
            self._tlog.flush()
        except (OSError, ValueError) as exc:
            self._stop_recording(exc)

    def _stop_recording(self, exc: Exception) -> None:
        """The tlog refused a write (a full disk, /dev/full, a bad stamp): count it, say so
        once, and record nothing more; routing goes on."""
        tlog, self._tlog = self._tlog, None
        self.counters["tlog_failed"] += 1
        self._tlog_stopped = f"{exc.__class__.__name__}: {exc}"
        logger.error("tlog %s: write failed (%s): recording stopped, routing goes on",
                     self.config.tlog, exc)
        if tlog is not None:
            try:
                tlog.close()
            except (OSError, ValueError):
                pass  # the buffered records are lost with the disk that refused them

    # --- tasks -----------------------------------------------------------------------------

    def _spawn(self, name: str, loop_fn: Callable) -> None:
        """Start one of the service's tasks, supervised by :meth:`_task_done`."""
        task = asyncio.create_task(loop_fn(), name=name)
        task.add_done_callback(lambda t: self._task_done(name, loop_fn, t))
        self._tasks[name] = task

    def _task_done(self, name: str, loop_fn: Callable, task: asyncio.Task) -> None:
        """A task ended: unless the service is stopping, that is a bug. Log it at once with
        its traceback and start the task again; when it died more than
        :data:`MAX_TASK_RESTARTS` times in :data:`TASK_RESTART_WINDOW_S`, stop the service
        with an error (:attr:`failed`) instead of serving without it."""
        if self._stopping or task.cancelled():
            return
        exc = task.exception() or RuntimeError(f"task {name} returned")
        self.counters["task_failures"] += 1
        logger.error("task %s died: %s: %s", name, type(exc).__name__, exc,
                     exc_info=(type(exc), exc, exc.__traceback__))
        now = time.monotonic()
        recent = [t for t in self._restarts.get(name, []) if now - t < TASK_RESTART_WINDOW_S]
        if len(recent) >= MAX_TASK_RESTARTS:
            self.failure = (f"task {name} died {len(recent) + 1} times in "
                            f"{TASK_RESTART_WINDOW_S:g} s; last: {type(exc).__name__}: {exc}")
            logger.critical("stopping the service: %s", self.failure)
            self.failed.set()
            return
        self._restarts[name] = [*recent, now]
        if name == "mavroute-recompute":
            self.engine.abandon()  # the job in flight, if any: its flows stay due
        logger.warning("task %s restarted (%d restart(s) in the last %g s)", name,
                       len(recent) + 1, TASK_RESTART_WINDOW_S)
        self._spawn(name, loop_fn)
        self._wake.set()
        self._prepare_wake.set()
        self._timer_wake.set()
        if self._store is not None:
            self._state_wake.set()

    async def _in_worker(self, fn):
        """Run ``fn()`` in the learner thread (or here, without one)."""
        if self._executor is None:
            return fn()
        return await asyncio.get_running_loop().run_in_executor(self._executor, fn)

    async def _run_job(self, job: RecomputeJob):
        """Run ``job``: on the event loop within :attr:`inline_budget_s` when it is small, its
        learner can be stopped between episodes and the node table's geometry is current,
        else (or once over budget) in the worker thread. A job that must build the geometry
        (the fixes moved since the last one) goes to the worker at once: the geometry and
        the delay matrix alone take most of the budget, and the geometry stays off the loop."""
        prepared = self.engine.take_prepared(job, self.clock())
        if prepared is not None:
            return prepared
        where = job_placement(job, self.inline_budget_s, self._executor is not None)
        if where == NEW_GEOMETRY:
            self.counters["recomputes_new_geometry"] += 1
        elif where == INLINE:
            try:
                result = job.run(budget_s=self.inline_budget_s)
            except OverBudget:
                self.counters["recomputes_over_budget"] += 1
            else:
                self.counters["recomputes_inline"] += 1
                return result
        return await self._in_worker(job.run)

    async def _recompute_loop(self) -> None:
        """Run every due recompute, one at a time, when the engine says one may be due."""
        engine = self.engine
        while True:
            await self._wake.wait()
            self._wake.clear()
            while (job := engine.start_recompute(self.clock())) is not None:
                try:
                    result = await self._run_job(job)
                except asyncio.CancelledError:
                    engine.abandon(job)
                    raise
                except Exception:  # noqa: BLE001 - keep serving; the flows stay due
                    engine.abandon(job)
                    self.counters["recompute_failed"] += 1
                    logger.exception("recompute (%s) failed", job.reason)
                    await asyncio.sleep(self.config.debounce_s)
                    continue
                now = self.clock()
                try:
                    out = engine.finish_recompute(result, now)
                except Exception:  # noqa: BLE001 - a bug installing routes must not stop us
                    engine.abandon(job)
                    self.counters["recompute_failed"] += 1
                    logger.exception("installing recompute (%s) failed", job.reason)
                    await asyncio.sleep(self.config.debounce_s)
                    continue
                self._send(out.messages, now)
                self._follow(out)
                self._prepare_wake.set()  # a new route version: its recoveries to prepare
                try:  # the optimality gap of the log line, once the routes are out
                    await self._in_worker(result.measure_optimum)
                    engine.complete_report(result)
                except asyncio.CancelledError:
                    raise
                except Exception:  # noqa: BLE001 - only the log line is lost
                    logger.exception("optimality gap of recompute (%s) failed", job.reason)

    async def _prepare_loop(self) -> None:
        """Learn recoveries before their notices in the worker thread, one at a time, while
        the engine has one to prepare (:mod:`mavroute.control.prepared`): after every job,
        and when the engine's deadline says so (twice per round while the costs move). A job
        that fails is logged and the rest of its round left unprepared. A recompute due or
        running comes first: the worker thread runs one job at a time, so a notice's job
        would wait behind the preparations; the round goes on after that job (its install
        wakes this loop again)."""
        engine = self.engine
        while True:
            await self._prepare_wake.wait()
            self._prepare_wake.clear()
            while not (self._wake.is_set() or engine.busy) and \
                    (job := engine.next_preparation(self.clock())) is not None:
                try:
                    result = await self._in_worker(job.run)
                except asyncio.CancelledError:
                    raise
                except Exception:  # noqa: BLE001 - the notice's own job still runs
                    self.counters["prepare_failed"] += 1
                    logger.exception("preparing the recovery (%s) failed", job.reason)
                    break
                engine.keep_prepared(job, result, self.clock())
            deadline_s = engine.next_deadline_s()  # when to ask again
            if deadline_s is not None and deadline_s < self._timer_due_s:
                self._timer_wake.set()

    def _next_timer_s(self, next_flush_s: float, next_status_s: float) -> float:
        """The earliest of the engine's deadline, the tlog flush, the status line and a Q
        save; ``inf`` when none is pending."""
        times = [self.engine.next_deadline_s()]
        if self._tlog is not None:
            times.append(next_flush_s)
        if self.config.status_s > 0:
            times.append(next_status_s)
        if self._store is not None:
            times.append(self._saving.next_deadline_s(self.engine.q_version,
                                                      self._store.q_pending))
        return min((t for t in times if t is not None), default=math.inf)

    async def _timer_loop(self) -> None:
        """Step the engine's timers when they are due, and no more often than ``tick_s``.

        It sleeps until the next deadline; ingestion wakes it when a datagram brings one
        forward (:meth:`_follow`).
        """
        cfg = self.config
        next_flush = self.clock() + TLOG_FLUSH_S
        next_status = self.clock() + cfg.status_s
        last_step = -math.inf
        while True:
            now = self.clock()
            self._timer_due_s = due = self._next_timer_s(next_flush, next_status)
            at = max(due, last_step + cfg.tick_s)
            if at > now:
                self._timer_wake.clear()
                await wait_event(self._timer_wake, None if math.isinf(at) else at - now)
                continue  # a wake may have brought a deadline forward: look again
            last_step = now
            try:
                out = self.engine.tick(now)
                if out.messages:
                    self._send(out.messages, now)
                self._follow(out)
                if self._store is not None and self._state_due(now):
                    self._state_wake.set()
                if self._tlog is not None and now >= next_flush:
                    self._tlog_flush()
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
        engine = self.engine
        return self._saving.state_due(engine.state_version, engine.durable_version,
                                      engine.q_version, self._store.q_pending, now)

    async def _state_loop(self) -> None:
        """Save the state whenever it changed, at most once per ``state_save_interval_s``;
        after a failed save, try again ``STATE_RETRY_S`` later (the held ACKs wait)."""
        while True:
            await self._state_wake.wait()
            self._state_wake.clear()
            saved = await self._save_state()
            if not saved:
                self._state_wake.set()
            await asyncio.sleep(self.config.state_save_interval_s if saved else STATE_RETRY_S)

    async def _save_state(self, final: bool = False) -> bool:
        """Write state.json in the state thread, send the ACKs it makes durable, then write
        the Q-tables that changed if they are due.

        The snapshot is taken here, on the event loop, so it is consistent. Returns False
        when the disk refused state.json (logged and counted): the held ACKs stay held and
        the save is tried again (their senders retry meanwhile); on the final save they are
        dropped, never sent as if durable. A refused Q write is counted (``q_save_failed``)
        and tried again at the next Q interval: Q-tables are only a warm start.
        """
        now, engine = self.clock(), self.engine
        version = engine.state_version
        loop = asyncio.get_running_loop()
        if version != engine.durable_version:
            state, _ = self.engine.snapshot(q=False)
            try:
                await loop.run_in_executor(self._state_executor, self._store.save_state, state)
            except Exception as exc:  # noqa: BLE001 - a full disk must not stop routing
                self.counters["state_save_failed"] += 1
                self._errors.log(logging.ERROR, "state save", now, "cannot save the state in "
                                 "%s: %s (%d ACK(s) held until it is on disk)",
                                 self._store.directory, exc, engine.held_acks)
                if final:
                    engine.drop_held_acks()
                return False
            self.counters["state_saves"] += 1
            engine.codec.signing_saved(state["signing"])
            self._send(engine.mark_durable(version), self.clock())
        if self._saving.q_save_now(engine.q_version, self._store.q_pending, now, final):
            await self._save_q(final)
        return True

    async def _save_q(self, final: bool) -> None:
        """Write the changed Q-tables, at most the policy's budget (:mod:`mavroute.control.
        saving`)."""
        q_version, now, saving = self.engine.q_version, self.clock(), self._saving
        _, tables = self.engine.snapshot(q=True)
        saving.q_started(now)
        try:
            written = await asyncio.get_running_loop().run_in_executor(
                self._state_executor, self._store.save_q, tables or {}, saving.q_budget(final))
        except Exception as exc:  # noqa: BLE001 - only the warm start is not on disk
            self.counters["q_save_failed"] += 1
            self._errors.log(logging.ERROR, "q save", now, "cannot save the Q-tables in %s: "
                             "%s (the attacked set and flows are on disk; tried again in "
                             "%g s)", self._store.directory, exc, self.config.q_save_interval_s)
            return
        self.counters["q_saves"] += 1
        saving.q_saved(q_version, written, now)  # the next waits until the rate allows it

    def _close_files(self) -> None:
        if self._tlog is not None:
            self._tlog_flush()
            if self._tlog is not None:
                tlog, self._tlog = self._tlog, None
                try:
                    tlog.close()
                except (OSError, ValueError) as exc:
                    self._tlog = tlog
                    self._stop_recording(exc)
        if self._store is not None:
            self._store.close()  # releases the directory's lock


async def serve(config: ServiceConfig, stop: asyncio.Event | None = None) -> RoutingService:
    """Run the service until ``stop`` is set (or the task is cancelled), then stop cleanly.

    The service also stops when it fails (:attr:`RoutingService.failed`); its
    :attr:`~RoutingService.failure` then says why.
    """
    service = RoutingService(config)
    await service.start()
    try:
        if stop is None:
            stop = asyncio.Event()
        stopped = asyncio.ensure_future(stop.wait())
        failed = asyncio.ensure_future(service.failed.wait())
        try:
            await asyncio.wait({stopped, failed}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            stopped.cancel()
            failed.cancel()
    finally:
        await service.stop()
        logger.info("stopped: %s", service.status_line())
    return service


HEAP_MMAP_THRESHOLD_BYTES = 32 << 20
HEAP_TRIM_THRESHOLD_BYTES = 64 << 20


def keep_freed_heap(mmap_threshold_bytes: int = HEAP_MMAP_THRESHOLD_BYTES,
                    trim_threshold_bytes: int = HEAP_TRIM_THRESHOLD_BYTES) -> bool:
    """Ask glibc's malloc to serve blocks up to ``mmap_threshold_bytes`` from its heap and to
    keep up to ``trim_threshold_bytes`` of freed memory there instead of returning it.

    A recompute allocates and frees a few n x n float matrices per flow (0.5 MB each at
    N = 250). By default glibc maps such a block fresh from the kernel or trims the freed
    heap, so every new matrix pays a page fault per 4 KiB page on first touch; reused heap
    memory pays none. Process-wide, so only ``mavroute serve`` (:func:`run_service`) calls it.

    Returns
    -------
    bool
        True when both settings were taken; False elsewhere than glibc (nothing changes).
    """
    import ctypes
    import ctypes.util

    M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # malloc.h
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    return bool(mallopt(M_MMAP_THRESHOLD, int(mmap_threshold_bytes))
                and mallopt(M_TRIM_THRESHOLD, int(trim_threshold_bytes)))


def run_service(config: ServiceConfig) -> int:
    """``mavroute serve``: run until SIGINT or SIGTERM, then stop cleanly; returns 0, or 1
    when the service stopped itself on an internal failure (logged).

    The process's malloc keeps freed matrices for reuse (:func:`keep_freed_heap`).

    Raises OSError (naming the endpoint) when the socket cannot be opened.
    """
    keep_freed_heap()

    async def main() -> RoutingService:
        loop = asyncio.get_running_loop()
        stop = asyncio.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        return await serve(config, stop)

    service = asyncio.run(main())
    if service.failure is not None:
        logger.error("mavroute serve failed: %s", service.failure)
        return 1
    return 0
