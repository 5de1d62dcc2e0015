"""Replay a telemetry log through the service's own ingestion and routing.

:func:`replay` feeds every record of a .tlog, in the log's order, to the same sans-IO
:class:`~mavroute.control.engine.Engine` the service drives, through a
:class:`ReplayStepper` (one record at a time; it reads no file and never sleeps). The clock
is the log's own, under the service's clock rule (timers on a clock that never goes back, wall
time for stamps only): the engine's ``now`` (ingestion, node timeouts, the link-change debounce, the
pacing of ``--speed``) is the log's time as :class:`~mavroute.link.tlog.LogTimeline` reads
it: it follows the highest stamp so far, so a vehicle's block written late (a step back of a
few seconds) is fed at the time it was written and no vehicle's time drifts from its stamps;
a step forward of more than :data:`MAX_LOG_STEP_S`, or back by more than it, is a clock jump
(a flipped timestamp byte, a clock set while recording): the engine's time stands still over
it, and the summary warns. ``replay --to`` paces its sends on the same timeline.
The codec's signing clock is each record's own timestamp. The engine's timers run at its
deadlines; a recompute runs synchronously when the engine says one may be due. After the last
record the clock advances by two debounce intervals (one link check, then its debounce) so
that a link change seen at the very end is routed too.

No asyncio here: :func:`mavroute.sendlog.send_log` sends a log to a running service instead
(``--to``).
"""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from os import PathLike

from .control.engine import Engine, ServiceConfig
from .control.nodes import pairwise_extent_m
from .ids import slot
from .link.tlog import MAX_LOG_STEP_S, LogTimeline, read_tlog

TLOG_PEER = ("tlog", 0)
"""The address every replayed packet comes from (a log records no addresses)."""
__all__ = ["MAX_LOG_STEP_S", "TLOG_PEER", "ReplayStepper", "ReplaySummary", "replay"]


@dataclass
class ReplaySummary:
    """What a replay saw and the routes it ended with; :meth:`to_json` is ``--json``."""

    messages: int
    decoded: int
    dropped: dict[str, int]
    nodes: list[int]
    attacks: list[int]
    flows: list[dict]
    recomputes: int
    links: int
    """Undirected links among the UAVs in the final graph (an extra field)."""
    live: list[int] = field(default_factory=list)
    """The UAVs in the graph at the end: a fix, and heard within the node timeout of the
    log's last record (an extra field)."""
    warnings: list[str] = field(default_factory=list)
    """Things the user should know: the link rule leaves the graph without links, the log is
    empty, its clock jumped, a flow names a sysid the log never has."""

    def to_json(self) -> dict:
        return {"messages": self.messages, "decoded": self.decoded, "dropped": self.dropped,
                "nodes": self.nodes, "attacks": self.attacks, "flows": self.flows,
                "recomputes": self.recomputes, "links": self.links, "live": self.live}


class _LogClock:
    """The replay's wall clock: the timestamp of the record being fed (UNIX seconds)."""

    def __init__(self) -> None:
        self.now_s = 0.0

    def __call__(self) -> float:
        return self.now_s


class ReplayStepper:
    """The engine driven by a log, one record at a time: :meth:`at` moves the clock to a
    record's stamp, :meth:`feed` gives the engine its packet (after the timed work that is due
    by then, and a recompute when the outbox says one may be due), :meth:`finish` lets a change
    seen at the end settle. Sans-IO: the caller reads the log and paces it.

    Attributes: ``engine``, ``timeline`` (its ``jumps``), ``decoded`` (events so far), ``now``
    (the engine's time of the last record; None before the first).
    """

    def __init__(self, config: ServiceConfig = ServiceConfig(),
                 on_line: Callable[[str], None] | None = None):
        self._clock = _LogClock()
        self.engine = Engine(config, self._clock)
        self.timeline = LogTimeline()
        self.decoded = 0
        self.now: float | None = None
        self.first_s: float | None = None
        """The first record's stamp (UNIX seconds)."""
        self._on_line = on_line
        self._deadline_s: float | None = None
        self._reported = 0

    def at(self, stamp_s: float) -> float:
        """The next record has the stamp ``stamp_s`` (UNIX seconds): the engine's time it is
        fed at (:class:`~mavroute.link.tlog.LogTimeline`); the codec's clock reads the stamp."""
        self._clock.now_s = stamp_s
        if self.first_s is None:
            self.first_s = stamp_s
        self.now = self.first_s + self.timeline.advance(stamp_s)
        return self.now

    def feed(self, packet: bytes) -> None:
        """Give the engine the record's ``packet`` at the time of the last :meth:`at`."""
        now = self.now
        if now is None:
            raise ValueError("feed() before at(): a record has a stamp")
        if self._deadline_s is not None and now >= self._deadline_s:
            self._follow(self.engine.tick(now), now)
        outbox = self.engine.receive(packet, TLOG_PEER, now)
        self.decoded += outbox.events
        self._follow(outbox, now)

    def finish(self) -> float:
        """The log ended: what the codec holds is dropped, and the clock advances by one link
        check and one debounce so that a change seen at the very end is routed too. Returns
        the engine's time at the end (0 for a log with no record)."""
        engine = self.engine
        engine.flush()
        if self.now is None:
            return 0.0
        end_s = self.now
        for _ in range(2):
            settle_s = max(engine.config.debounce_s, engine.link_check_s)
            end_s += settle_s
            self._clock.now_s += settle_s
            engine.tick(end_s)
            engine.recompute_now(end_s)
        self._report_lines()
        return end_s

    def _follow(self, outbox, now: float) -> None:
        """Run a recompute the outbox says may be due; remember the next deadline."""
        if outbox.recompute_due:
            outbox = self.engine.recompute_now(now)
            self._report_lines()
        self._deadline_s = outbox.next_deadline_s

    def _report_lines(self) -> None:
        total = self.engine.count("recomputes")
        if self._on_line is not None and total > self._reported:
            for rep in self.engine.reports()[-(total - self._reported):]:
                self._on_line(rep.line)
        self._reported = total


def replay(path: str | PathLike, config: ServiceConfig = ServiceConfig(), speed: float = 1.0,
           fast: bool = False, sleep: Callable[[float], None] = time.sleep,
           monotonic: Callable[[], float] = time.monotonic,
           on_line: Callable[[str], None] | None = None) -> ReplaySummary:
    """Feed ``path`` through the service's engine (:class:`ReplayStepper`); return the summary.

    Parameters
    ----------
    path : str or path-like
        The .tlog file.
    config : ServiceConfig
        The routing flags (flows, O_min/O_max, origin, default queue, node timeout, sysid,
        algorithm, debounce). ``listen``, ``tlog`` and ``state_dir`` are not used.
    speed : float
        Real timing, ``speed`` times faster than recorded (ignored with ``fast``).
    fast : bool
        As fast as possible.
    sleep, monotonic : callables
        Injected for tests.
    on_line : callable, optional
        Called with each recompute's log line.

    Raises
    ------
    TlogFormatError
        When the file is not a tlog.
    OSError
        When it cannot be read.
    """
    if not fast and not speed > 0:
        raise ValueError(f"--speed must be > 0, got {speed}")
    stepper = ReplayStepper(config, on_line)
    reader = read_tlog(path)
    wall_start = monotonic()
    for record in reader:
        now = stepper.at(record.time_usec / 1e6)
        if not fast:
            ahead_s = (now - stepper.first_s) / speed - (monotonic() - wall_start)
            if ahead_s > 0:
                sleep(ahead_s)
        stepper.feed(record.packet)
    end_s = stepper.finish()
    return _summary(stepper, reader, end_s, config)


def _summary(stepper: ReplayStepper, reader, end_s: float, config: ServiceConfig
             ) -> ReplaySummary:
    """What the replay saw and the routes it ended with, with its warnings."""
    engine = stepper.engine
    dropped = Counter({k: v for k, v in engine.drops().items() if v})
    if reader.truncated:
        dropped["truncated"] += reader.truncated  # a cut last record is a dropped message
    if reader.skipped_bytes:
        dropped["tlog_garbage_bytes"] += reader.skipped_bytes  # bytes, not messages
    nodes = engine.nodes
    topo = nodes.topology(end_s)
    live_sysids = nodes.live_sysids(end_s)
    live = [slot(s) for s in live_sysids]
    links = int(topo.links[live][:, live].sum()) // 2 if live else 0
    summary = ReplaySummary(
        messages=reader.records + reader.truncated,
        decoded=stepper.decoded,
        dropped=dict(sorted(dropped.items())),
        nodes=nodes.fixed_sysids(),
        attacks=sorted(nodes.attacked),
        flows=[_flow_summary(engine, f, end_s) for f in engine.flows()],
        recomputes=engine.count("recomputes"),
        links=links,
        live=sorted(live_sysids),
    )
    summary.warnings += _log_warnings(reader, stepper.timeline.jumps, engine)
    summary.warnings += _live_warnings(engine, live_sysids, end_s)
    summary.warnings += _link_warnings(engine, topo, links, live_sysids, config)
    return summary


def _log_warnings(reader, jumps: list[float], engine: Engine) -> list[str]:
    """Say when the log held nothing, when its clock jumped, and which flows name a sysid
    the log never heard from."""
    out = []
    if reader.records == 0:
        out.append(f"{reader.path} holds no records: nothing was replayed")
    if jumps:
        back = sum(1 for j in jumps if j < 0)
        out.append(f"the log's clock jumped {len(jumps)} time(s) ({back} back, "
                   f"{len(jumps) - back} forward by more than {MAX_LOG_STEP_S:g} s; the "
                   f"largest {max(jumps, key=abs):+.3f} s): the replay's time did not follow "
                   f"those steps")
    nodes = engine.nodes
    for flow in engine.flows():
        missing = [s for s in (flow.source, flow.destination) if not nodes.known(s)]
        if missing:
            out.append(f"flow {flow.source}:{flow.destination}: sysid "
                       f"{' and '.join(map(str, missing))} never appears in the log, so the "
                       f"flow is unreachable")
    return out


def _flow_summary(engine, flow, end_s: float) -> dict:
    """A flow's final route; ``delay_s`` is its pushed path priced on the final positions and
    queues (not the figure of the last recompute), None when it has no route."""
    delay_s = engine.path_delay_s(flow.key, end_s)
    return {"source": flow.source, "destination": flow.destination, "path": flow.path,
            "delay_s": delay_s if math.isfinite(delay_s) else None,
            "reachable": flow.reachable}


def _live_warnings(engine, live: list[int], end_s: float) -> list[str]:
    """Name the UAVs with a fix that had timed out by the end, and when each was last heard."""
    nodes = engine.nodes
    gone = [s for s in nodes.fixed_sysids() if s not in live and s not in nodes.attacked]
    if not gone:
        return []
    heard = ", ".join(f"{s} ({end_s - nodes.node(s).last_seen_s:.1f} s)" for s in gone)
    return [f"{_plural(len(gone), 'UAV')} with a fix had timed out by the log's end "
            f"(--node-timeout {nodes.node_timeout_s:g} s; silent for): {heard}; live at the "
            f"end: {sorted(live) or 'none'}"]


def _plural(n: int, word: str) -> str:
    return f"{n} {word}" + ("" if n == 1 else "s")


def _link_warnings(engine: Engine, topo, links: int, live: list[int],
                   config: ServiceConfig) -> list[str]:
    """Say clearly when the link rule leaves the live UAVs unconnected (fewer than two live
    is the timeout's doing, which :func:`_live_warnings` says, not the link rule's)."""
    if len(live) < 2 or links:
        return []
    extent = pairwise_extent_m(topo, live)
    closest_m, farthest_m = extent
    hint = ""
    if farthest_m < config.o_min_m:
        hint = (f"; every pair is closer than O_min, so try e.g. --o-min 1 --o-max "
                f"{max(100, math.ceil(farthest_m * 2))}")
    elif closest_m > config.o_max_m:
        hint = f"; every pair is farther than O_max, so try --o-max {math.ceil(closest_m) + 1}"
    return [f"the graph has no links: the {len(live)} live UAVs with a fix are "
            f"{closest_m:.1f} to {farthest_m:.1f} m apart, and the paper's link rule links "
            f"only pairs with O_min {config.o_min_m:g} m <= d <= O_max {config.o_max_m:g} m"
            f"{hint}"]
