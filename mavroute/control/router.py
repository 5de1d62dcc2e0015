"""The flow router: events in, route updates out, sans-IO (DESIGN "Service behaviour" 5-8).

:class:`Router` dispatches to its parts: the :class:`~mavroute.control.nodes.NodeTable`
(telemetry), :class:`~mavroute.control.notices.Notices` (attack notices and their ACKs), the
:class:`~mavroute.control.flows.FlowRegistry`, the
:class:`~mavroute.control.tables.NextHopTables` and one
:class:`~mavroute.control.schedule.Schedule`. Callers (:class:`~mavroute.control.engine.Engine`,
and tests) drive it with three kinds of call, each taking ``now`` explicitly:

- :meth:`Router.receive` for every decoded event. It updates the node table, answers attack
  notices with ROUTE_ATTACK_ACK and adds or removes flows. It returns the datagrams to send.
- :meth:`Router.tick` at :meth:`Router.next_deadline_s`. It expires silent UAVs, notices link
  changes (which make a recompute due after ``debounce_s``), repeats each new update
  ``repeats`` times ``repeat_interval_s`` apart and re-sends the whole table every
  ``refresh_s``.
- :meth:`Router.start_recompute` returns a :class:`~mavroute.control.recompute.RecomputeJob`
  when one is due (:attr:`Router.wake` says when one may be). ``job.run()`` is pure, so it may
  run in a worker thread. :meth:`Router.finish_recompute` installs the result and returns the
  ROUTE_NEXT_HOP updates; :meth:`Router.complete_report` adds the optimality gap to its log
  line. :meth:`Router.recompute_now` does it all in one go.

What is recomputed, and when:

- an attack notice: at once, only the flows whose current path uses a destroyed UAV; their
  updates carry the RECOVERED flag;
- a new flow: at once, only that flow;
- a change of the link set (a UAV moved in or out of range, joined, timed out or was
  restored): every flow, ``debounce_s`` after the change was noticed. An attack is not a link
  change: the link set is compared with the routed one with the attacked UAVs cut from both
  (:func:`~mavroute.topology.clear_attacked`).

Each destination has one Q-table, shared by every flow towards it, and every recompute
warm-starts the learner from it (DESIGN: "A recompute warm-starts the learner from the previous
Q-values"). :attr:`Router.state_version` grows on every change a restart must not lose, for
:mod:`mavroute.state`; :meth:`Router.snapshot` and :meth:`Router.restore` assemble the parts'
state.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections import Counter, deque
from collections.abc import Callable, Hashable, Iterable, Set
from dataclasses import dataclass
from functools import partial

import numpy as np

from ..ids import MAX_UAV_SYSID, SERVICE_COMPID, SERVICE_SYSID, SLOT_IDS, is_uav_sysid, slot
from ..link.events import (
    ACTION_ADD,
    FLAG_RECOVERED,
    MSG_ROUTE_ATTACK_NOTICE,
    AttackNotice,
    FlowRequest,
    Heartbeat,
    HopReport,
    PositionReport,
    QueueReport,
    Refused,
    RouteUpdate,
)
from ..logutil import LogLimiter
from ..topology import clear_attacked
from .flows import DEFAULT_MAX_FLOWS, Flow, FlowRegistry, FlowState
from .measured import MeasuredDelays
from .nodes import NodeTable
from .notices import Notices
from .outgoing import Outgoing
from .prepared import DEFAULT_PREPARED_RECOVERIES, PreparedRecoveries, cost_key
from .recompute import (
    DIJKSTRA,
    DriftCheck,
    FlowResult,
    RecomputeJob,
    RecomputeReport,
    RecomputeResult,
    dijkstra_learner,
    priced_delay_s,
)
from .schedule import Schedule
from .tables import UINT32_MAX, NextHopTables, address
from .tables import address as _addressed  # for handlers whose argument is named address

logger = logging.getLogger(__name__)
ONLINE_TABLE = "online"
"""The ``algorithm`` of a saved online Q-table (``--learning online``)."""
EXPLORE_REASON = "explore"
"""The reason of a recompute that only re-pushes the flows so that some pushes explore; its
report is logged at DEBUG."""

DEFAULT_DEBOUNCE_S = 0.2
DEFAULT_REFRESH_S = 1.0
DEFAULT_REPEATS = 2
DEFAULT_REPEAT_INTERVAL_S = 0.15
DEFAULT_DRIFT_CHECK_S = 1.0
DEFAULT_DRIFT_RATIO = 0.2
DEFAULT_DRIFT_MIN_EXCESS_S = 100e-6
REPORT_MEMORY = 64
"""Recompute reports kept in :attr:`Router.reports`."""
LEARNING_MODES = ("model", "online")
"""``serve --learning``: routes learned on the model (priced by measured delays where fresh),
or Q-values learned online from the measured delays (:mod:`mavroute.rl.online`)."""
DEFAULT_EXPLORE_S = 1.0
"""With ``--learning online --explore F > 0``, the flows are re-pushed this often so that a
fraction F of the pushes can explore."""


@dataclass(frozen=True)
class RouterConfig:
    """How the router learns and how often it acts.

    ``algorithm`` is one of :data:`mavroute.rl.ALGORITHMS` or ``"dijkstra"``; ``params``,
    ``episodes``, ``seed`` and ``reward`` go to the learner unchanged.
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
    drift_check_s: float = DEFAULT_DRIFT_CHECK_S
    """How often (at most) the pushed paths are priced against the optimum while queues and
    positions change (0: never)."""
    drift_ratio: float = DEFAULT_DRIFT_RATIO
    drift_min_excess_s: float = DEFAULT_DRIFT_MIN_EXCESS_S
    """A pushed path has drifted when it costs more than the optimum by more than
    ``max(drift_min_excess_s, drift_ratio * optimum)`` beyond what it did when installed."""
    learning: str = "model"
    """One of :data:`LEARNING_MODES`. "online" replaces ``algorithm`` by the online learner
    and the drift check by its own trigger (a greedy next hop on a pushed path changed)."""
    explore: float = 0.0
    """Online only: the most fraction of pushes that may take a non-greedy next hop."""
    online_params: object | None = None
    """Online only: a :class:`mavroute.rl.online.OnlineParams` (None: its defaults with
    ``explore``)."""
    prepared_recoveries: int = DEFAULT_PREPARED_RECOVERIES
    """Relays whose recovery may be learned before an attack on them (0: none;
    :mod:`mavroute.control.prepared`)."""

    def __post_init__(self):
        if self.learning not in LEARNING_MODES:
            raise ValueError(f"unknown learning {self.learning!r}; choose from "
                             f"{', '.join(LEARNING_MODES)}")
        if not 0 <= self.explore <= 1:
            raise ValueError(f"explore must be in [0, 1], got {self.explore}")
        from ..rl import ALGORITHMS

        if self.algorithm not in (*ALGORITHMS, DIJKSTRA):
            raise ValueError(f"unknown algorithm {self.algorithm!r}; choose from "
                             f"{', '.join((*ALGORITHMS, DIJKSTRA))}")
        for name in ("debounce_s", "refresh_s", "repeat_interval_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("drift_check_s", "drift_ratio", "drift_min_excess_s"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.repeats < 0 or self.max_flows < 1:
            raise ValueError(f"repeats must be >= 0 and max_flows >= 1, got {self.repeats} "
                             f"and {self.max_flows}")


class Router:
    """Flows, per-destination Q-tables and next-hop tables over a :class:`NodeTable`.

    Parameters
    ----------
    nodes : NodeTable
    config : RouterConfig
    flows : iterable of (source, destination)
        Flows to route from the start (``--flow S:D``).
    learn : callable, optional
        The learner, with the signature of :func:`mavroute.rl.learn_route` (the default);
        the router binds ``config``'s algorithm, params, episodes, seed and reward.
    wall_clock : callable, optional
        UNIX seconds, read once per recompute for the floor of route_version
        (:func:`~mavroute.control.tables.version_floor`); None: versions start at 1.

    Attributes
    ----------
    nodes : NodeTable
    flows : dict
        (source, destination) -> :class:`~mavroute.control.flows.FlowState`, in the order
        they were added.
    counters : collections.Counter
        Notices by result, flows added/removed/refused, recomputes, updates sent, refreshes,
        repeats, UAVs timed out, learner fallbacks, messages with no known address.
    reports : collections.deque
        The last :data:`REPORT_MEMORY` :class:`RecomputeReport`, newest last.
    state_version : int
        Grows on every change a restart must not lose: an attack or restore, a notice
        remembered for DUPLICATE, a flow added or removed, a recompute (new Q-values).
    schedule : Schedule
        Every deadline, and :attr:`Schedule.wake`.
    """

    def __init__(self, nodes: NodeTable, config: RouterConfig = RouterConfig(),
                 flows: Iterable[Flow] = (), learn: Callable | None = None,
                 wall_clock: Callable[[], float] | None = None):
        self.nodes = nodes
        self._wall_clock = wall_clock
        self.config = config
        self.counters: Counter[str] = Counter()
        self.reports: deque[RecomputeReport] = deque(maxlen=REPORT_MEMORY)
        self.tables = NextHopTables()
        self.registry = FlowRegistry(config.sysid, self.tables, config.max_flows)
        self.flows: dict[Flow, FlowState] = self.registry.flows
        self.notices = Notices(nodes, config.signing_required, self.counters)
        online = config.learning == "online"
        self.schedule = Schedule(config.debounce_s, config.refresh_s, config.repeat_interval_s,
                                 config.link_check_s or config.debounce_s / 2,
                                 drift_check_s=0.0 if online else config.drift_check_s)
        self.state_version = 0
        self.measured = MeasuredDelays()
        """The measured hop delays (ROUTE_HOP_REPORT): they price the model's links."""
        self.online = None
        """The online learner (``learning="online"``), else None."""
        if online:
            from ..rl.online import OnlineParams, OnlineQ

            params = config.online_params or OnlineParams(explore=config.explore)
            self.online = OnlineQ(params, seed=config.seed)
        self._learned_due_s: float | None = None
        """Online: when a recompute for a changed greedy next hop is due."""
        self._learned_reason = ""
        self._learned_last_s = -math.inf
        """Online: when the last full recompute started (the trigger waits drift_check_s)."""
        self._next_explore_s = -math.inf
        self._online_links: np.ndarray | None = None
        """Online: the links of the last installed job (attacked UAVs cut), where a learned
        change may send (the link set changing makes a full recompute anyway)."""
        self._paths: tuple[tuple[int, int], dict[int, list[list[int]]]] | None = None
        """((route_version, flows), destination -> pushed paths), for the traces."""
        self._learn = self._bind_learner(learn)
        # the built-in offline learners take after_episode; the online one has side effects
        # (counters, exploration draws), so it is never rerun after a budget stop
        self._interruptible = learn is None and self.online is None
        self._q: dict[int, object] = {}  # destination sysid -> Q-table
        self._routed_links = np.zeros((MAX_UAV_SYSID, MAX_UAV_SYSID), dtype=bool)
        """The link set every flow was routed on (attacked UAVs cut as they were then)."""
        self._cut_since: set[int] = set()
        """UAVs attacked since: cut from the routed link set too, so that an attack is not a
        link change and a restore is one."""
        self._intact: tuple[tuple[int, int], np.ndarray] | None = None
        """(delay-inputs key, intact delay matrix) of the last job, reused while it holds."""
        self.prepared = PreparedRecoveries(config.prepared_recoveries, config.drift_check_s / 2,
                                           config.drift_ratio, config.drift_min_excess_s)
        """Recoveries learned before the notice, for the current route version."""
        self._warnings = LogLimiter(logger)
        self._handlers = {
            PositionReport: self._on_position, Heartbeat: self._on_heartbeat,
            QueueReport: self._on_queue, AttackNotice: self._on_notice,
            FlowRequest: self._on_flow, Refused: self._on_refused, HopReport: self._on_hop_report,
        }
        for source, destination in flows:
            self.add_flow(source, destination)

    def _bind_learner(self, learn: Callable | None):
        cfg = self.config
        if self.online is not None:
            return self.online.route
        if learn is None:
            if cfg.algorithm == DIJKSTRA:
                return dijkstra_learner
            from ..rl import learn_route as learn
        return partial(learn, algorithm=cfg.algorithm, params=cfg.params,
                       episodes=cfg.episodes, seed=cfg.seed, reward=cfg.reward)

    @property
    def route_version(self) -> int:
        """Version of the last recompute (0 before the first)."""
        return self.tables.route_version

    @property
    def link_check_s(self) -> float:
        """Least time between two comparisons of the link set with the routed one."""
        return self.schedule.link_check_s

    @property
    def wake(self) -> bool:
        """True when a recompute may be due now (an attack, a new flow, a passed debounce)."""
        return self.schedule.wake

    # --- events ----------------------------------------------------------------------------

    def receive(self, event, address: Hashable, now: float) -> list[Outgoing]:
        """Apply one decoded event from ``address``; returns the ACKs to send.

        Route updates are not sent from here: a recompute made due by the event raises
        :attr:`wake` and is started with :meth:`start_recompute` (the caller decides where it
        runs).
        """
        handler = self._handlers.get(type(event))
        if handler is None:
            return []  # ROUTE_NEXT_HOP, ROUTE_ATTACK_ACK: traffic among UAVs, not for us
        return handler(event, address, now)

    def _on_position(self, event, address, now) -> list[Outgoing]:
        self.nodes.observe_position(event, address, now)
        return []

    def _on_heartbeat(self, event, address, now) -> list[Outgoing]:
        self.nodes.observe(event.sysid, address, now)
        return []

    def _on_queue(self, event, address, now) -> list[Outgoing]:
        self.nodes.observe_queue(event, address, now)
        return []

    def _on_hop_report(self, report: HopReport, address, now) -> list[Outgoing]:
        """ROUTE_HOP_REPORT: a measured hop delay (:mod:`~mavroute.control.measured`); the
        online learner learns from it (:mod:`mavroute.rl.online`)."""
        if not self.nodes.observe(report.sysid, address, now):
            self.measured.drops["hop_unknown_uav"] += 1
            return []
        wall_s = None if self._wall_clock is None else self._wall_clock()
        hop = self.measured.observe(report, self.nodes, now, wall_s)
        if hop is None:
            return []
        self.counters["hop_reports"] += 1
        if self.online is not None and not hop.lost:
            self._learn_online(hop, now)
        return []

    def _learn_online(self, hop, now: float) -> None:
        """One online update from an accepted report; a recompute is made due (after the
        debounce) when a greedy next hop on a pushed path now differs from the pushed one."""
        dest = SLOT_IDS[hop.destination]
        pushed = self.tables.next_hops(dest)
        x, y, d = hop.sender, hop.next_hop, hop.destination
        a_next = pushed.get(SLOT_IDS[y]) if y != d else None
        upstream = self._upstream(dest, SLOT_IDS[x], SLOT_IDS[y])
        if self.online.observe(x, y, d, hop.delay_s, None if not a_next else slot(a_next),
                               upstream) is None:
            return
        if self._learned_due_s is not None:
            return
        allowed = self._online_links
        if allowed is None:
            return
        cfg = self.config
        for u in {x, *(u for u, _, _ in upstream)}:
            was = pushed.get(SLOT_IDS[u])
            if not was:
                continue
            best = self.online.better(d, u, slot(was), allowed[u], cfg.drift_min_excess_s,
                                      cfg.drift_ratio)
            if best is not None:
                # after the debounce, and at most once per drift_check_s (as the drift check)
                self._learned_due_s = max(now + cfg.debounce_s,
                                          self._learned_last_s + cfg.drift_check_s)
                self._learned_reason = (f"learned: {SLOT_IDS[u]} now sends to {SLOT_IDS[best]} "
                                        f"for {dest} (was {was})")
                return

    def _upstream(self, dest: int, x: int, y: int) -> list[tuple[int, int, int]]:
        """(u, v, k) in slots: the pairs k hops before x on the pushed paths to ``dest`` that
        take x -> y, each once with its nearest k (the trace of :mod:`mavroute.rl.online`)."""
        key = (self.route_version, len(self.flows))
        if self._paths is None or self._paths[0] != key:
            paths: dict[int, list[list[int]]] = {}
            for f in self.flows.values():
                if (p := f.path) is not None:
                    paths.setdefault(f.destination, []).append(p)
            self._paths = (key, paths)
        nearest: dict[tuple[int, int], int] = {}
        for path in self._paths[1].get(dest, ()):
            for at in range(1, len(path) - 1):
                if path[at] == x and path[at + 1] == y:
                    for k in range(1, at + 1):
                        pair = (slot(path[at - k]), slot(path[at - k + 1]))
                        nearest[pair] = min(nearest.get(pair, k), k)
        return [(u, v, k) for (u, v), k in nearest.items()]

    def _on_notice(self, notice: AttackNotice, address, now) -> list[Outgoing]:
        outcome = self.notices.receive(notice, address, now)
        if outcome.remembered:
            self.state_version += 1
        if outcome.attacked is not None:
            self._cut_since.add(outcome.attacked)
            self.schedule.wake = True
        return outcome.replies

    def _on_refused(self, event: Refused, address, now) -> list[Outgoing]:
        """A notice or flow refused by signing (see :meth:`Notices.refused` for notices)."""
        if event.msgid == MSG_ROUTE_ATTACK_NOTICE:
            return self.notices.refused(event, address, now)
        self.counters["flows_refused"] += 1
        self._warnings.log(logging.WARNING, ("refused flow", event.reason), now,
                           "ROUTE_FLOW (61503) from sysid %d refused: %s", event.sysid,
                           event.reason)
        return []

    def _on_flow(self, request: FlowRequest, address, now) -> list[Outgoing]:
        self.nodes.observe(request.sysid, address, now)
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
        return _addressed(self.tables.take_unsent(), self.nodes, self.counters)  # withdrawals

    # --- flows -----------------------------------------------------------------------------

    def check_flow(self, source: int, destination: int) -> None:
        """Raise ValueError naming the problem when source -> destination cannot be a flow."""
        self.registry.check(source, destination)

    def add_flow(self, source: int, destination: int) -> bool:
        """Start routing source -> destination (computed at the next recompute, at once).

        Returns False when the flow already exists. Raises ValueError for an invalid flow and
        when ``max_flows`` flows are routed already.
        """
        if not self.registry.add(source, destination):
            return False
        self.state_version += 1
        self.counters["flows_added"] += 1
        self.schedule.wake = True
        return True

    def remove_flow(self, source: int, destination: int) -> bool:
        """Stop routing source -> destination. Returns False when there was no such flow.

        The other flows to the destination keep their routes. The entries only this flow
        used are withdrawn: a ROUTE_FLOW remove answers with the withdrawals at once, a call
        here leaves them to the next :meth:`tick`. When no flow to the destination is left,
        its Q-table is dropped.
        """
        if not self.registry.remove(source, destination):
            return False
        self.state_version += 1
        self.counters["flows_removed"] += 1
        if not self.registry.to(destination):
            self._q.pop(destination, None)
            if self.online is not None:
                self.online.forget(slot(destination))
        return True

    # --- timers ----------------------------------------------------------------------------

    def tick(self, now: float) -> list[Outgoing]:
        """Expire silent UAVs, notice link changes, and re-send the table when it is time."""
        for sysid in self.nodes.expire(now):
            self.counters["timeouts"] += 1
            logger.info("uav %d silent for over %.1f s: it leaves the graph (a fault)",
                        sysid, self.nodes.node_timeout_s)
        schedule = self.schedule
        if schedule.link_check_due(now, self.nodes.version) and self._links_changed(now):
            schedule.links_changed(now + self.config.debounce_s)
        schedule.fire_debounce(now)
        self.measured.expire(now)
        if not self.busy and schedule.drift_due(now, self.cost_version) and self._priced():
            schedule.drift_requested = schedule.wake = True
        if self.online is not None:
            self._online_due(now)
        out = address(self.tables.take_unsent(), self.nodes, self.counters)  # flows removed
        if schedule.refresh_due(now):
            self.tables.clear_repeats()  # the refresh re-sends every entry anyway
            return out + self.refresh(now)
        if schedule.repeat_due(now):
            due = self.tables.due_repeats()
            schedule.next_repeat_s = (now + self.config.repeat_interval_s
                                      if self.tables.repeats_left() else None)
            self.counters["repeats"] += len(due)
            return out + address(due, self.nodes, self.counters)
        return out

    def _online_due(self, now: float) -> None:
        """Online: raise :attr:`wake` when a learned change's debounce passed, or when an
        exploring re-push is due (:meth:`_explore_due_s`)."""
        explore_s = self._explore_due_s()
        if self._learned_due_s is None and explore_s is not None and now >= explore_s:
            self._next_explore_s = now + DEFAULT_EXPLORE_S
            self._learned_due_s, self._learned_reason = now, EXPLORE_REASON
        if self._learned_due_s is not None and now >= self._learned_due_s:
            self.schedule.wake = True

    def _explore_due_s(self) -> float | None:
        """When the next exploring re-push is due: every :data:`DEFAULT_EXPLORE_S` with
        ``explore`` > 0 while some flow has a pushed path; None otherwise (nothing to explore
        from, so no deadline)."""
        if self.config.explore <= 0 or next(self._pushed_paths(), None) is None:
            return None
        return self._next_explore_s

    @property
    def cost_version(self) -> int:
        """Grows when what prices the links changes: the node table's costs (fixes, live set,
        queues) or the measured hop delays."""
        return self.nodes.cost_version + self.measured.version

    def _links_changed(self, now: float) -> bool:
        """True when the link set differs from the routed one, attacks since aside."""
        routed = self._routed_links
        if self._cut_since:
            routed = clear_attacked(routed.copy(), [slot(a) for a in self._cut_since])
        return not np.array_equal(self.nodes.links(now), routed)

    def _routed_on(self, now: float) -> None:
        """From now on, link changes are changes from the link set at ``now``."""
        self._routed_links = self.nodes.links(now)
        self._cut_since = set()

    def refresh(self, now: float | None = None) -> list[Outgoing]:
        """Re-send every current entry as it was pushed (same version and flags), and the
        pending withdrawals.

        With ``now``, UAVs out of the graph at ``now`` (silent for longer than the node
        timeout, e.g. a flow's source that timed out) are left out, and so are destroyed
        ones; their withdrawals wait until they are back.
        """
        self.counters["refreshes"] += 1
        held = None
        if now is not None:
            live, attacked = set(self.nodes.live_sysids(now)), self.nodes.attacked
            held = lambda target: target in attacked or target not in live  # noqa: E731
        return address(self.tables.updates(held), self.nodes, self.counters)

    def next_deadline_s(self) -> float | None:
        """The earliest time :meth:`tick` has work (None: none). Cheap: a few comparisons."""
        at = self.schedule.next_deadline_s(self.nodes.version, self.nodes.next_expiry_s(),
                                           self.cost_version if self.flows else None)
        stale = self.measured.next_deadline_s()
        if stale is not None and (at is None or stale < at):
            at = stale
        if self.online is not None and self.flows:
            due = self._learned_due_s
            if due is None:
                due = self._explore_due_s()
            if due is not None and (at is None or due < at):
                at = due
        return at

    def deadline_key(self) -> tuple:
        """Changes whenever an event can have moved :meth:`next_deadline_s` (the node table,
        the measured delays, a learned change): a caller may keep the deadline while it holds."""
        return (self.nodes.version, self.measured.version, self.measured.next_deadline_s(),
                self._learned_due_s)

    def _priced(self) -> dict[Flow, list[int]]:
        """The flows with a pushed path, and the path: what a drift check prices."""
        return dict(self._pushed_paths())

    def _pushed_paths(self):
        """(flow, pushed path) of each flow that has one, lazily (the first one is cheap)."""
        return ((f.key, path) for f in self.flows.values()
                if f.computed and (path := f.path) is not None)

    def path_delay_s(self, flow: Flow, now: float) -> float:
        """The delay of ``flow``'s pushed path on the swarm as it is at ``now`` (positions,
        queues, attacks), eq. (6); ``inf`` when it has none or a hop has no link.

        Builds the delay matrix of the live UAVs (on the caller's thread): for views and the
        replay summary, not for the per-packet path.
        """
        state = self.flows.get(flow)
        path = None if state is None else state.path
        if path is None:
            return math.inf
        delay = priced_delay_s(self.nodes.delay_inputs(now), self.measured.costs(now))
        idx = [slot(n) for n in path]
        return float(delay[idx[:-1], idx[1:]].sum())

    # --- recompute -------------------------------------------------------------------------

    @property
    def busy(self) -> bool:
        """True while a job from :meth:`start_recompute` has not been finished."""
        return self.schedule.in_flight is not None

    def due(self, now: float) -> bool:
        """True when :meth:`start_recompute` would return a job."""
        return not self.busy and bool(self._due_flows(now)[0])

    def _due_flows(self, now: float, dead: Set[int] | None = None
                   ) -> tuple[list[FlowState], set[Flow], str, bool]:
        """(flows to recompute, those hit by an attack, reason, full), with ``dead`` the
        attacked UAVs (default: the node table's; a prepared recovery adds its relay)."""
        if dead is None:
            dead = self.nodes.attacked
        hit_nodes: set[int] = set()
        recovered: set[Flow] = set()
        flows = list(self.flows.values())
        for f in flows:
            path = f.path
            if path is not None and not dead.isdisjoint(path):
                hit_nodes |= dead.intersection(path)
                recovered.add(f.key)
        reasons = []
        if recovered:
            reasons.append(f"attack on {','.join(map(str, sorted(hit_nodes)))}")
        if self.schedule.debounce_passed(now):
            reasons.append("links changed")
            return flows, recovered, ", ".join(reasons), True
        if self._learned_due_s is not None and now >= self._learned_due_s and flows:
            reasons.append(self._learned_reason)
            return flows, recovered, ", ".join(reasons), True
        new = [f for f in flows if not f.computed]
        if new:
            reasons.append("new flow" + ("s" if len(new) > 1 else ""))
        todo = [f for f in flows if f.key in recovered or not f.computed]
        return todo, recovered, ", ".join(reasons), False

    def start_recompute(self, now: float) -> RecomputeJob | None:
        """The recompute that is due now, or None (nothing due, or a job is in flight).

        The router counts the job as in flight until :meth:`finish_recompute` gets its
        result; only one job is in flight at a time. This clears :attr:`wake` unless a job
        is in flight (then the caller asks again once it is finished).
        """
        schedule = self.schedule
        if self.busy:
            return None
        schedule.wake = False
        todo, recovered, reason, full = self._due_flows(now)
        if full:
            schedule.links_taken()
        if not todo:
            if full:  # no flows: nothing to route, but the link change is taken in
                self._routed_on(now)
            if schedule.drift_requested:
                return self._start_drift_check(now)
            return None
        full = full or len(todo) == len(self.flows)  # every flow sees the current links
        if full:  # from now on, link changes are changes from what this job routes on
            self._routed_on(now)
            schedule.drift_checked(now, self.cost_version)  # every flow sees the current costs
            self._learned_due_s, self._learned_last_s = None, now
        return self._start_job(now, todo, recovered, reason, full)

    def _start_drift_check(self, now: float) -> RecomputeJob | None:
        """A job that prices every pushed path and re-learns every flow if one drifted."""
        cfg = self.config
        self.schedule.drift_checked(now, self.cost_version)
        priced = self._priced()
        if not priced:
            return None
        excess = {}
        for key in priced:
            f = self.flows[key]
            gap = f.delay_s - f.optimal_delay_s
            excess[key] = gap if math.isfinite(gap) and gap > 0 else 0.0
        self.counters["drift_checks"] += 1
        drift = DriftCheck(priced, excess, cfg.drift_ratio, cfg.drift_min_excess_s)
        return self._start_job(now, list(self.flows.values()), set(), "drift check", False, drift)

    def _start_job(self, now: float, todo: list[FlowState], recovered: set[Flow], reason: str,
                   full: bool, drift: DriftCheck | None = None) -> RecomputeJob:
        job = self._build_job(now, todo, recovered, reason, full, drift)
        self.schedule.in_flight = job
        return job

    def _build_job(self, now: float, todo: list[FlowState], recovered: set[Flow], reason: str,
                   full: bool, drift: DriftCheck | None = None, inputs=None) -> RecomputeJob:
        """The job for ``todo`` on ``inputs`` (default: the node table at ``now``)."""
        if inputs is None:
            inputs = self.nodes.delay_inputs(now)  # the geometry goes with it when cached
        groups: dict[int, list[int]] = {}
        for f in todo:
            groups.setdefault(slot(f.destination), []).append(slot(f.source))
        if self.online is not None:  # copies: the job may run in a thread while reports learn
            warm = {d: t for d in groups if (t := self.online.table(d)) is not None}
        else:
            warm = {d: self._q[SLOT_IDS[d]] for d in groups if SLOT_IDS[d] in self._q}
        intact = self._intact[1] if self._intact and self._intact[0] == inputs.key else None
        learn = self._learn
        if self.online is not None and recovered:  # a recovery from an attack never explores
            learn = partial(self.online.route, explore=False)
        return RecomputeJob(reason, inputs, groups, warm, frozenset(recovered), full,
                            learn, intact, drift, self._interruptible,
                            measured=self.measured.costs(now))

    # --- recoveries prepared before the notice (mavroute.control.prepared) -----------------

    def next_preparation(self, now: float) -> RecomputeJob | None:
        """The recovery job an attack on one more relay alone would start now, to run before
        any notice; None when there is none to prepare: a job is due or in flight, the
        learner is the online one or an injected one (it may keep state), or every relay was
        tried in this round (:class:`~mavroute.control.prepared.PreparedRecoveries`). Fixes
        that moved since the last job do not stop it: the job builds its geometry where it
        runs, and the result is re-priced when it is used.

        Relays are the UAVs inside pushed paths (an endpoint of another flow too: a notice
        can name it), in order of the flows they carry, most first, then sysid.
        """
        if (self.prepared.limit <= 0 or not self._interruptible or not self.flows
                or self.busy or self.schedule.wake or self._intact is None or self.due(now)):
            return None
        inputs = self.nodes.delay_inputs(now)
        carried: Counter[int] = Counter()
        for _, path in self._pushed_paths():
            carried.update(path[1:-1])
        relays = sorted(carried, key=lambda n: (-carried[n], n))
        costs = cost_key(inputs, self.measured.costs(now))
        target = self.prepared.next_target(self._prepared_basis(), relays, costs, now)
        if target is None:
            return None
        todo, recovered, reason, _ = self._due_flows(now, self.nodes.attacked | {target})
        attacked = tuple(sorted({*inputs.attacked_slots, slot(target)}))
        inputs = dataclasses.replace(inputs, attacked_slots=attacked)
        return self._build_job(now, todo, recovered, reason, len(todo) == len(self.flows),
                               inputs=inputs)

    def keep_prepared(self, job: RecomputeJob, result: RecomputeResult, now: float) -> bool:
        """Keep the result of a job from :meth:`next_preparation`, finished at ``now``;
        False when a job was installed since (it is dropped)."""
        kept = self.prepared.keep(job, result, self._prepared_basis(), now)
        if kept:
            self.counters["recoveries_prepared"] += 1
        return kept

    def _prepared_basis(self) -> tuple:
        """What every job starts from now: its flows' paths and Q-tables (the route version)."""
        return (self.route_version,)

    def take_prepared(self, job: RecomputeJob, now: float) -> RecomputeResult | None:
        """The prepared result of the job just started at ``now``, if one has its structure
        and is within the drift band on the job's costs (then the job need not run); every
        prepared result is dropped either way."""
        result, refused = self.prepared.take(job, now)
        if refused:
            self.counters["recoveries_prepared_refused"] += 1
        if result is not None:
            self.counters["recoveries_from_prepared"] += 1
            if not result.prepared_exact:
                self.counters["recoveries_from_prepared_on_older_costs"] += 1
        return result

    def finish_recompute(self, result: RecomputeResult, now: float) -> list[Outgoing]:
        """Install a finished job: Q-tables, paths, one new route_version, and the updates.

        Flows removed while the job ran are skipped; flows of the same destination that the
        job did not include keep their routes and are merged first, so they do not move. The
        report goes to :attr:`reports` at once; its log line waits for the optimality gap
        (:meth:`complete_report`) unless the result already has it.
        """
        job = result.job
        if job is not self.schedule.in_flight:
            raise ValueError("finish_recompute got a job this router did not start")
        self.schedule.in_flight = None
        self._intact = (result.intact_key or job.inputs.key, result.intact_delay_s)
        self.nodes.adopt_geometry(job.inputs.key[0], job.inputs.link_geometry())
        if not result.drifted:  # a drift check that found every pushed path close enough
            if self.schedule.drift_requested or self._due_flows(now)[0]:
                self.schedule.wake = True
            return []
        if result.reason is not None:
            self.counters["drift_recomputes"] += 1
        version = self.tables.next_version(None if self._wall_clock is None
                                           else self._wall_clock())
        time_usec = max(0, int(now * 1e6))
        updates: list[RouteUpdate] = []
        results: list[FlowResult] = []
        done = set(job.flows)
        destinations = {f.destination for f in self.flows.values()}
        for d, q in result.q.items():
            if SLOT_IDS[d] in destinations:
                if self.online is not None:
                    self.online.adopt(d, q)  # the primed entries; what reports learned meanwhile stays
                    self._online_links = np.isfinite(result.delay_s)
                else:
                    self._q[SLOT_IDS[d]] = q
        attacked = self.nodes.attacked
        for d_idx in job.groups:
            dest = SLOT_IDS[d_idx]
            mine = self.registry.to(dest)
            if not mine:
                continue
            kept = [f.source for f in mine if f.key not in done]
            fresh = [f for f in mine if f.key in done]
            new, routes = self.tables.install(
                dest, kept, [(f.source, result.learned[f.key].path,
                              FLAG_RECOVERED if f.key in job.recovered else 0) for f in fresh],
                result.delay_s, attacked, time_usec)
            updates += new
            for f, (path, delay_s) in zip(fresh, routes):
                f.computed, f.delay_s, f.optimal_delay_s = True, delay_s, math.inf
                learned = result.learned[f.key]
                results.append(FlowResult(f.source, f.destination, path, delay_s, None,
                                          learned.episodes, f.key in job.recovered,
                                          learned.fallback))
                if learned.fallback:
                    self.counters["learner_fallbacks"] += 1
        self.counters["recomputes"] += 1
        self.state_version += 1
        report = RecomputeReport(version, result.reason or job.reason, tuple(results),
                                 result.compute_s, len(updates), result.prepared_age_s,
                                 result.prepared_exact)
        self.reports.append(report)
        result.report = report
        if result.optimum_s is not None:
            self.complete_report(result)
        self.schedule.installed(now, bool(self.config.repeats and updates))
        if self.config.repeats:
            self.tables.repeat(updates, self.config.repeats)
        return address(updates, self.nodes, self.counters)

    def complete_report(self, result: RecomputeResult) -> RecomputeReport | None:
        """Add the optimality gap to the report of an installed ``result`` and log its line
        (None for a drift check that installed nothing).

        Measures the optimum first when ``result`` has none (:meth:`RecomputeResult.
        measure_optimum`, which a caller may run elsewhere beforehand).
        """
        report = result.report
        if report is None and not result.drifted:
            return None  # a drift check that found no drift: nothing was installed or reported
        if report is None:
            raise ValueError("complete_report got a result that was never installed")
        optimum = result.measure_optimum()
        flows = []
        for r in report.flows:
            optimal_s = float(optimum[slot(r.destination)][slot(r.source)])
            flows.append(dataclasses.replace(r, optimal_delay_s=optimal_s))
            state = self.flows.get((r.source, r.destination))
            if state is not None and self.route_version == report.route_version:
                state.optimal_delay_s = optimal_s
        complete = dataclasses.replace(report, flows=tuple(flows))
        for k in range(len(self.reports) - 1, -1, -1):
            if self.reports[k] is report:
                self.reports[k] = complete
                break
        result.report = complete
        # an exploring re-push comes about once a second: not a line each at INFO
        logger.log(logging.DEBUG if complete.reason == EXPLORE_REASON else logging.INFO,
                   "%s", complete.line)
        return complete

    def recompute_now(self, now: float) -> list[Outgoing]:
        """Start, run and finish every due recompute here and now (replay and tests)."""
        out: list[Outgoing] = []
        while (job := self.start_recompute(now)) is not None:
            result = self.take_prepared(job, now) or job.run()
            result.measure_optimum()
            out += self.finish_recompute(result, now)
        return out

    def abandon(self, job: RecomputeJob) -> None:
        """Forget an in-flight job that failed; its flows stay due."""
        if job is self.schedule.in_flight:
            self.schedule.in_flight = None
            self.schedule.wake = True
            if job.full:
                self.schedule.links_changed(-math.inf)  # its link change is still to be routed

    # --- views -----------------------------------------------------------------------------

    def table(self, destination: int) -> dict[int, RouteUpdate]:
        """The current entries for ``destination``: target sysid -> its last pushed update."""
        return self.tables.table(destination)

    def next_hops(self, destination: int) -> dict[int, int]:
        """target sysid -> next hop for ``destination`` (0 for UNREACHABLE)."""
        return self.tables.next_hops(destination)

    def q_table(self, destination: int):
        """The learner's Q-table for ``destination`` (warm start of its next recompute), or None."""
        return self._q.get(destination)

    def q_destinations(self) -> list[int]:
        """The destinations that have a Q-table (the warm starts a restart keeps)."""
        if self.online is not None:
            return sorted(SLOT_IDS[d] for d in self.online.q)
        return sorted(self._q)

    @property
    def q_version(self) -> tuple[int, int]:
        """Changes whenever a Q-table may have: a recompute, or (online) a learned report."""
        online = 0 if self.online is None else self.online.counters["online_updates"]
        return self.route_version, online

    # --- persistence -----------------------------------------------------------------------

    def snapshot(self, q: bool = True) -> dict:
        """Flows, Q-tables, route_version, notices and the node table's state, for a restart.

        Everything is plain JSON-able data except the values under ``"q"`` (left out when
        ``q`` is False), which are the learner's Q-tables ``{"values": ndarray, ...}`` keyed
        by destination sysid: store them with numpy (:mod:`mavroute.state` does). Only the
        newest :data:`~mavroute.control.notices.NOTICE_PERSIST` seqs of each sender are kept.
        """
        state = {
            "route_version": self.route_version,
            "flows": [[f.source, f.destination] for f in self.flows.values()],
            "notices": self.notices.snapshot(),
            "swarm": self.nodes.snapshot(),
        }
        if q and self.online is not None:  # the learned entries; the rest are primed again
            state["q"] = {SLOT_IDS[d]: {"values": self.online.table(d), "destination": d,
                                        "reward": "objective", "algorithm": ONLINE_TABLE}
                          for d in self.online.q}
        elif q:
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
        from ..rl.mdp import QTable

        try:
            version = int(state.get("route_version", 0))
            flows = [(int(source), int(dest)) for source, dest in state.get("flows", ())]
            notices = Notices.parse(state.get("notices", {}))
            tables = {int(dest): QTable(np.asarray(q["values"], dtype=float), int(q["destination"]),
                                        str(q["reward"]), str(q["algorithm"]))
                      for dest, q in state.get("q", {}).items()}
        except (TypeError, ValueError, KeyError, AttributeError) as exc:
            raise ValueError(f"router state: {exc!r}") from None
        if not 0 <= version <= UINT32_MAX:
            raise ValueError("router state: route_version is out of range")
        self.nodes.restore(state.get("swarm", {}))
        self.tables.route_version = max(self.tables.route_version, version)
        for source, destination in flows:
            try:
                self.add_flow(source, destination)
            except ValueError as exc:
                logger.warning("saved flow skipped: %s", exc)
        self.notices.restore(notices)
        for dest, table in tables.items():
            if table.values.shape != (MAX_UAV_SYSID, MAX_UAV_SYSID) or \
                    not is_uav_sysid(dest, self.config.sysid):
                logger.warning("saved Q-table for destination %d skipped: shape %s", dest,
                               table.values.shape)
            elif (table.algorithm == ONLINE_TABLE) != (self.online is not None):
                logger.warning("saved Q-table for destination %d skipped: learned %s, and "
                               "this service learns %s", dest,
                               "online" if table.algorithm == ONLINE_TABLE else "from the model",
                               "online" if self.online is not None else "from the model")
            elif self.online is not None:
                try:
                    self.online.restore(slot(dest), table.values)
                except ValueError as exc:
                    logger.warning("saved Q-table for destination %d skipped: %s", dest, exc)
            else:
                self._q[dest] = table
