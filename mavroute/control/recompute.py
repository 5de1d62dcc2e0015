"""The recompute job: learn the routes of some flows on one snapshot of the swarm.

A :class:`RecomputeJob` holds copies of everything it needs (the delay inputs, the warm-start
Q-tables, the learner), so :meth:`RecomputeJob.run` touches no router state and may run in a
worker thread while ingestion goes on. It builds the delay matrix there too (eq. (5), on the
live UAVs only, or masks the intact matrix of the previous job when the geometry and queues
did not change), and builds the sparse graph once, when a Dijkstra is first needed.

The learner is injected: any callable with the signature of :func:`mavroute.rl.learn_route`
(:class:`Learner`); :func:`dijkstra_learner` routes by Dijkstra instead (a baseline). A learned
path that is not a valid loop-free path to the destination (the budget ran out) is replaced by
Dijkstra's and flagged as a fallback.

A job may be given a budget (:meth:`RecomputeJob.run` with ``budget_s``): it then raises
:class:`OverBudget` as soon as it has used more CPU time than that, checked after every flow
and, with a learner that takes ``after_episode`` (``interruptible``), after every episode. The
service uses it to run a small job on its event loop and move one that turns out large to its
worker thread.

With ``--self-load mm1`` (:mod:`mavroute.control.selfload`) each flow is learned on the delay
matrix priced for the load the flows placed before it will create, its own rate moved off its
pushed path; the result's ``delay_s`` stays the matrix as the swarm reported it.

The optimality gap of the log line needs one more Dijkstra per destination; it is measured
apart (:meth:`RecomputeResult.measure_optimum`), so the service can send the new routes first.

A job may first be a drift check (:class:`DriftCheck`): queues and positions change the delays
without changing the link set, so the router periodically asks whether a pushed path now costs
more than the optimum by more than a threshold. The check builds the delay matrix and runs one
Dijkstra per destination, in the job (off the event loop); when no flow drifted the result
learns nothing (:attr:`RecomputeResult.drifted` False) and the router installs nothing.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from ..ids import SLOT_IDS, slot
from ..optimum import DelayGraph, is_valid_path, optimal_route, optimality_gap
from ..text import plural
from ..topology import clear_attacked
from .nodes import DelayInputs
from .selfload import LoadPrice

logger = logging.getLogger("mavroute.control.router")

DIJKSTRA = "dijkstra"
"""``algorithm`` value that routes by Dijkstra instead of learning (a baseline)."""

Flow = tuple[int, int]


class OverBudget(Exception):
    """A job ran out of its budget (:meth:`RecomputeJob.run`); nothing of it was kept."""


class Learner(Protocol):
    """What the router calls to learn one route (the signature of
    :func:`mavroute.rl.learn_route` with the settings bound)."""

    def __call__(self, delay_s: np.ndarray, source: int, destination: int, *,
                 warm_start=None):
        """Return an object with ``path`` (indices or None), ``episodes`` and ``q``.

        An ``interruptible`` learner also takes ``after_episode``, called with the Q-values
        after every episode (it may raise to abandon the call)."""


@dataclass
class DijkstraRoute:
    """What :func:`dijkstra_learner` returns: Dijkstra's path, no episodes, no Q-table."""

    path: list[int] | None
    episodes: int = 0
    q: None = None


def dijkstra_learner(delay_s: np.ndarray, source: int, destination: int, *, warm_start=None,
                     **_settings) -> DijkstraRoute:
    """A :class:`Learner` that routes by Dijkstra (``--algorithm dijkstra``)."""
    return DijkstraRoute(optimal_route(delay_s, source, destination).path)


@dataclass(frozen=True)
class FlowResult:
    """One flow's outcome in a recompute, for the log line and for callers."""

    source: int
    destination: int
    path: list[int] | None
    delay_s: float
    optimal_delay_s: float | None
    """Dijkstra's delay; None until measured (:meth:`RecomputeResult.measure_optimum`)."""
    episodes: int
    recovered: bool
    fallback: bool
    """The learner gave no valid path although one exists; Dijkstra's was used."""

    @property
    def gap(self) -> float | None:
        """Optimality gap (0.0 is optimal); None until the optimum is measured."""
        if self.optimal_delay_s is None:
            return None
        if self.path is None:
            return 0.0 if math.isinf(self.optimal_delay_s) else math.inf
        return optimality_gap(self.delay_s, self.optimal_delay_s)

    def describe(self) -> str:
        """``1->5 1-3-5 412.3us (opt 412.3us, gap 0.00%, 12 ep)``, or ``... unreachable``."""
        head = f"{self.source}->{self.destination}"
        opt = self.optimal_delay_s
        if self.path is None:
            extra = "" if opt is None or math.isinf(opt) else \
                f" (opt {opt * 1e6:.1f}us: learner found none)"
            return f"{head} unreachable{extra}"
        extra = ", dijkstra fallback" if self.fallback else ""
        optimum = "opt not measured" if opt is None else \
            f"opt {opt * 1e6:.1f}us, gap {self.gap:.2%}"
        return (f"{head} {'-'.join(map(str, self.path))} {self.delay_s * 1e6:.1f}us "
                f"({optimum}, {plural(self.episodes, 'episode')}{extra})")


@dataclass(frozen=True)
class RecomputeReport:
    """What one recompute did: the readable log line is :attr:`line`."""

    route_version: int
    reason: str
    flows: tuple[FlowResult, ...]
    compute_s: float
    """Time the job took to learn (the optimality gap is measured apart)."""
    updates: int
    """ROUTE_NEXT_HOP messages produced (before address lookup)."""
    prepared_age_s: float | None = None
    """Learned this long before the notice (:mod:`mavroute.control.prepared`): ``compute_s``
    was spent then, not after it; None: learned after it."""
    prepared_exact: bool = True
    """The prepared job had the notice's delay inputs (else its paths were re-priced on the
    notice's and found within the drift band)."""

    @property
    def prepared(self) -> bool:
        return self.prepared_age_s is not None

    @property
    def line(self) -> str:
        """``route v7 attack on 12: 3.1 ms, 4 updates | 1->5 1-3-5 412.3us (...) | ...``"""
        when = ""
        if self.prepared:
            when = (f" (prepared {self.prepared_age_s:.2f} s before the notice"
                    f"{'' if self.prepared_exact else ', re-priced on the delays of now'})")
        parts = [f"route v{self.route_version} {self.reason}: {self.compute_s * 1e3:.1f} ms"
                 f"{when}, {plural(self.updates, 'update')}"]
        parts += [f.describe() for f in self.flows]
        return " | ".join(parts)


@dataclass(frozen=True, slots=True)
class Learned:
    """One flow's learned route (sysids) in a job."""

    path: list[int] | None
    episodes: int
    fallback: bool


def priced_delay_s(inputs, measured=None, intact: np.ndarray | None = None) -> np.ndarray:
    """The delay matrix a recompute learns on, as a new read-only array.

    The model's eq. (5) for ``inputs`` (``intact`` when the caller has it already: it is
    copied, never changed), priced by the fresh measured hop delays of ``measured`` (a
    :class:`~mavroute.control.measured.MeasuredCosts`, or None), with the attacked UAVs cut.
    """
    delay = inputs.intact_delay_s() if intact is None else intact.copy()
    if measured is not None:
        measured.apply(delay, inputs)
    delay = clear_attacked(delay, inputs.attacked_slots, np.inf)
    delay.flags.writeable = False
    return delay


@dataclass(frozen=True)
class DriftCheck:
    """Which pushed paths to price, and when one has drifted from the optimum.

    A flow has drifted when its pushed path's delay now exceeds the optimum by more than
    ``max(min_excess_s, ratio * optimum)`` beyond the excess it had when it was installed (a
    learner's own gap is not drift), or when its pushed path is broken while a path exists.
    The band below the threshold is the hysteresis: noise smaller than it never re-routes.
    Only the most drifted flow is re-learned (:meth:`most_drifted`): flows that all left one
    busy relay on one snapshot of the queues would herd onto the same idle one.
    """

    paths: dict[Flow, list[int]]
    """(source, destination) -> the pushed path (sysids)."""
    installed_excess_s: dict[Flow, float]
    """(source, destination) -> delay minus optimum when it was installed (0 when unknown)."""
    ratio: float
    min_excess_s: float

    def drifted(self, delay_s: np.ndarray, optimum_s: dict[int, np.ndarray]
                ) -> list[tuple[float, Flow, str]]:
        """(excess past the installed one in seconds, flow, description) of each drifted
        flow (empty: none drifted); a broken path's excess is ``inf``."""
        out = []
        for (source, dest), path in self.paths.items():
            best = float(optimum_s[slot(dest)][slot(source)])
            idx = [slot(n) for n in path]
            now = float(delay_s[idx[:-1], idx[1:]].sum()) if len(idx) > 1 else 0.0
            if math.isinf(best):
                continue  # nothing better exists: link changes handle a cut
            excess = now - best - self.installed_excess_s.get((source, dest), 0.0)
            if math.isinf(now) or excess > max(self.min_excess_s, self.ratio * best):
                out.append((excess, (source, dest),
                            f"{source}->{dest} {now * 1e6:.1f}us vs opt {best * 1e6:.1f}us"))
        return out

    @staticmethod
    def most_drifted(drifted: list[tuple[float, Flow, str]]) -> Flow:
        """The flow of ``drifted`` that lost the most per packet (the first of a tie)."""
        return max(drifted, key=lambda d: d[0])[1]


@dataclass(eq=False)
class RecomputeResult:
    """The output of :meth:`RecomputeJob.run`, for :meth:`Router.finish_recompute`."""

    job: "RecomputeJob"
    q: dict[int, object]
    """Per destination index, the Q-table the last flow left (the next warm start)."""
    learned: dict[Flow, Learned]
    delay_s: np.ndarray
    """The delay matrix the job learned on (attacked UAVs cut)."""
    intact_delay_s: np.ndarray
    """The same before the attacks (the next job reuses it while nothing moved)."""
    graph: DelayGraph | None = field(repr=False)
    """The sparse graph of ``delay_s``, once a Dijkstra needed it."""
    compute_s: float
    optimum_s: dict[int, np.ndarray] | None = None
    """Per destination index, Dijkstra's delay from every node; None until measured."""
    report: RecomputeReport | None = None
    """Set by the router when it installs the result."""
    drifted: bool = True
    """False for a drift check that found no drift: nothing was learned, nothing to install."""
    reason: str | None = None
    """The reason of the report when it is not the job's (a drift check that drifted)."""
    prepared_age_s: float | None = None
    """Computed this long before the job started, for a job of the same structure
    (:mod:`mavroute.control.prepared`); None: computed by the job."""
    prepared_exact: bool = True
    """... on the same delay inputs (else re-priced on the job's)."""
    intact_key: tuple | None = None
    """The delay-inputs key ``intact_delay_s`` is of, when not the job's."""

    def measure_optimum(self) -> dict[int, np.ndarray]:
        """One Dijkstra per destination on the job's graph, for the optimality gap. Pure."""
        if self.optimum_s is None:
            if self.graph is None:
                self.graph = DelayGraph(self.delay_s)
            self.optimum_s = {d: self.graph.delays_to(d) for d in self.job.groups}
        return self.optimum_s


@dataclass(eq=False)
class RecomputeJob:
    """A self-contained recompute: inputs copied out of the router, so it may run anywhere.

    ``groups`` maps each destination index to the source indices to learn, in flow order.
    ``intact_delay_s`` is the previous job's intact matrix when ``inputs`` has its key; else
    :meth:`run` builds it and keeps it here (a pure function of ``inputs``), so a run again
    after :class:`OverBudget` starts from it.
    """

    reason: str
    inputs: DelayInputs
    groups: dict[int, list[int]]
    warm: dict[int, object]
    recovered: frozenset[Flow]
    full: bool
    learn: Learner
    intact_delay_s: np.ndarray | None = None
    drift: DriftCheck | None = None
    """Check for drift first; learn only when a flow drifted."""
    interruptible: bool = False
    """``learn`` takes ``after_episode`` (:class:`Learner`), so a budget is checked between
    its episodes too, not only between flows."""
    measured: object | None = None
    """A :class:`~mavroute.control.measured.MeasuredCosts`: the measured hop delays that
    price the model's links (:meth:`~mavroute.control.measured.MeasuredCosts.apply`)."""
    keep_intact: bool = False
    """A link change that restored no UAV: a flow whose pushed path still holds keeps it (the
    drift checks judge its cost, one flow at a time)."""
    load: object | None = None
    """A :class:`~mavroute.control.selfload.SelfLoad` (``--self-load mm1``): each flow is
    priced on the load the flows placed before it will create (None: eq. (5) as reported)."""
    pushed: dict[Flow, list[int]] = field(default_factory=dict)
    """(source, destination) -> the pushed path (sysids) whose relays carry its rate now."""
    flows: tuple[Flow, ...] = field(init=False)

    def __post_init__(self):
        self.flows = tuple((SLOT_IDS[s], SLOT_IDS[d]) for d, srcs in self.groups.items()
                           for s in srcs)

    def run(self, timer: Callable[[], float] = time.perf_counter,
            budget_s: float | None = None,
            cpu_clock: Callable[[], float] = time.thread_time) -> RecomputeResult:
        """Build the delay matrix and learn every flow of the job. Pure: reads only the job,
        writes only the result, so it may be run again (in another thread) after a failure.

        Per destination the sources are learned one after another, each warm-started from the
        Q-table the previous one left.

        Parameters
        ----------
        timer : callable
            Seconds, for :attr:`RecomputeResult.compute_s`.
        budget_s : float, optional
            Raise :class:`OverBudget` once the job has used more than this many seconds of
            ``cpu_clock`` (the calling thread's CPU time by default), checked after every flow
            and, when :attr:`interruptible`, after every episode of the learner.
        """
        start = timer()
        check = None
        if budget_s is not None:
            deadline = cpu_clock() + budget_s

            def check(_q_values=None) -> bool:
                if cpu_clock() > deadline:
                    raise OverBudget(f"recompute ({self.reason}) needs more than "
                                     f"{budget_s * 1e3:g} ms")
                return False
        intact = self.intact_delay_s
        if intact is None:  # kept, so a rerun after OverBudget does not build it again
            intact = self.intact_delay_s = self.inputs.intact_delay_s()
        delay = priced_delay_s(self.inputs, self.measured, intact)  # every learner call shares it
        graph = None  # built once, when a Dijkstra is needed
        reason, groups = None, self.groups
        if self.drift is not None:
            graph = DelayGraph(delay)
            optimum = {d: graph.delays_to(d) for d in self.groups}
            drifted = self.drift.drifted(delay, optimum)
            if not drifted:
                return RecomputeResult(self, {}, {}, delay, intact, graph, timer() - start,
                                       optimum, drifted=False)
            moved = DriftCheck.most_drifted(drifted)
            reason = "cost drift: " + next(d[2] for d in drifted if d[1] == moved) + \
                (f" (the most of {len(drifted)} drifted)" if len(drifted) > 1 else "")
            groups = {slot(moved[1]): [slot(moved[0])]}
        q_out: dict[int, object] = {}
        learned: dict[Flow, Learned] = {}
        price = None if self.load is None else LoadPrice(self.load, self.inputs, {
            (slot(a), slot(b)): [slot(n) for n in p] for (a, b), p in self.pushed.items()})
        for d, sources in groups.items():
            q = self.warm.get(d)
            for s in sources:
                on = delay if price is None else price.priced(delay, s, d)
                path, episodes, q = self._learn_one(on, s, d, q, check)
                fallback = False
                if path is not None and not is_valid_path(on, path, s, d):
                    path = None
                if path is None:
                    if on is delay:
                        graph = graph or DelayGraph(delay)
                    path = (graph if on is delay else DelayGraph(on)).route(s, d).path
                    fallback = path is not None
                if price is not None:  # a flow the install keeps stays where its load is
                    price.place(s, d, path if not self.keep_intact else
                                price.kept(delay, s, d, path))
                ids = None if path is None else [SLOT_IDS[i] for i in path]
                learned[(SLOT_IDS[s], SLOT_IDS[d])] = Learned(ids, episodes, fallback)
                if check is not None:
                    check()
            if q is not None:
                q_out[d] = q
        return RecomputeResult(self, q_out, learned, delay, intact, graph, timer() - start,
                               reason=reason)

    def _learn_one(self, delay_s: np.ndarray, s: int, d: int, warm, check=None):
        """One learner call; returns (path indices or None, episodes, Q-table)."""
        more = {"after_episode": check} if check is not None and self.interruptible else {}
        try:
            res = self.learn(delay_s, s, d, warm_start=warm, **more)
        except ValueError as exc:  # a warm start from another reward or a restored snapshot
            if warm is None:
                raise
            logger.warning("warm start for destination %d refused (%s); learning afresh",
                           SLOT_IDS[d], exc)
            res = self.learn(delay_s, s, d, warm_start=None, **more)
        return res.path, res.episodes, res.q
