"""Where the service runs a recompute job: on its event loop within a CPU budget, or in the
worker thread. Sans-IO: a pure function of the job and the budget.

A small job (at most :data:`INLINE_MAX_FLOWS` flows, a built-in learner that can be stopped
between episodes, not a drift check) runs on the event loop within :data:`INLINE_BUDGET_S` of
CPU time, which spares the two thread hand-offs on the way to the recovered routes; past the
budget it is stopped and run again in the worker. A small job whose fixes moved since the last
job goes to the worker at once: building the geometry and the delay matrix would take most of
the budget on the loop.
"""

from __future__ import annotations

from .recompute import RecomputeJob

INLINE_MAX_FLOWS = 4
"""A recompute of at most this many flows (an attack usually cuts one or two) is small."""
INLINE_BUDGET_S = 0.005
"""CPU time a small recompute (a built-in learner, not a drift check) may take on the event
loop before it moves to the worker thread (0: never on the loop)."""
INLINE, WORKER, NEW_GEOMETRY = "inline", "worker", "worker: new geometry"
"""Where :func:`job_placement` runs a recompute job."""


def job_placement(job: RecomputeJob, inline_budget_s: float, worker: bool) -> str:
    """Where the service runs ``job``: :data:`INLINE` (on the event loop, within
    ``inline_budget_s`` of CPU, then in the worker if over it), or in the worker thread at
    once: :data:`NEW_GEOMETRY` for a small job whose fixes moved since the last job (it would
    build the geometry and the delay matrix, most of the budget, on the loop) and
    :data:`WORKER` for the rest (many flows, a drift check, a learner that cannot be stopped
    between episodes), and for every job when there is no worker thread (the service then
    runs it where it is, unbudgeted)."""
    small = (worker and inline_budget_s > 0 and job.interruptible
             and len(job.flows) <= INLINE_MAX_FLOWS and job.drift is None)
    if not small:
        return WORKER
    return NEW_GEOMETRY if job.inputs.geometry is None else INLINE
