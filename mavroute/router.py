"""The flow router: events in, route updates out, sans-IO (DESIGN "Service behaviour" 5-8).

:class:`Router` owns the :class:`~mavroute.swarm.Swarm` and the flows. The service (and the
replay) drive it with three kinds of call, each taking ``now`` explicitly:

- :meth:`Router.receive` for every decoded event. It updates the swarm, answers attack notices
  with ROUTE_ATTACK_ACK and adds or removes flows. It returns the datagrams to send.
- :meth:`Router.tick` on a timer. It expires silent UAVs, notices link changes (which make a
  recompute due after ``debounce_s``), repeats each new update ``repeats`` times
  ``repeat_interval_s`` apart (so that one lost datagram does not cost a whole refresh period
  after an attack) and re-sends the whole table every ``refresh_s``.
- :meth:`Router.start_recompute` returns a :class:`RecomputeJob` when one is due.
  ``job.run()`` is pure (it touches no router state), so the service may run it in a worker
  thread while ingestion goes on. :meth:`Router.finish_recompute` installs the result and
  returns the ROUTE_NEXT_HOP updates. :meth:`Router.recompute_now` does all three in one go.

What is recomputed, and when:

- an attack notice: at once, only the flows whose current path uses a destroyed UAV; their
  updates carry the RECOVERED flag;
- a new flow: at once, only that flow;
- a change of the link set (a UAV moved in or out of range, joined, timed out or was
  restored): every flow, ``debounce_s`` after the change was noticed.

Each destination has one Q-table, shared by every flow towards it, and every recompute
warm-starts the learner from it (DESIGN: "A recompute warm-starts the learner from the previous
Q-values"). ``route_version`` grows by one on every recompute.

All next hops pushed for one destination form one in-tree (:func:`merge_paths`): a UAV on two
flows' paths gets one next hop, and following the pushed next hops from any UAV of the tree
reaches the destination without a loop.

Attack notices are idempotent by (sender, seq): a notice already applied is answered DUPLICATE
and changes nothing, also when it arrives again as a byte-identical copy of a signed packet
(which the codec refuses as ``replayed``: the signature was good, the network duplicated it).
A ``replayed`` notice that was never applied is dropped without an ACK: it may be a replay, or
a genuine notice the network reordered behind a newer packet of its stream, and only silence
serves both (REJECTED would make a genuine sender give up; it retries with a fresh timestamp).
Memory is bounded whatever arrives: at most :data:`NOTICE_MEMORY` seqs per sender (senders are
sysids, so at most 255 of them) and ``max_flows`` flows. :attr:`Router.state_version` grows on
every change a restart must not lose, for :mod:`mavroute.state`.
"""

from __future__ import annotations

import logging
import math
import time
from array import array
from collections import Counter, deque
from collections.abc import Callable, Hashable, Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from .link.events import (
    ACCEPTED,
    ACTION_ADD,
    DUPLICATE,
    FLAG_RECOVERED,
    FLAG_UNREACHABLE,
    MSG_ROUTE_ATTACK_NOTICE,
    REJECTED,
    STATE_ATTACKED,
    UNKNOWN_SYSTEM,
    AttackAck,
    AttackNotice,
    FlowRequest,
    Heartbeat,
    PositionReport,
    QueueReport,
    Refused,
    RouteUpdate,
)
from .logutil import LogLimiter
from .optimum import delays_to, is_valid_path, optimal_route, optimality_gap
from .ids import MAX_UAV_SYSID, SERVICE_COMPID, SERVICE_SYSID, SLOT_IDS, is_uav_sysid, slot
from .swarm import Swarm

logger = logging.getLogger(__name__)

DIJKSTRA = "dijkstra"
"""``algorithm`` value that routes by Dijkstra instead of learning (a baseline)."""
DEFAULT_DEBOUNCE_S = 0.2
DEFAULT_REFRESH_S = 1.0
DEFAULT_REPEATS = 2
DEFAULT_REPEAT_INTERVAL_S = 0.15
DEFAULT_MAX_FLOWS = 128
UINT32_MAX = 0xFFFF_FFFF
UNREACHABLE_DELAY_US = UINT32_MAX
"""est_delay_us of an UNREACHABLE update: no finite delay."""
NOTICE_MEMORY = 1024
"""(sender, seq) pairs remembered per sender to answer DUPLICATE (oldest forgotten first):
a :class:`SeqMemory` of 10 KiB per sender, so at most 2.6 MB for all 255 senders."""
NOTICE_PERSIST = 64
"""The newest seqs per sender that :meth:`Router.snapshot` keeps for a restart."""
REPORT_MEMORY = 64
"""Recompute reports kept in :attr:`Router.reports`."""

Flow = tuple[int, int]
"""(source sysid, destination sysid)."""


@dataclass(frozen=True)
class RouterConfig:
    """How the router learns and how often it acts.

    ``algorithm`` is one of :data:`mavroute.rl.ALGORITHMS` or ``"dijkstra"``; ``params``,
    ``episodes``, ``seed`` and ``reward`` go to :func:`mavroute.rl.learn_route` unchanged.
    """

    sysid: int = SERVICE_SYSID
    """The service's own sysid (never a UAV)."""
    compid: int = SERVICE_COMPID
    algorithm: str = "sarsa-lambda"
    params: object | None = None
    """A :class:`mavroute.rl.config.LearnerParams`, or None for the learner's default."""
    episodes: int | None = None
    seed: int = 0
    reward: str = "objective"
    debounce_s: float = DEFAULT_DEBOUNCE_S
    """Delay between noticing a link change and recomputing every flow."""
    refresh_s: float = DEFAULT_REFRESH_S
    """Period of the re-send of the whole table (heals lost datagrams)."""
    repeats: int = DEFAULT_REPEATS
    """Re-sends of each new update, ``repeat_interval_s`` apart, while it is current."""
    repeat_interval_s: float = DEFAULT_REPEAT_INTERVAL_S
    max_flows: int = DEFAULT_MAX_FLOWS
    """Most flows routed at once; more are refused (a ROUTE_FLOW flood cannot grow work)."""
    link_check_s: float | None = None
    """How often the link set is compared with the one routed on; None: ``debounce_s / 2``."""
    signing_required: bool = False
    """Refuse unsigned attack notices and flow changes (the codec also refuses them)."""

    def __post_init__(self):
        from .rl import ALGORITHMS

        if self.algorithm not in (*ALGORITHMS, DIJKSTRA):
            raise ValueError(f"unknown algorithm {self.algorithm!r}; choose from "
                             f"{', '.join((*ALGORITHMS, DIJKSTRA))}")
        for name in ("debounce_s", "refresh_s", "repeat_interval_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.repeats < 0 or self.max_flows < 1:
            raise ValueError(f"repeats must be >= 0 and max_flows >= 1, got {self.repeats} "
                             f"and {self.max_flows}")


class SeqMemory:
    """The last ``size`` distinct seqs (uint16) of one sender, in a fixed 8 KiB bitmap plus a
    ring of ``size`` uint16: membership is one bit test, memory never grows.

    Examples
    --------
    >>> seen = SeqMemory(size=2)
    >>> seen.add(7); seen.add(9); seen.add(7); seen.add(11)   # 7 is forgotten first
    >>> 7 in seen, 9 in seen, list(seen), len(seen)
    (False, True, [9, 11], 2)
    """

    __slots__ = ("_bits", "_ring", "_next", "_count")

    def __init__(self, size: int = NOTICE_MEMORY):
        self._bits = bytearray(65536 // 8)
        self._ring = array("H", bytes(2 * size))
        self._next = 0
        self._count = 0

    def __contains__(self, seq: int) -> bool:
        return 0 <= seq <= 0xFFFF and bool(self._bits[seq >> 3] >> (seq & 7) & 1)

    def add(self, seq: int) -> None:
        """Remember ``seq`` (a no-op when remembered); forget the oldest when full."""
        if seq in self:
            return
        ring = self._ring
        if self._count == len(ring):
            old = ring[self._next]
            self._bits[old >> 3] &= ~(1 << (old & 7)) & 0xFF
        else:
            self._count += 1
        ring[self._next] = seq
        self._bits[seq >> 3] |= 1 << (seq & 7)
        self._next = (self._next + 1) % len(ring)

    def __len__(self) -> int:
        return self._count

    def __iter__(self):
        """Oldest first."""
        ring, size = self._ring, len(self._ring)
        start = (self._next - self._count) % size
        return (ring[(start + k) % size] for k in range(self._count))


@dataclass(frozen=True, slots=True)
class Outgoing:
    """One message to send: an event for the codec and the address to send it to."""

    event: RouteUpdate | AttackAck
    address: Hashable


@dataclass
class FlowState:
    """A flow and its current route (sysids)."""

    source: int
    destination: int
    path: list[int] | None = None
    """The path the pushed next hops describe; None when unreachable or not yet computed."""
    delay_s: float = math.inf
    optimal_delay_s: float = math.inf
    computed: bool = False
    """False until the first recompute that included this flow has been installed."""

    @property
    def key(self) -> Flow:
        return (self.source, self.destination)

    @property
    def reachable(self) -> bool:
        return self.path is not None

    @property
    def gap(self) -> float:
        """Optimality gap of the current path against Dijkstra (0.0 is optimal)."""
        if self.path is None:
            return 0.0 if math.isinf(self.optimal_delay_s) else math.inf
        return optimality_gap(self.delay_s, self.optimal_delay_s)


@dataclass(frozen=True)
class FlowResult:
    """One flow's outcome in a recompute, for the log line and for callers."""

    source: int
    destination: int
    path: list[int] | None
    delay_s: float
    optimal_delay_s: float
    episodes: int
    recovered: bool
    fallback: bool
    """The learner gave no valid path although one exists; Dijkstra's was used."""

    @property
    def gap(self) -> float:
        if self.path is None:
            return 0.0 if math.isinf(self.optimal_delay_s) else math.inf
        return optimality_gap(self.delay_s, self.optimal_delay_s)

    def describe(self) -> str:
        """``1->5 1-3-5 412.3us (opt 412.3us, gap 0.00%, 12 ep)``, or ``... unreachable``."""
        head = f"{self.source}->{self.destination}"
        if self.path is None:
            opt = "" if math.isinf(self.optimal_delay_s) else \
                f" (opt {self.optimal_delay_s * 1e6:.1f}us: learner found none)"
            return f"{head} unreachable{opt}"
        extra = ", dijkstra fallback" if self.fallback else ""
        return (f"{head} {'-'.join(map(str, self.path))} {self.delay_s * 1e6:.1f}us "
                f"(opt {self.optimal_delay_s * 1e6:.1f}us, gap {self.gap:.2%}, "
                f"{self.episodes} ep{extra})")


@dataclass(frozen=True)
class RecomputeReport:
    """What one recompute did: the readable log line is :attr:`line`."""

    route_version: int
    reason: str
    flows: tuple[FlowResult, ...]
    compute_s: float
    updates: int
    """ROUTE_NEXT_HOP messages produced (before address lookup)."""

    @property
    def line(self) -> str:
        """``route v7 attack on 12: 3.1 ms, 4 updates | 1->5 1-3-5 412.3us (...) | ...``"""
        parts = [f"route v{self.route_version} {self.reason}: {self.compute_s * 1e3:.1f} ms, "
                 f"{self.updates} updates"]
        parts += [f.describe() for f in self.flows]
        return " | ".join(parts)


@dataclass
class _Learned:
    path: list[int] | None
    episodes: int
    fallback: bool


@dataclass
class RecomputeResult:
    """The output of :meth:`RecomputeJob.run`, for :meth:`Router.finish_recompute`."""

    job: "RecomputeJob"
    q: dict[int, object]
    learned: dict[Flow, _Learned]
    optimum_s: dict[int, np.ndarray]
    """Per destination index, Dijkstra's delay from every node (for the optimality gap)."""
    compute_s: float


@dataclass
class RecomputeJob:
    """A self-contained recompute: inputs copied out of the router, so it may run anywhere.

    ``groups`` maps each destination index to the source indices to learn, in flow order.
    """

    reason: str
    delay_s: np.ndarray
    groups: dict[int, list[int]]
    warm: dict[int, object]
    recovered: frozenset[Flow]
    full: bool
    config: RouterConfig
    flows: tuple[Flow, ...] = field(init=False)

    def __post_init__(self):
        self.flows = tuple((SLOT_IDS[s], SLOT_IDS[d]) for d, srcs in self.groups.items()
                           for s in srcs)

    def run(self, timer: Callable[[], float] = time.perf_counter) -> RecomputeResult:
        """Learn every flow of the job. Pure: reads only the job, writes only the result.

        Per destination the sources are learned one after another, each warm-started from the
        Q-table the previous one left. A learned path that is not a valid loop-free path to
        the destination (the budget ran out) is replaced by Dijkstra's and flagged.
        """
        start = timer()
        q_out: dict[int, object] = {}
        learned: dict[Flow, _Learned] = {}
        optimum: dict[int, np.ndarray] = {}
        for d, sources in self.groups.items():
            optimum[d] = delays_to(self.delay_s, d)
            q = self.warm.get(d)
            for s in sources:
                path, episodes, q = self._learn_one(s, d, q)
                fallback = False
                if path is not None and not is_valid_path(self.delay_s, path, s, d):
                    path = None
                if path is None and math.isfinite(optimum[d][s]):
                    path, fallback = optimal_route(self.delay_s, s, d).path, \
                        self.config.algorithm != DIJKSTRA
                learned[(SLOT_IDS[s], SLOT_IDS[d])] = _Learned(path, episodes, fallback)
            if q is not None:
                q_out[d] = q
        return RecomputeResult(self, q_out, learned, optimum, timer() - start)

    def _learn_one(self, s: int, d: int, warm):
        """One learner call; returns (path indices or None, episodes, Q-table)."""
        cfg = self.config
        if cfg.algorithm == DIJKSTRA:
            return optimal_route(self.delay_s, s, d).path, 0, None
        from .rl import learn_route

        kwargs = dict(algorithm=cfg.algorithm, params=cfg.params, episodes=cfg.episodes,
                      seed=cfg.seed, reward=cfg.reward)
        try:
            res = learn_route(self.delay_s, s, d, warm_start=warm, **kwargs)
        except ValueError as exc:  # a warm start from another reward or a restored snapshot
            if warm is None:
                raise
            logger.warning("warm start for destination %d refused (%s); learning afresh",
                           SLOT_IDS[d], exc)
            res = learn_route(self.delay_s, s, d, warm_start=None, **kwargs)
        return res.path, res.episodes, res.q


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


class Router:
    """Flows, per-destination Q-tables and next-hop tables over a :class:`Swarm`.

    Parameters
    ----------
    swarm : Swarm
    config : RouterConfig
    flows : iterable of (source, destination)
        Flows to route from the start (``--flow S:D``).

    Attributes
    ----------
    flows : dict
        (source, destination) -> :class:`FlowState`, in the order they were added.
    route_version : int
        Version of the last recompute (0 before the first).
    counters : collections.Counter
        Notices by result, flows added/removed/refused, recomputes, updates sent, refreshes,
        repeats, UAVs timed out, learner fallbacks, messages with no known address.
    reports : collections.deque
        The last :data:`REPORT_MEMORY` :class:`RecomputeReport`, newest last.
    state_version : int
        Grows on every change a restart must not lose: an attack or restore, a notice
        remembered for DUPLICATE, a flow added or removed, a recompute (new Q-values).
    """

    def __init__(self, swarm: Swarm, config: RouterConfig = RouterConfig(),
                 flows: Iterable[Flow] = ()):
        self.swarm = swarm
        self.config = config
        self.flows: dict[Flow, FlowState] = {}
        self.route_version = 0
        self.counters: Counter[str] = Counter()
        self.reports: deque[RecomputeReport] = deque(maxlen=REPORT_MEMORY)
        self._q: dict[int, object] = {}  # destination sysid -> Q-table
        self._tables: dict[int, dict[int, RouteUpdate]] = {}  # dest -> target -> update
        self._notices: dict[int, SeqMemory] = {}  # sender sysid -> seqs applied
        self._baseline = np.zeros((MAX_UAV_SYSID, MAX_UAV_SYSID), dtype=bool)
        self._links_due_s: float | None = None
        self._checked_version = -1
        self._last_check_s = -math.inf
        self._next_refresh_s: float | None = None
        self._in_flight: RecomputeJob | None = None
        self._repeat: dict[tuple[int, int], list] = {}  # (dest, target) -> [update, left]
        self._next_repeat_s: float | None = None
        self.state_version = 0
        self._warnings = LogLimiter(logger)
        self.link_check_s = config.link_check_s or config.debounce_s / 2
        """Least time between two comparisons of the link set with the routed one."""
        self._handlers = {
            PositionReport: self._on_position, Heartbeat: self._on_heartbeat,
            QueueReport: self._on_queue, AttackNotice: self._on_notice,
            FlowRequest: self._on_flow, Refused: self._on_refused,
        }
        for source, destination in flows:
            self.add_flow(source, destination)

    # --- events ----------------------------------------------------------------------------

    def receive(self, event, address: Hashable, now: float) -> list[Outgoing]:
        """Apply one decoded event from ``address``; returns the ACKs to send.

        Route updates are not sent from here: a recompute made due by the event is started
        with :meth:`start_recompute` (so the caller decides where it runs).
        """
        handler = self._handlers.get(type(event))
        if handler is None:
            return []  # ROUTE_NEXT_HOP, ROUTE_ATTACK_ACK: traffic among UAVs, not for us
        return handler(event, address, now)

    def _on_position(self, event, address, now) -> list[Outgoing]:
        self.swarm.observe_position(event, address, now)
        return []

    def _on_heartbeat(self, event, address, now) -> list[Outgoing]:
        self.swarm.observe(event.sysid, address, now)
        return []

    def _on_queue(self, event, address, now) -> list[Outgoing]:
        self.swarm.observe_queue(event, address, now)
        return []

    def _ack(self, notice, address, result: int, reason: str) -> list[Outgoing]:
        self.counters[f"notices_{reason}"] += 1
        ack = AttackAck(notice.sysid, notice.seq or 0, notice.attacked_system or 0, result)
        return [Outgoing(ack, address)]

    def _on_refused(self, event: Refused, address, now) -> list[Outgoing]:
        """A notice or flow refused by signing: an unsigned or forged notice is answered
        REJECTED.

        A refused packet teaches nothing (not even its sender's address). A ``replayed``
        notice (good signature, old timestamp) is answered DUPLICATE when its (sender, seq)
        was applied (a copy the network made), and not at all otherwise (see the module
        docstring); ``notices_replayed`` counts those.
        """
        if event.msgid != MSG_ROUTE_ATTACK_NOTICE:
            self.counters["flows_refused"] += 1
            self._warnings.log(logging.WARNING, ("refused flow", event.reason), now,
                               "ROUTE_FLOW (61503) from sysid %d refused: %s", event.sysid,
                               event.reason)
            return []
        if event.reason == "replayed":
            if event.seq in self._notices.get(event.sysid, ()):
                return self._ack(event, address, DUPLICATE, "duplicate")
            self.counters["notices_replayed"] += 1
            self._warnings.log(logging.WARNING, "replayed notice", now,
                               "ROUTE_ATTACK_NOTICE (61501) seq %s from sysid %d about sysid %s "
                               "dropped unanswered: its signature timestamp is not newer than "
                               "its stream's (a replay, a reordered datagram or a sender clock "
                               "over a minute behind)", event.seq, event.sysid,
                               event.attacked_system)
            return []
        self._warnings.log(logging.WARNING, ("refused notice", event.reason), now,
                           "ROUTE_ATTACK_NOTICE (61501) seq %s from sysid %d about sysid %s "
                           "refused: %s", event.seq, event.sysid, event.attacked_system,
                           event.reason)
        return self._ack(event, address, REJECTED, "rejected")

    def _on_notice(self, notice: AttackNotice, address, now) -> list[Outgoing]:
        """Mark a UAV destroyed (or restored) and acknowledge.

        DUPLICATE for a (sender, seq) already applied, changing nothing; UNKNOWN_SYSTEM for a
        sysid never heard, changing nothing; REJECTED for an unsigned notice when signing is
        required. The recompute of the flows it breaks is then due at once.
        """
        self.swarm.observe(notice.sysid, address, now)
        who = f"ROUTE_ATTACK_NOTICE (61501) seq {notice.seq} from sysid {notice.sysid}"
        if self.config.signing_required and not notice.signed:
            self._warnings.log(logging.WARNING, "unsigned notice", now, "%s refused: unsigned",
                               who)
            return self._ack(notice, address, REJECTED, "rejected")
        seen = self._notices.get(notice.sysid)
        if seen is not None and notice.seq in seen:
            return self._ack(notice, address, DUPLICATE, "duplicate")
        target = notice.attacked_system
        if not self.swarm.known(target):
            self._warnings.log(logging.WARNING, "unknown notice", now,
                               "%s names sysid %d, never heard: ignored", who, target)
            return self._ack(notice, address, UNKNOWN_SYSTEM, "unknown")
        if seen is None:
            seen = self._notices[notice.sysid] = SeqMemory()
        seen.add(notice.seq)
        self.state_version += 1
        if notice.state == STATE_ATTACKED:
            if self.swarm.mark_attacked(target):
                i = slot(target)
                self._baseline[i, :] = self._baseline[:, i] = False  # not a link change
                logger.info("uav %d destroyed (%s)", target, who)
        elif self.swarm.mark_restored(target):
            logger.info("uav %d restored (%s); links return on the next check", target, who)
        return self._ack(notice, address, ACCEPTED, "accepted")

    def _on_flow(self, request: FlowRequest, address, now) -> list[Outgoing]:
        self.swarm.observe(request.sysid, address, now)
        who = f"ROUTE_FLOW (61503) from sysid {request.sysid}"
        if self.config.signing_required and not request.signed:
            self.counters["flows_refused"] += 1
            self._warnings.log(logging.WARNING, "unsigned flow", now, "%s refused: unsigned",
                               who)
            return []
        try:
            if request.action == ACTION_ADD:
                self.add_flow(request.source, request.destination)
            else:
                self.remove_flow(request.source, request.destination)
        except ValueError as exc:
            self.counters["flows_refused"] += 1
            self._warnings.log(logging.WARNING, "bad flow", now, "%s refused: %s", who, exc)
        return []

    # --- flows -----------------------------------------------------------------------------

    def check_flow(self, source: int, destination: int) -> None:
        """Raise ValueError naming the problem when source -> destination cannot be a flow."""
        for name, node in (("source", source), ("destination", destination)):
            if not is_uav_sysid(node, self.config.sysid):
                raise ValueError(f"flow {source}:{destination}: {name} {node} is not a UAV "
                                 f"sysid (1..{MAX_UAV_SYSID}, not the service's {self.config.sysid})")
        if source == destination:
            raise ValueError(f"flow {source}:{destination}: source and destination are equal")

    def add_flow(self, source: int, destination: int) -> bool:
        """Start routing source -> destination (computed at the next recompute, at once).

        Returns False when the flow already exists. Raises ValueError for an invalid flow and
        when ``max_flows`` flows are routed already.
        """
        self.check_flow(source, destination)
        key = (source, destination)
        if key in self.flows:
            return False
        if len(self.flows) >= self.config.max_flows:
            raise ValueError(f"flow {source}:{destination}: {len(self.flows)} flows are routed "
                             f"already, the most allowed (--max-flows)")
        self.flows[key] = FlowState(source, destination)
        self.state_version += 1
        self.counters["flows_added"] += 1
        logger.info("flow %d->%d added", source, destination)
        return True

    def remove_flow(self, source: int, destination: int) -> bool:
        """Stop routing source -> destination. Returns False when there was no such flow.

        The other flows to the destination keep their routes; nothing is sent. When no flow
        to the destination is left, its Q-table is dropped.
        """
        flow = self.flows.pop((source, destination), None)
        if flow is None:
            return False
        self.state_version += 1
        self.counters["flows_removed"] += 1
        logger.info("flow %d->%d removed", source, destination)
        remaining = [f for f in self.flows.values() if f.destination == destination]
        if not remaining:
            self._tables.pop(destination, None)
            self._q.pop(destination, None)
            return True
        old = self._tables.get(destination, {})
        keep = {n for f in remaining for n in (f.path or (f.source,))} - {destination}
        self._tables[destination] = {n: u for n, u in old.items() if n in keep}
        return True

    # --- timers ----------------------------------------------------------------------------

    def tick(self, now: float) -> list[Outgoing]:
        """Expire silent UAVs, notice link changes, and re-send the table when it is time."""
        for sysid in self.swarm.expire(now):
            self.counters["timeouts"] += 1
            logger.info("uav %d silent for over %.1f s: it leaves the graph (a fault)",
                        sysid, self.swarm.node_timeout_s)
        self._check_links(now)
        if self._next_refresh_s is not None and now >= self._next_refresh_s:
            self._next_refresh_s = now + self.config.refresh_s
            self._repeat.clear()  # the refresh re-sends every entry anyway
            self._next_repeat_s = None
            return self.refresh()
        if self._next_repeat_s is not None and now >= self._next_repeat_s:
            return self._repeat_updates(now)
        return []

    def _repeat_updates(self, now: float) -> list[Outgoing]:
        """Re-send the new updates still due a repeat, if they are still the current entry."""
        due = []
        for key, state in list(self._repeat.items()):
            update, left = state
            dest, target = key
            if self._tables.get(dest, {}).get(target) is update:
                due.append(update)
                left -= 1
            if left <= 0 or self._tables.get(dest, {}).get(target) is not update:
                del self._repeat[key]
            else:
                state[1] = left
        self._next_repeat_s = now + self.config.repeat_interval_s if self._repeat else None
        self.counters["repeats"] += len(due)
        return self._address(due)

    def _check_links(self, now: float) -> None:
        """Make a full recompute due ``debounce_s`` after the link set changes."""
        if self._links_due_s is not None or now - self._last_check_s < self.link_check_s:
            return
        if self.swarm.version == self._checked_version:
            return
        self._last_check_s = now
        links = self.swarm.links(now)
        self._checked_version = self.swarm.version
        if not np.array_equal(links, self._baseline):
            self._links_due_s = now + self.config.debounce_s

    def refresh(self) -> list[Outgoing]:
        """Re-send every current entry as it was pushed (same version and flags)."""
        self.counters["refreshes"] += 1
        updates = [u for table in self._tables.values() for u in table.values()]
        return self._address(updates)

    def next_deadline_s(self) -> float | None:
        """The earliest time :meth:`tick` or :meth:`start_recompute` has work (None: none)."""
        times = [t for t in (self._links_due_s, self._next_refresh_s, self._next_repeat_s)
                 if t is not None]
        return min(times) if times else None

    # --- recompute -------------------------------------------------------------------------

    @property
    def busy(self) -> bool:
        """True while a job from :meth:`start_recompute` has not been finished."""
        return self._in_flight is not None

    def due(self, now: float) -> bool:
        """True when :meth:`start_recompute` would return a job."""
        return not self.busy and bool(self._due_flows(now)[0])

    def _due_flows(self, now: float) -> tuple[list[FlowState], set[Flow], str, bool]:
        """(flows to recompute, those hit by an attack, reason, full)."""
        dead = self.swarm.attacked
        hit_nodes: set[int] = set()
        recovered: set[Flow] = set()
        for f in self.flows.values():
            if f.path is not None and not dead.isdisjoint(f.path):
                hit_nodes |= dead.intersection(f.path)
                recovered.add(f.key)
        reasons = []
        if recovered:
            reasons.append(f"attack on {','.join(map(str, sorted(hit_nodes)))}")
        if self._links_due_s is not None and now >= self._links_due_s:
            reasons.append("links changed")
            return list(self.flows.values()), recovered, ", ".join(reasons), True
        new = [f for f in self.flows.values() if not f.computed]
        if new:
            reasons.append("new flow" + ("s" if len(new) > 1 else ""))
        todo = [f for f in self.flows.values() if f.key in recovered or not f.computed]
        return todo, recovered, ", ".join(reasons), False

    def start_recompute(self, now: float) -> RecomputeJob | None:
        """The recompute that is due now, or None (nothing due, or a job is in flight).

        The router counts the job as in flight until :meth:`finish_recompute` gets its
        result; only one job is in flight at a time.
        """
        if self.busy:
            return None
        todo, recovered, reason, full = self._due_flows(now)
        if full:
            self._links_due_s = None
        if not todo:
            if full:  # no flows: nothing to route, but the link change is taken in
                self._set_baseline(self.swarm.links(now))
            return None
        topo = self.swarm.topology(now)
        full = full or len(todo) == len(self.flows)  # every flow sees the current links
        if full:  # from now on, link changes are changes from what this job routes on
            self._set_baseline(topo.links)
        groups: dict[int, list[int]] = {}
        for f in todo:
            groups.setdefault(slot(f.destination), []).append(slot(f.source))
        warm = {d: self._q[SLOT_IDS[d]] for d in groups if SLOT_IDS[d] in self._q}
        job = RecomputeJob(reason, topo.delay_s, groups, warm,
                           frozenset(recovered), full, self.config)
        self._in_flight = job
        return job

    def finish_recompute(self, result: RecomputeResult, now: float) -> list[Outgoing]:
        """Install a finished job: Q-tables, paths, one new route_version, and the updates.

        Flows removed while the job ran are skipped; flows of the same destination that the
        job did not include keep their routes and are merged first, so they do not move.
        """
        job = result.job
        if job is not self._in_flight:
            raise ValueError("finish_recompute got a job this router did not start")
        self._in_flight = None
        self.route_version = (self.route_version + 1) & UINT32_MAX
        version = self.route_version
        time_usec = max(0, int(now * 1e6))
        updates: list[RouteUpdate] = []
        results: list[FlowResult] = []
        done = set(job.flows)
        for d, q in result.q.items():
            if SLOT_IDS[d] in {f.destination for f in self.flows.values()}:
                self._q[SLOT_IDS[d]] = q
        for d_idx in job.groups:
            dest = SLOT_IDS[d_idx]
            mine = [f for f in self.flows.values() if f.destination == dest]
            if not mine:
                continue
            kept = [f for f in mine if f.key not in done]
            fresh = [f for f in mine if f.key in done]
            paths = [f.path for f in kept] + [_ids(result.learned[f.key].path) for f in fresh]
            _, actual = merge_paths(paths, dest)
            old = self._tables.get(dest, {})
            new_table: dict[int, RouteUpdate] = {}
            for f, path in zip(kept, actual[:len(kept)]):
                for n in (path[:-1] if path else (f.source,)):
                    if n in old:
                        new_table[n] = old[n]
            optimum = result.optimum_s[d_idx]
            for f, path in zip(fresh, actual[len(kept):]):
                flags = FLAG_RECOVERED if f.key in job.recovered else 0
                f.path, f.computed = path, True
                f.optimal_delay_s = float(optimum[slot(f.source)])
                if path is None:
                    f.delay_s = math.inf
                    if f.source not in self.swarm.attacked and f.source not in new_table:
                        u = RouteUpdate(f.source, 0, dest, 0, 0, UNREACHABLE_DELAY_US, version,
                                        flags | FLAG_UNREACHABLE, time_usec)
                        new_table[f.source] = u
                        updates.append(u)
                else:
                    remaining = _remaining_delays_s(job.delay_s, path)
                    f.delay_s = remaining[0]
                    for k, n in enumerate(path[:-1]):
                        if n in new_table:  # the junction: the rest is already installed
                            break
                        u = RouteUpdate(n, 0, dest, path[k + 1], len(path) - 1 - k,
                                        _delay_us(remaining[k]), version, flags, time_usec)
                        new_table[n] = u
                        updates.append(u)
                learned = result.learned[f.key]
                results.append(FlowResult(f.source, f.destination, f.path, f.delay_s,
                                          f.optimal_delay_s, learned.episodes,
                                          f.key in job.recovered, learned.fallback))
                if learned.fallback:
                    self.counters["learner_fallbacks"] += 1
            self._tables[dest] = new_table
        self.counters["recomputes"] += 1
        self.state_version += 1
        report = RecomputeReport(version, job.reason, tuple(results), result.compute_s,
                                 len(updates))
        self.reports.append(report)
        logger.info("%s", report.line)
        if self._next_refresh_s is None:
            self._next_refresh_s = now + self.config.refresh_s
        if self.config.repeats and updates:
            for u in updates:
                self._repeat[(u.destination, u.target_system)] = [u, self.config.repeats]
            if self._next_repeat_s is None:
                self._next_repeat_s = now + self.config.repeat_interval_s
        return self._address(updates)

    def _set_baseline(self, links: np.ndarray) -> None:
        """Remember the link set every flow was routed on (minus attacks since)."""
        self._baseline = links.copy()
        for a in self.swarm.attacked:  # attacks that arrived while a job ran
            self._baseline[slot(a), :] = self._baseline[:, slot(a)] = False

    def recompute_now(self, now: float) -> list[Outgoing]:
        """Start, run and finish every due recompute here and now (replay and tests)."""
        out: list[Outgoing] = []
        while (job := self.start_recompute(now)) is not None:
            out += self.finish_recompute(job.run(), now)
        return out

    def abandon(self, job: RecomputeJob) -> None:
        """Forget an in-flight job that failed; its flows stay due."""
        if job is self._in_flight:
            self._in_flight = None
            if job.full:
                self._links_due_s = -math.inf  # its link change is still to be routed

    # --- views -----------------------------------------------------------------------------

    def table(self, destination: int) -> dict[int, RouteUpdate]:
        """The current entries for ``destination``: target sysid -> its last pushed update."""
        return dict(self._tables.get(destination, {}))

    def q_table(self, destination: int):
        """The learner's Q-table for ``destination`` (warm start of its next recompute), or None."""
        return self._q.get(destination)

    def q_destinations(self) -> list[int]:
        """The destinations that have a Q-table (the warm starts a restart keeps)."""
        return sorted(self._q)

    def next_hops(self, destination: int) -> dict[int, int]:
        """target sysid -> next hop for ``destination`` (0 for UNREACHABLE)."""
        return {n: u.next_hop for n, u in self._tables.get(destination, {}).items()}

    def _address(self, updates: Iterable[RouteUpdate]) -> list[Outgoing]:
        """Pair updates with their UAV's learned address; skip destroyed or unheard ones."""
        out = []
        for u in updates:
            if u.target_system in self.swarm.attacked:
                continue
            address = self.swarm.address(u.target_system)
            if address is None:
                self.counters["no_address"] += 1
                continue
            out.append(Outgoing(u, address))
        self.counters["route_updates"] += len(out)
        return out

    # --- persistence -----------------------------------------------------------------------

    def snapshot(self, q: bool = True) -> dict:
        """Flows, Q-tables, route_version, notices and the swarm's state, for a restart.

        Everything is plain JSON-able data except the values under ``"q"`` (left out when
        ``q`` is False), which are the learner's Q-tables ``{"values": ndarray, ...}`` keyed
        by destination sysid: store them with numpy (:mod:`mavroute.state` does). Only the
        newest :data:`NOTICE_PERSIST` seqs of each sender are kept.
        """
        state = {
            "route_version": self.route_version,
            "flows": [[f.source, f.destination] for f in self.flows.values()],
            "notices": {str(s): list(seqs)[-NOTICE_PERSIST:] for s, seqs in self._notices.items()},
            "swarm": self.swarm.snapshot(),
        }
        if q:
            state["q"] = {dest: {"values": np.array(t.values), "destination": t.destination,
                                 "reward": t.reward, "algorithm": t.algorithm}
                          for dest, t in self._q.items() if hasattr(t, "values")}
        return state

    def restore(self, state: dict) -> None:
        """Load a :meth:`snapshot`: flows are recomputed at once, warm-started from its Q.

        Raises ValueError, before changing anything, for a malformed state. A flow this
        configuration cannot route (e.g. its sysid is now the service's) is skipped with a
        warning, as is a Q-table of the wrong shape.
        """
        from .rl.mdp import QTable

        try:
            version = int(state.get("route_version", 0))
            flows = [(int(source), int(dest)) for source, dest in state.get("flows", ())]
            notices = {int(sender): [int(seq) for seq in seqs]
                       for sender, seqs in state.get("notices", {}).items()}
            tables = {int(dest): QTable(np.asarray(q["values"], dtype=float), int(q["destination"]),
                                        str(q["reward"]), str(q["algorithm"]))
                      for dest, q in state.get("q", {}).items()}
        except (TypeError, ValueError, KeyError, AttributeError) as exc:
            raise ValueError(f"router state: {exc!r}") from None
        if not 0 <= version <= UINT32_MAX or any(
                not 0 <= sender <= 255 or not all(0 <= q <= 0xFFFF for q in seqs)
                for sender, seqs in notices.items()):
            raise ValueError("router state: route_version, a notice sender or a seq is out "
                             "of range")
        self.swarm.restore(state.get("swarm", {}))
        self.route_version = max(self.route_version, version)
        for source, destination in flows:
            try:
                self.add_flow(source, destination)
            except ValueError as exc:
                logger.warning("saved flow skipped: %s", exc)
        for sender, seqs in notices.items():
            seen = self._notices.setdefault(sender, SeqMemory())
            for seq in seqs[-NOTICE_MEMORY:]:
                seen.add(seq)
        for dest, table in tables.items():
            if table.values.shape == (MAX_UAV_SYSID, MAX_UAV_SYSID) and is_uav_sysid(dest, self.config.sysid):
                self._q[dest] = table
            else:
                logger.warning("saved Q-table for destination %d skipped: shape %s", dest,
                               table.values.shape)
        for a in self.swarm.attacked:
            self._baseline[slot(a), :] = self._baseline[:, slot(a)] = False


def _ids(path: Sequence[int] | None) -> list[int] | None:
    """Topology indices to sysids."""
    return None if path is None else [SLOT_IDS[i] for i in path]


def _remaining_delays_s(delay_s: np.ndarray, path: Sequence[int]) -> list[float]:
    """Delay from each UAV of ``path`` (sysids) to its end along the path, eq. (6)."""
    idx = [slot(n) for n in path]
    hops = delay_s[idx[:-1], idx[1:]]
    remaining = np.concatenate([np.cumsum(hops[::-1])[::-1], [0.0]])
    return [float(x) for x in remaining]


def _delay_us(delay_s: float) -> int:
    """A delay as a uint32 count of microseconds (saturating)."""
    if not math.isfinite(delay_s):
        return UNREACHABLE_DELAY_US
    return min(UINT32_MAX - 1, max(0, round(delay_s * 1e6)))
