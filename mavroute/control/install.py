"""Installing a finished recompute: its paths into the next-hop tables and the flows, its report.

:class:`Installer` turns a :class:`~mavroute.control.recompute.RecomputeResult` into one new
route_version: the ROUTE_NEXT_HOP updates of the flows the job learned (flows of the same
destination that the job left out keep their routes and are merged first, so they do not
move), each flow's delay, and a :class:`~mavroute.control.recompute.RecomputeReport`. The
report's log line waits for the optimality gap (:meth:`Installer.complete_report`), which the
service measures after the updates are sent.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections import Counter, deque
from collections.abc import Callable

from ..ids import SLOT_IDS, slot
from ..link.events import FLAG_RECOVERED, RouteUpdate
from .config import REPORT_MEMORY
from .online_trigger import EXPLORE_REASON
from .outgoing import Outgoing
from .recompute import FlowResult, RecomputeReport, RecomputeResult
from .splits import Splits, hop_marginal_s
from .tables import address

logger = logging.getLogger("mavroute.control.router")


def path_cost_s(delay_s, path: list[int]) -> float:
    """The delay of ``path`` (sysids) on the matrix ``delay_s``, eq. (6)."""
    idx = [slot(n) for n in path]
    return float(delay_s[idx[:-1], idx[1:]].sum())


def beats_by_band(new_s: float, pushed_s: float, ratio: float, floor_s: float) -> bool:
    """True when a path of delay ``new_s`` is worth moving a flow to from one of ``pushed_s``:
    it costs less by more than ``max(floor_s, ratio * new_s)`` (the drift band), or the
    pushed one is broken (``inf``).

    >>> beats_by_band(1.0, 1.3, 0.2, 1e-5), beats_by_band(1.0, 1.1, 0.2, 1e-5)
    (True, False)
    >>> beats_by_band(1.0, float("inf"), 0.2, 1e-5)
    True
    """
    if not math.isfinite(pushed_s):
        return True
    return pushed_s - new_s > max(floor_s, ratio * new_s)


class Installer:
    """Installs results into the tables and flows; keeps the last reports.

    Parameters
    ----------
    tables : NextHopTables
    registry : FlowRegistry
    nodes : NodeTable
        The attacked set and where each UAV is (its address).
    schedule : Schedule
        Told of every install (the refresh and the repeats start).
    qstore : QStore
    trigger : OnlineTrigger or None
    repeats : int
        Re-sends of each new update, ``repeat_interval_s`` apart, while it is current.
    counters : collections.Counter
        The router's (``recomputes``, ``drift_recomputes``, ``learner_fallbacks``,
        ``refreshes``, ``repeats``, ``rebalances``, messages with no known address).
    splits : Splits, optional
        Multipath (``--paths`` above 1): an install keeps each UAV's weights where its next
        hops stay; weight steps follow (:meth:`step`, :meth:`step_due`, :meth:`rebalance`).
    load_version : callable
        Grows when a queue or a measured hop delay changed: the load a weight step reacts to.
    changed : callable
        Called when a weight step pushed (a new route_version: state a restart keeps).
    band : (ratio, floor_s)
        The drift band (``drift_ratio``, ``drift_min_excess_s``): a learned path replaces a
        flow's pushed one only when it costs less by more than the band
        (:func:`beats_by_band`); (inf, inf) never, None always (the online learner's pushes).

    Attributes
    ----------
    reports : collections.deque
        The last :data:`~mavroute.control.config.REPORT_MEMORY` reports, newest last.
    """

    def __init__(self, tables, registry, nodes, schedule, qstore, trigger, repeats: int,
                 counters: Counter, splits: Splits | None = None,
                 load_version: Callable[[], int] = lambda: 0,
                 changed: Callable[[], None] = lambda: None,
                 band: tuple[float, float] | None = None):
        self._band = band
        self._splits = splits if splits is not None and splits.enabled else None
        self._load_version, self._changed = load_version, changed
        self._basis = None
        """(delay matrix, its inputs, load version) of the last install or drift check: what
        the next weight step prices while the load has not moved since."""
        self._moving = False
        """The weights moved at the last step, or a tree was installed since: step again."""
        self._step_s = -math.inf
        """When the last weight step was taken or asked for."""
        self._tables = tables
        self._registry = registry
        self._nodes = nodes
        self._schedule = schedule
        self._qstore = qstore
        self._trigger = trigger
        self._repeats = repeats
        self._counters = counters
        self.reports: deque[RecomputeReport] = deque(maxlen=REPORT_MEMORY)
        self._logged: deque[RecomputeReport] = deque(maxlen=REPORT_MEMORY)
        """Reports completed and logged already (a second call returns them as they are)."""

    def install(self, result: RecomputeResult, wall_s: float | None, now: float
                ) -> list[Outgoing]:
        """Install ``result`` as one new route_version (``wall_s``: the floor of its number,
        None: none): its Q-tables, paths and report; returns its updates, addressed. Flows
        removed while the job ran are skipped."""
        destinations = {f.destination for f in self._registry.flows.values()}
        learned = {d: q for d, q in result.q.items() if SLOT_IDS[d] in destinations}
        online = self._qstore.adopt(learned)
        if self._trigger is not None:
            self._trigger.installed(online, result.delay_s)
        updates = self._install(result, self._nodes.attacked, wall_s, now)
        if self._splits is not None:  # a new tree: its weights step next, on its delays
            self._basis = (result.delay_s, result.job.inputs, self._load_version())
            self._moving, self._step_s = True, now
        return self._pushed(updates, now)

    def _pushed(self, updates: list, now: float) -> list[Outgoing]:
        """Start the refresh and the repeats of ``updates``; the updates, addressed."""
        self._schedule.installed(now, bool(self._repeats and updates))
        if self._repeats:
            self._tables.repeat(updates, self._repeats)
        return address(updates, self._nodes, self._counters)

    def rebalance(self, result: RecomputeResult, now: float) -> list[Outgoing]:
        """A drift check that re-routed nothing: a weight step on its delays (:meth:`step`)."""
        if self._splits is None:
            return []
        self._basis = (result.delay_s, result.job.inputs, self._load_version())
        return self._step(now)

    def step(self, now: float) -> list[Outgoing]:
        """The weight step due at ``now`` while the weights move and the load has not moved
        since the delays of the last install or drift check (else :meth:`step_due` asks for a
        drift check), on those delays; the updates it pushes."""
        basis = self._basis
        if self._splits is None or not self._moving or basis is None or \
                basis[2] != self._load_version() or now < self._step_s + self._every_s:
            return []
        return self._step(now)

    def step_due(self, now: float) -> bool:
        """True when the load moved since the last install or drift check and a weight step
        is due: the router asks for a drift check (off the event loop), and :meth:`rebalance`
        steps on its delays. Apart from the planner's own drift checks, which come only when
        a path could have left the drift band: the weights follow smaller changes."""
        basis = self._basis
        if self._splits is None or basis is None or basis[2] == self._load_version() or \
                now < self._step_s + self._every_s or self._every_s <= 0:
            return False
        self._step_s = now
        return True

    def next_step_s(self) -> float | None:
        """When :meth:`step` or :meth:`step_due` next has work (None: none)."""
        basis = self._basis
        if self._splits is None or basis is None or self._every_s <= 0 or \
                not (self._moving or basis[2] != self._load_version()):
            return None
        return self._step_s + self._every_s

    @property
    def _every_s(self) -> float:
        return self._schedule.drift_check_s

    def _step(self, now: float) -> list[Outgoing]:
        """One Gallager step of every destination's weights on the basis's hop delays
        (:class:`~mavroute.control.splits.Splits`). When a weight moved, the entries that
        changed are pushed at one new route_version and another step is due after
        ``drift_check_s`` even if nothing changes (the weights go on moving until the
        marginal delays are equal); else nothing is pushed."""
        splits, (delay_s, inputs, _) = self._splits, self._basis
        self._moving, self._step_s = False, now
        if not self._registry.flows:
            return []
        marginal = hop_marginal_s(delay_s, inputs)
        moved = []
        for destination in dict.fromkeys(f.destination for f in self._registry.flows.values()):
            sources = [f.source for f in self._registry.to(destination)]
            tree = self._tables.tree(destination, sources)
            plan = splits.plan(destination, tree, delay_s, marginal)
            if splits.moved(plan, tree):
                moved.append((destination, sources, plan))
        if not moved:
            return []
        version = self._tables.next_version()
        time_usec = max(0, int(now * 1e6))
        updates = []
        for destination, sources, plan in moved:
            new, _ = self._tables.install(
                destination, sources, [], delay_s, self._nodes.attacked, time_usec, now,
                lambda tree, old, plan=plan: splits.spread(plan, tree, old, version, time_usec))
            updates += new
        self._counters["rebalances"] += 1
        self._moving = True
        self._changed()
        return self._pushed(updates, now)

    def _spread(self, destination: int, result: RecomputeResult, version: int, time_usec: int):
        """The multipath ``spread`` of a destination's install (None: single path): the new
        tree's sets, with the weights its UAVs had (the drift checks step them)."""
        splits = self._splits
        if splits is None:
            return None

        def spread(tree, old):
            plan = splits.plan(destination, tree, result.delay_s, None)
            return splits.spread(plan, tree, old, version, time_usec)

        return spread

    def resend(self, now: float) -> list[Outgoing]:
        """The withdrawals of entries drained by ``now``
        (:meth:`~mavroute.control.tables.NextHopTables.expire_drained`), then the re-sends due:
        the refresh of every entry, else the due repeats of new updates."""
        schedule, tables = self._schedule, self._tables
        drained = address(tables.expire_drained(now), self._nodes, self._counters)
        if schedule.refresh_due(now):
            tables.clear_repeats()  # the refresh re-sends every entry anyway
            return drained + self.refresh(now)
        if schedule.repeat_due(now):
            due = tables.due_repeats()
            schedule.repeated(now, tables.repeats_left())
            self._counters["repeats"] += len(due)
            return drained + address(due, self._nodes, self._counters)
        return drained

    def refresh(self, now: float | None = None) -> list[Outgoing]:
        """Re-send every current entry as it was pushed (same version and flags), and the
        pending withdrawals.

        With ``now``, UAVs out of the graph at ``now`` (silent for longer than the node
        timeout, e.g. a flow's source that timed out) are left out, and so are destroyed
        ones; their withdrawals wait until they are back.
        """
        self._counters["refreshes"] += 1
        held = None
        if now is not None:
            nodes = self._nodes
            live, attacked = set(nodes.live_sysids(now)), nodes.attacked
            held = lambda target: target in attacked or target not in live  # noqa: E731
        return address(self._tables.updates(held), self._nodes, self._counters)

    def _install(self, result: RecomputeResult, attacked, wall_s: float | None, now: float
                 ) -> list[RouteUpdate]:
        job, counters = result.job, self._counters
        if result.reason is not None:
            counters["drift_recomputes"] += 1
        version = self._tables.next_version(wall_s)
        time_usec = max(0, int(now * 1e6))
        updates: list[RouteUpdate] = []
        results: list[FlowResult] = []
        done = set(result.learned)  # a drift check learns only its most drifted flow
        installed: set[int] = set()
        if job.keep_intact and self._band is not None:  # a link change moves broken paths
            done = {key for key in done if not self._holds(key, result.delay_s)}
        for d_idx in job.groups:
            mine = self._registry.to(SLOT_IDS[d_idx])
            kept = [f.source for f in mine if f.key not in done]
            fresh = [f for f in mine if f.key in done]
            if not fresh:
                continue
            installed.add(SLOT_IDS[d_idx])
            new, routes = self._tables.install(
                SLOT_IDS[d_idx], kept,
                [(f.source, self._moved_path(f, result.learned[f.key].path, result.delay_s),
                  FLAG_RECOVERED if f.key in job.recovered else 0) for f in fresh],
                result.delay_s, attacked, time_usec, now,
                self._spread(SLOT_IDS[d_idx], result, version, time_usec))
            updates += new
            for f, (path, delay_s) in zip(fresh, routes):
                f.computed, f.delay_s, f.optimal_delay_s = True, delay_s, math.inf
                learned = result.learned[f.key]
                results.append(FlowResult(f.source, f.destination, path, delay_s, None,
                                          learned.episodes, f.key in job.recovered,
                                          learned.fallback))
                if learned.fallback:
                    counters["learner_fallbacks"] += 1
        for destination in self._tables.destinations():  # a link no route needed went
            if destination not in installed and self._tables.unlinked_hop(destination,
                                                                          result.delay_s):
                updates += self._repair(destination, result, attacked, version, time_usec, now)
        counters["recomputes"] += 1
        report = RecomputeReport(version, result.reason or job.reason, tuple(results),
                                 result.compute_s, len(updates), result.prepared_age_s,
                                 result.prepared_exact)
        self.reports.append(report)
        result.report = report
        if result.optimum_s is not None:
            self.complete_report(result)
        return updates

    def _repair(self, destination: int, result: RecomputeResult, attacked, version: int,
                time_usec: int, now: float) -> list[RouteUpdate]:
        """Install ``destination`` again with every flow kept: an entry off its routes (a
        draining UAV's, a multipath UAV's or hop) lost its link, and the flows' paths did not,
        so no fresh flow installed it. Its draining UAVs point into the tree again and its
        next-hop sets are drawn again on ``result``'s delays. Counted in ``lost_link_repairs``."""
        self._counters["lost_link_repairs"] += 1
        kept = [f.source for f in self._registry.to(destination)]
        new, _ = self._tables.install(destination, kept, [], result.delay_s, attacked,
                                      time_usec, now,
                                      self._spread(destination, result, version, time_usec))
        return new

    def _holds(self, key, delay_s) -> bool:
        """True when flow ``key``'s pushed path has every link on ``delay_s`` (finite): a
        link change leaves it where it is, and its cost is the drift checks' to judge."""
        path = self._tables.path(*key)
        return path is not None and math.isfinite(path_cost_s(delay_s, path))

    def _moved_path(self, flow, learned: list[int] | None, delay_s) -> list[int] | None:
        """The path ``flow`` is installed on: ``learned``, unless the flow's pushed path
        still holds on ``delay_s`` and ``learned`` does not beat it by the band (then the
        pushed one: a re-learn of a learner with a gap must not move a flow for nothing)."""
        pushed = self._tables.path(flow.source, flow.destination)
        if self._band is None or learned is None or pushed is None or pushed == learned:
            return learned
        if beats_by_band(path_cost_s(delay_s, learned), path_cost_s(delay_s, pushed),
                         *self._band):
            return learned
        self._counters["moves_held"] += 1
        return pushed

    def complete_report(self, result: RecomputeResult) -> RecomputeReport | None:
        """Add the optimality gap to the report of an installed ``result`` and log its line
        (None for a drift check that installed nothing).

        Measures the optimum first when ``result`` has none (:meth:`RecomputeResult.
        measure_optimum`, which a caller may run elsewhere beforehand). A report completed
        already (its result brought the optimum to the install) is returned as it is, and
        not logged again.
        """
        report = result.report
        if report is None and not result.drifted:
            return None  # a drift check that found no drift: nothing was installed or reported
        if report is None:
            raise ValueError("complete_report got a result that was never installed")
        if any(done is report for done in self._logged):
            return report
        optimum = result.measure_optimum()
        flows = []
        current = self._tables.route_version == report.route_version
        for r in report.flows:
            optimal_s = float(optimum[slot(r.destination)][slot(r.source)])
            flows.append(dataclasses.replace(r, optimal_delay_s=optimal_s))
            state = self._registry.flows.get((r.source, r.destination))
            if state is not None and current:
                state.optimal_delay_s = optimal_s
        complete = dataclasses.replace(report, flows=tuple(flows))
        for k in range(len(self.reports) - 1, -1, -1):
            if self.reports[k] is report:
                self.reports[k] = complete
                break
        result.report = complete
        self._logged.append(complete)
        # an exploring re-push comes about once a second: not a line each at INFO
        logger.log(logging.DEBUG if complete.reason == EXPLORE_REASON else logging.INFO,
                   "%s", complete.line)
        return complete
