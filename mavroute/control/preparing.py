"""The router's part for recoveries prepared before the notice (:mod:`~mavroute.control.prepared`).

:class:`Preparations` decides when a preparation may run (nothing due or in flight, a job
installed, a built-in learner), picks the relay through
:class:`~mavroute.control.prepared.PreparedRecoveries`, builds its job with the planner, and
owns the round's deadline: a driver that asked for preparations may ask again half a round
later (the costs may have moved since, which starts a new round), and
:meth:`Preparations.next_deadline_s` says when.
"""

from __future__ import annotations

import dataclasses
from collections import Counter

from ..ids import slot
from .prepared import PreparedRecoveries, cost_key
from .recompute import RecomputeJob, RecomputeResult


class Preparations:
    """Prepared recoveries: a new route version starts a new round of them.

    Parameters
    ----------
    prepared : PreparedRecoveries
    planner : Planner
    nodes : NodeTable
    measured : MeasuredDelays
    tables : NextHopTables
    flows : dict
        The router's flows.
    schedule : Schedule
    counters : collections.Counter
        The router's (``recoveries_prepared``, ``recoveries_from_prepared``,
        ``recoveries_from_prepared_on_older_costs``, ``recoveries_prepared_refused``).
    """

    def __init__(self, prepared: PreparedRecoveries, planner, nodes, measured, tables, flows,
                 schedule, counters: Counter):
        self._flows = flows
        self.prepared = prepared
        self._planner = planner
        self._nodes = nodes
        self._measured = measured
        self._tables = tables
        self._schedule = schedule
        self._counters = counters
        self._asked_s: float | None = None
        """When a driver last asked for a preparation (None: not since :meth:`due`)."""

    def basis(self) -> tuple:
        """What every job starts from now: its flows' paths and Q-tables (the route version);
        a new one starts a new round (:meth:`PreparedRecoveries.next_target`)."""
        return (self._tables.route_version,)

    def next_job(self, now: float) -> RecomputeJob | None:
        """The recovery job an attack on one more relay alone would start now, to run before
        any notice; None when there is none to prepare: a job is due or in flight, the
        learner is the online one or an injected one (it may keep state), or every relay was
        tried in this round (:class:`~mavroute.control.prepared.PreparedRecoveries`). Fixes
        that moved since the last job do not stop it: the job builds its geometry where it
        runs, and the result is re-priced when it is used.

        Relays are the UAVs inside pushed paths (an endpoint of another flow too: a notice
        can name it), in order of the flows they carry, most first, then sysid.
        """
        self._asked_s = now
        return self._next_job(now, self._flows)

    def _next_job(self, now: float, flows: dict) -> RecomputeJob | None:
        planner, schedule = self._planner, self._schedule
        if (self.prepared.limit <= 0 or not planner.interruptible or not flows
                or schedule.busy or schedule.wake or planner.intact is None
                or planner.due_flows(now)[0]):
            return None
        inputs = self._nodes.delay_inputs(now)
        carried: Counter[int] = Counter()
        for _, path in planner.pushed_paths():
            carried.update(path[1:-1])
        relays = sorted(carried, key=lambda n: (-carried[n], n))
        costs = cost_key(inputs, self._measured.costs(now))
        target = self.prepared.next_target(self.basis(), relays, costs, now)
        if target is None:
            return None
        todo, recovered, reason, _ = planner.due_flows(now, self._nodes.attacked | {target})
        attacked = tuple(sorted({*inputs.attacked_slots, slot(target)}))
        inputs = dataclasses.replace(inputs, attacked_slots=attacked)
        return planner.build_job(now, todo, recovered, reason, len(todo) == len(flows),
                                 inputs=inputs)

    def keep(self, job: RecomputeJob, result: RecomputeResult, now: float) -> bool:
        """Keep the result of a job from :meth:`next_job`, finished at ``now``, also when a
        job was installed since (it is re-priced when used); False when nothing is kept."""
        kept = self.prepared.keep(job, result, now)
        if kept:
            self._counters["recoveries_prepared"] += 1
        return kept

    def take(self, job: RecomputeJob, now: float) -> RecomputeResult | None:
        """The prepared result of the job just started at ``now``, if one has its structure
        and is within the drift band on the job's costs (then the job need not run); a job
        that recovers from an attack drops every prepared result either way."""
        result, refused = self.prepared.take(job, now)
        if refused:
            self._counters["recoveries_prepared_refused"] += 1
        if result is not None:
            self._counters["recoveries_from_prepared"] += 1
            if not result.prepared_exact:
                self._counters["recoveries_from_prepared_on_older_costs"] += 1
        return result

    def due(self, now: float) -> bool:
        """True (once) when the driver should ask again: half a round after it last asked
        (the costs may have moved: a new round; or a preparation failed and the rest of the
        round waits)."""
        at = self.next_deadline_s()
        if at is None or now < at:
            return False
        self._asked_s = None
        return True

    def next_deadline_s(self) -> float | None:
        """When to ask again for a preparation (None: no driver asks, or the round never
        repeats)."""
        again_s = self.prepared.round_s / 2
        if self._asked_s is None or again_s <= 0 or self.prepared.limit <= 0:
            return None
        return self._asked_s + again_s
