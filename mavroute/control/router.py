"""The flow router: events in, route updates out, sans-IO.

:class:`Router` dispatches each decoded event through its handler table and composes parts,
each owning its state, its verbs and its deadline: the
:class:`~mavroute.control.nodes.NodeTable` (telemetry; timeouts),
:class:`~mavroute.control.notices.Notices` (attack notices, ACKs),
:class:`~mavroute.control.measured.MeasuredDelays` (hop reports; staleness), the
:class:`~mavroute.control.flows.FlowRegistry`, the :class:`~mavroute.control.tables.NextHopTables`,
the :class:`~mavroute.control.schedule.Schedule` (link check, debounce, repeats, refresh, drift
check, the job in flight), the :class:`~mavroute.control.plan.Planner` (what is due and its
job), the :class:`~mavroute.control.install.Installer` (a result into tables, flows and
reports; ``--paths``' weight steps over the :class:`~mavroute.control.splits.Splits`), the
:class:`~mavroute.control.qstore.QStore` (a Q-table per destination), online the
:class:`~mavroute.control.online_trigger.OnlineTrigger` (its learned deadline), and the
:class:`~mavroute.control.preparing.Preparations` (recoveries prepared before the notice).

Every call takes ``now``: :meth:`Router.receive` per event (returns the replies),
:meth:`Router.tick` at :meth:`Router.next_deadline_s` (the earliest deadline of every part),
:meth:`Router.start_recompute` when :attr:`Router.wake` says a job may be due (``job.run()`` is
pure: a worker thread may run it), then :meth:`Router.finish_recompute` and
:meth:`Router.complete_report`; :meth:`Router.recompute_now` does it all at once.
:attr:`Router.state_version` grows on every change a restart must not lose.
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Callable, Hashable, Iterable

from ..link.events import (MSG_ROUTE_ATTACK_NOTICE, AttackNotice, FlowRequest, GpsReport,
                           Heartbeat, HopReport, PositionReport, QueueReport, Refused)
from . import persist
from . import schedule as requests
from .config import DEFAULT_EXPLORE_S, LEARNING_MODES, RouterConfig  # noqa: F401 - re-exported
from .flow_requests import FlowRequests
from .flows import Flow, FlowRegistry, FlowState
from .install import Installer
from .measured import MeasuredDelays
from .nodes import NodeTable
from .notices import Notices
from .online_trigger import EXPLORE_REASON, OnlineTrigger  # noqa: F401 - re-exported
from .outgoing import Outgoing
from .plan import Planner
from .prepared import PreparedRecoveries
from .preparing import Preparations
from .qstore import ONLINE_TABLE, QStore  # noqa: F401 - re-exported
from .recompute import RecomputeJob, RecomputeReport, RecomputeResult
from .schedule import Schedule
from .selfload import ForwardRates
from .splits import Splits
from .tables import NextHopTables, address

logger = logging.getLogger(__name__)


def _earliest(*deadlines: float | None) -> float | None:
    return min((d for d in deadlines if d is not None), default=None)


class Router:
    """Flows, per-destination Q-tables and next-hop tables over a :class:`NodeTable`.

    ``flows`` are routed from the start (``--flow S:D``); ``learn`` is the learner, with the
    signature of :func:`mavroute.rl.learn_route` (the default), bound to ``config``'s
    algorithm, params, episodes, seed and reward; ``wall_clock`` gives UNIX seconds once per
    recompute for the floor of route_version (None: versions start at 1).

    Attributes: ``nodes``, ``flows`` ((source, destination) -> FlowState, in the order
    added), ``counters`` (notices by result, flows added/removed/refused, recomputes,
    updates sent, refreshes, repeats, timeouts, learner fallbacks, messages with no known
    address), ``reports`` (the last :data:`REPORT_MEMORY` reports, newest last),
    ``state_version`` and the parts named in the module docstring.
    """

    def __init__(self, nodes: NodeTable, config: RouterConfig = RouterConfig(),
                 flows: Iterable[Flow] = (), learn: Callable | None = None,
                 wall_clock: Callable[[], float] | None = None):
        self.nodes, self.config, self._wall_clock = nodes, config, wall_clock
        self.counters: Counter[str] = Counter()
        self.tables = NextHopTables(self.counters)
        self.registry = FlowRegistry(config.sysid, self.tables, config.max_flows)
        self.flows: dict[Flow, FlowState] = self.registry.flows
        self.notices = Notices(nodes, config.signing_required, self.counters)
        self.measured = MeasuredDelays()
        self.rates = ForwardRates()
        """The packets per second each UAV forwards, from the accepted hop reports."""
        online = None
        if config.learning == "online":
            from ..rl.online import OnlineParams, OnlineQ

            online = OnlineQ(config.online_params or OnlineParams(explore=config.explore),
                             seed=config.seed)
        self.online = online
        """The online learner (``learning="online"``), else None."""
        self.schedule = Schedule(config.debounce_s, config.refresh_s, config.repeat_interval_s,
                                 config.link_check_s or config.debounce_s / 2,
                                 drift_check_s=0.0 if online else config.drift_check_s)
        self.state_version = 0
        self.trigger = None if online is None else OnlineTrigger(online, config, self.tables,
                                                                 self.flows, self.measured)
        self.qstore = QStore(online, config.sysid)
        self.planner = Planner(config, nodes, self.measured, self.flows, self.schedule,
                               self.qstore, self.trigger, self.counters, learn,
                               rates=self.rates, hops=self.tables.hops)
        self.splits = Splits(config.paths, self.counters)
        self.installer = Installer(self.tables, self.registry, nodes, self.schedule, self.qstore,
                                   self.trigger, config.repeats, self.counters, self.splits,
                                   lambda: nodes.queue_version + self.measured.version,
                                   self._changed,
                                   None if online else (config.drift_ratio,
                                                        config.drift_min_excess_s))
        self.prepared = PreparedRecoveries(config.prepare, config.drift_check_s / 2,
                                           config.drift_ratio, config.drift_min_excess_s)
        self.preparations = Preparations(self.prepared, self.planner, nodes, self.measured,
                                         self.tables, self.flows, self.schedule, self.counters)
        self.flow_requests = FlowRequests(self.registry, self.qstore, self.schedule, nodes,
                                          self.tables, self.counters, config.signing_required,
                                          self._changed)
        self._handlers = {
            PositionReport: nodes.observe_position, Heartbeat: self._on_heartbeat,
            QueueReport: self._on_queue, AttackNotice: self._on_notice,
            FlowRequest: self.flow_requests.on_request, Refused: self._on_refused,
            HopReport: self._on_hop_report, GpsReport: nodes.observe_accuracy,
        }
        # the parts' verbs, under the names callers use
        self.check_flow, self.add_flow = self.registry.check, self.flow_requests.add
        self.remove_flow = self.flow_requests.remove
        self.table, self.next_hops = self.tables.table, self.tables.next_hops
        self.q_table, self.q_destinations = self.qstore.table, self.qstore.destinations
        self.refresh, self.complete_report = self.installer.refresh, self.installer.complete_report
        self.path_delay_s = self.planner.path_delay_s
        self.next_preparation = self.preparations.next_job
        self.preparation_due = self.preparations.due
        self.keep_prepared, self.take_prepared = self.preparations.keep, self.preparations.take
        self.abandon = self.schedule.job_abandoned  # a failed job's flows stay due
        for source, destination in flows:
            self.add_flow(source, destination)

    route_version = property(lambda self: self.tables.route_version,
                             doc="Version of the last recompute (0 before the first).")
    link_check_s = property(lambda self: self.schedule.link_check_s,
                            doc="Least time between two comparisons of the link set.")
    wake = property(lambda self: self.schedule.wake,
                    doc="True when a recompute may be due now (:meth:`start_recompute`).")
    busy = property(lambda self: self.schedule.busy,
                    doc="True while a job from :meth:`start_recompute` is not finished.")
    in_flight = property(lambda self: self.schedule.in_flight,
                         doc="The job from :meth:`start_recompute` not finished yet, or None.")
    cost_version = property(lambda self: self.planner.cost_version,
                            doc="Grows when what prices the links changes.")
    reports = property(lambda self: self.installer.reports,
                       doc="The last recompute reports, newest last.")

    # --- events ----------------------------------------------------------------------------

    def receive(self, event, address: Hashable, now: float) -> list[Outgoing]:
        """Apply one decoded event from ``address``; returns the replies (ACKs, withdrawals).
        A recompute made due raises :attr:`wake` instead."""
        handler = self._handlers.get(type(event))
        if handler is None:
            return []  # ROUTE_NEXT_HOP, ROUTE_ATTACK_ACK: traffic among UAVs, not for us
        return handler(event, address, now) or []  # the node table's handlers return None

    def _on_heartbeat(self, event, address, now) -> None:
        self.nodes.observe_telemetry(event.sysid, address, now)

    def _on_queue(self, event, address, now) -> None:
        """QUEUE_STATUS: the node table's; online, a far move re-pushes (the trigger's)."""
        old = self.nodes.observe_queue(event, address, now)
        if old is not None and self.trigger is not None:
            self.trigger.queue_moved(event.sysid, old, self.nodes.node(event.sysid).queue_packets,
                                     now)

    def _on_hop_report(self, report: HopReport, address, now) -> list[Outgoing]:
        """A measured hop delay (:mod:`~mavroute.control.measured`); online, the trigger
        learns from it."""
        if not self.nodes.observe(report.sysid, address, now):
            self.measured.drops["hop_unknown_uav"] += 1
            return []
        wall_s = None if self._wall_clock is None else self._wall_clock()
        hop = self.measured.observe(report, self.nodes, now, wall_s)
        if hop is not None:
            self.counters["hop_reports"] += 1
            self.rates.observe(hop.sender, hop.next_hop, hop.destination, now)
            if self.trigger is not None:
                self.trigger.observe(hop, now)
        return []

    def _on_notice(self, notice: AttackNotice, address, now) -> list[Outgoing]:
        outcome = self.notices.receive(notice, address, now)
        if outcome.remembered:
            self.state_version += 1
        if outcome.attacked is not None:
            self.planner.attacked(outcome.attacked)
            self.schedule.request(requests.ATTACK)
        return outcome.replies

    def _on_refused(self, event: Refused, address, now) -> list[Outgoing]:
        """A notice or flow refused by signing (see :meth:`Notices.refused` for notices)."""
        if event.msgid == MSG_ROUTE_ATTACK_NOTICE:
            return self.notices.refused(event, address, now)
        self.flow_requests.on_refused(event, now)
        return []

    def _changed(self) -> None:
        self.state_version += 1

    # --- timers ----------------------------------------------------------------------------

    def tick(self, now: float) -> list[Outgoing]:
        """Expire silent UAVs, notice link changes, and re-send the table when it is time."""
        for sysid in self.nodes.expire(now):
            self.counters["timeouts"] += 1
            logger.info("uav %d silent for over %.1f s: it leaves the graph (a fault)",
                        sysid, self.nodes.node_timeout_s)
        schedule = self.schedule
        if schedule.link_check_due(now, self.nodes.version) and self.planner.links_changed(now):
            schedule.links_changed(now + self.config.debounce_s)
        schedule.fire_debounce(now)
        self.measured.expire(now)
        if not self.busy and schedule.drift_due(now, self.cost_version) and \
                next(self.planner.pushed_paths(), None) is not None and \
                self.planner.cost_moved(now):
            schedule.request(requests.DRIFT)
        if not self.busy and self.installer.step_due(now):  # --paths: the load moved
            schedule.request(requests.DRIFT)
        if self.trigger is not None and self.trigger.tick(now):
            schedule.request(requests.LEARNED)
        out = address(self.tables.take_unsent(), self.nodes, self.counters)  # flows removed
        out += self.installer.resend(now)
        return out + ([] if self.busy else self.installer.step(now))  # --paths: weights move

    def next_deadline_s(self) -> float | None:
        """The earliest deadline of every part (None: none), as aioquic's ``get_timer()``."""
        return _earliest(
            self.schedule.next_deadline_s(self.nodes.version, self.nodes.next_expiry_s(),
                                          self.cost_version if self.flows else None),
            self.measured.next_deadline_s(),
            None if self.trigger is None else self.trigger.next_deadline_s(),
            self.preparations.next_deadline_s(), self.tables.next_drain_s(),
            self.installer.next_step_s())

    def deadline_key(self) -> tuple:
        """Changes whenever an event can have moved :meth:`next_deadline_s` (the node table,
        the measured delays, a learned change): a caller may keep the deadline while it holds."""
        return (self.nodes.version, self.measured.version, self.measured.next_deadline_s(),
                None if self.trigger is None else self.trigger.due_s, self.tables.next_drain_s(),
                self.installer.next_step_s())

    # --- recompute -------------------------------------------------------------------------

    def due(self, now: float) -> bool:
        """True when :meth:`start_recompute` would return a job."""
        return not self.busy and bool(self.planner.due_flows(now)[0])

    def start_recompute(self, now: float) -> RecomputeJob | None:
        """The recompute due now, or None (nothing due, or a job is in flight: ask again once
        it is finished). Clears :attr:`wake` unless a job is in flight."""
        if not self.schedule.poll():
            return None
        job = self.planner.next_job(now)
        if job is not None:
            self.schedule.job_started(job)
        return job

    def finish_recompute(self, result: RecomputeResult, now: float) -> list[Outgoing]:
        """Install a finished job (:class:`~mavroute.control.install.Installer`): Q-tables,
        paths, one new route_version; returns the updates."""
        job = result.job
        self.schedule.job_finished(job)
        self.planner.finished(result, now)
        if not result.drifted:  # a drift check that found every pushed path close enough
            if self.schedule.drift_requested or self.planner.due_flows(now)[0]:
                self.schedule.request(requests.RETRY)
            return self.installer.rebalance(result, now)  # --paths: a weight step
        wall_s = None if self._wall_clock is None else self._wall_clock()
        self.state_version += 1
        return self.installer.install(result, wall_s, now)

    def recompute_now(self, now: float) -> list[Outgoing]:
        """Start, run and finish every due recompute here and now (replay and tests)."""
        out: list[Outgoing] = []
        while (job := self.start_recompute(now)) is not None:
            result = self.take_prepared(job, now) or job.run()
            result.measure_optimum()
            out += self.finish_recompute(result, now)
        return out

    # --- views and persistence -------------------------------------------------------------

    @property
    def q_version(self) -> tuple[int, int]:
        """Changes whenever a Q-table may have: a recompute, or (online) a learned report."""
        return self.qstore.version(self.route_version)

    def snapshot(self, q: bool = True) -> dict:
        """The state a restart needs (:func:`~mavroute.control.persist.snapshot`)."""
        return persist.snapshot(self, q)

    def restore(self, state: dict) -> None:
        """Load a :meth:`snapshot` (:func:`~mavroute.control.persist.restore`); ValueError,
        before changing anything, for a malformed state."""
        persist.restore(self, state)
