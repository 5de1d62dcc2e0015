"""Recoveries prepared before the notice: a repair for each likely attack, learned in advance.

Not the paper's method: its learner recovers after the notice, and so does the router's
recompute job. This is the project's addition, after IP fast reroute (RFC 5714), which
computes a repair for each likely failure before it happens.

While nothing is due, the router builds, for each UAV that relays a pushed path, the recovery
job that an attack on it alone would start
(:meth:`~mavroute.control.router.Router.next_preparation`), and the service runs it
(:meth:`~mavroute.control.recompute.RecomputeJob.run`) in its worker thread.

A prepared result is kept under the structure of its job (:func:`job_key`): the reason, the
attacked UAVs, the flows it routes and those it recovers, and the learner. The positions, the
queues, the measured delays and the links among the UAVs are not in the key but are checked
when the result is used: with 1 m of GPS noise the links of a swarm near the O_max range
come and go with every fix, and each of those link changes installs a new route version, so
a key on the link set or on the route version (its Q-tables) holds for a few hundred ms.

When a notice comes, the job it starts is matched with the prepared ones and the match is
**re-priced** (:func:`reprice`) on the job's own delay matrix (the costs of now): each of its
paths is priced, Dijkstra's optimum is computed, and the result is used only when every path
is within the drift band of :class:`~mavroute.control.recompute.DriftCheck`, ``excess <=
max(min_excess_s, ratio * optimum)``, the band within which a pushed route is never moved.
Otherwise the job learns after the notice as before. The result installed carries the
matrix it was re-priced on and that optimum, so the optimality gap of the log line is the gap
on the swarm as the service sees it at the notice. When the job's delay inputs equal the
prepared job's (the same fixes, queues and measured delays), the result is exact: the job is
pure and its learner seeded, so the routes, Q-values and report are those that learning after
the notice gives, if no job was installed since (the same warm-start Q-tables).

Re-pricing is what checks the links: a path over a link that is gone costs ``inf`` and is
refused, and a link that came gives a better optimum, which the path must be within the band
of. A second UAV in the notice, a UAV timed out, a flow added or a flow whose pushed path
moved onto or off the attacked relay changes the key, and the job runs after the notice. A
result outlives the route version it was prepared on (a link change elsewhere, a drift
re-push): the Q-tables it installs were learned from the warm start of then, and its paths
are judged on the swarm of now. Each relay is prepared again, at most every
:attr:`PreparedRecoveries.round_s`, when the route version, the queues or the measured delays
moved; a recovery installed from an attack drops every result.
"""

from __future__ import annotations

import dataclasses
import math

from ..ids import slot
from ..optimum import DelayGraph
from .recompute import RecomputeJob, RecomputeResult, priced_delay_s

DEFAULT_PREPARED_RECOVERIES = 16
"""Relays whose recovery is prepared per basis (each holds about 1 MB at N = 250:
the new Q-table of each destination it recovers and the delay matrix)."""


def job_key(job: RecomputeJob) -> tuple | None:
    """The structure of a job as a hashable value: its reason, attacked UAVs, flows (by
    destination), recovered flows, whether it routes every flow, and its learner; None for a
    job that is never prepared (a drift check). The costs and the links are checked by
    :func:`reprice`, the warm start by :func:`warm_key`.

    The learner enters by identity (the router's own, for as long as the router lives).
    """
    if job.drift is not None:
        return None
    return (job.reason, frozenset(job.inputs.attacked_slots),
            tuple((d, tuple(sources)) for d, sources in job.groups.items()), job.recovered,
            job.full, id(job.learn))


def warm_key(job: RecomputeJob) -> tuple:
    """The warm-start Q-tables of a job by identity: equal when no job was installed between
    two jobs (the router replaces a Q-table when it installs a job and never changes one in
    place, and a kept job holds its tables, so an identity is not reused while kept)."""
    return tuple((d, id(q)) for d, q in job.warm.items())


def cost_key(inputs, measured) -> tuple:
    """What prices a job's links besides the positions: the queues (eta, and airtime where
    given) and packet lengths (l_p) of its :class:`~mavroute.control.nodes.DelayInputs` and its measured hop delays (a
    :class:`~mavroute.control.measured.MeasuredCosts` or None). A change starts a new round
    of preparations (:meth:`PreparedRecoveries.next_target`)."""
    costs = None if measured is None else tuple(
        a.tobytes() for a in (measured.senders, measured.receivers, measured.delay_s,
                              measured.samples, measured.loss, measured.weight))
    work = b"" if inputs.queue_work_s is None else inputs.queue_work_s.tobytes()
    return inputs.queue_packets.tobytes(), inputs.packet_bytes.tobytes(), work, costs


def within_band(delay_s: float, optimum_s: float, ratio: float, min_excess_s: float) -> bool:
    """True when a path of ``delay_s`` is close enough to the optimum ``optimum_s`` to
    install: ``delay - optimum <= max(min_excess_s, ratio * optimum)`` (the drift band), or
    both are ``inf`` (nothing reaches the destination).

    >>> within_band(110e-6, 100e-6, 0.2, 100e-6), within_band(1e-3, 100e-6, 0.2, 100e-6)
    (True, False)
    """
    if math.isinf(optimum_s):
        return math.isinf(delay_s)
    return delay_s - optimum_s <= max(min_excess_s, ratio * optimum_s)


@dataclasses.dataclass(frozen=True, slots=True)
class Prepared:
    """One kept result: its warm start and costs (for an exact match), when it was made."""

    result: RecomputeResult
    warm: tuple
    costs: tuple
    made_s: float


def reprice(kept: Prepared, job: RecomputeJob, now: float, ratio: float,
            min_excess_s: float) -> RecomputeResult | None:
    """``kept`` as the result of ``job`` (a job just started with its structure), priced on
    the job's own delay matrix, or None when a path is outside the drift band there
    (:func:`within_band`; a path over a link that is gone costs ``inf``).

    Pure but for what the job caches for its own run: its intact delay matrix and its
    geometry, so a job that must learn after all does not build them again. Costs one delay
    matrix and one Dijkstra per destination.
    """
    inputs = job.inputs
    made = kept.result.job
    age_s = max(0.0, now - kept.made_s)
    if (made.inputs.key == inputs.key and kept.costs == cost_key(inputs, job.measured)
            and kept.warm == warm_key(job)):
        # the same fixes, queues, measured delays and Q-tables: learning now gives this result
        return dataclasses.replace(kept.result, job=job, report=None, prepared_age_s=age_s,
                                   prepared_exact=True, intact_key=made.inputs.key)
    if job.intact_delay_s is None:
        job.intact_delay_s = inputs.intact_delay_s()
    delay = priced_delay_s(inputs, job.measured, job.intact_delay_s)
    graph = DelayGraph(delay)
    optimum = {d: graph.delays_to(d) for d in job.groups}
    learned = kept.result.learned
    for flow in job.flows:
        if flow not in learned:
            return None
        path = learned[flow].path
        best = float(optimum[slot(flow[1])][slot(flow[0])])
        if path is None:
            if not math.isinf(best):
                return None
            continue
        idx = [slot(n) for n in path]
        cost = float(delay[idx[:-1], idx[1:]].sum())
        if math.isinf(cost) or not within_band(cost, best, ratio, min_excess_s):
            return None  # a hop whose link is gone, or too slow now
    return dataclasses.replace(
        kept.result, job=job, delay_s=delay, intact_delay_s=job.intact_delay_s, graph=graph,
        optimum_s=optimum, report=None, prepared_age_s=age_s, prepared_exact=False,
        intact_key=None)


class PreparedRecoveries:
    """The prepared results, by :func:`job_key`.

    A basis is what every job of the router starts from: the route version (the flows'
    paths and Q-tables). A new basis starts a new round of preparations, but its results
    stay until replaced: :func:`reprice` judges them when used.

    Parameters
    ----------
    limit : int
        Most relays prepared per round, and most results kept (the oldest go first; 0:
        none).
    round_s : float
        How often the relays are prepared again while the basis, the queues or the measured
        delays move (0: never after the first round).
    ratio, min_excess_s : float
        The drift band a re-priced path must be within to be installed (:func:`within_band`).
    """

    def __init__(self, limit: int = DEFAULT_PREPARED_RECOVERIES, round_s: float = 0.5,
                 ratio: float = 0.2, min_excess_s: float = 100e-6):
        self.limit = limit
        self.round_s = round_s
        self.ratio = ratio
        self.min_excess_s = min_excess_s
        self._basis: tuple | None = None
        self._round: tuple[float, tuple | None] = (0.0, None)  # (start, cost key) of the round
        self._tried: set[int] = set()
        self._results: dict[tuple, Prepared] = {}

    def __len__(self) -> int:
        return len(self._results)

    def next_target(self, basis: tuple, relays: list[int], costs: tuple, now: float
                    ) -> int | None:
        """The next relay to prepare on ``basis`` (``relays`` in order of preference), or
        None when every one, or :attr:`limit` of them, was tried in this round. ``costs`` is
        the :func:`cost_key` of the swarm now.

        A basis or costs that moved since the round began start a new round once it is
        :attr:`round_s` old (the first round starts at once); results stay until replaced.
        """
        if self._basis is None:
            self._basis, self._round = basis, (now, costs)
        elif ((basis, costs) != (self._basis, self._round[1]) and self.round_s > 0
              and now - self._round[0] >= self.round_s):
            self._tried.clear()
            self._basis, self._round = basis, (now, costs)
        if len(self._tried) >= self.limit:
            return None
        target = next((r for r in relays if r not in self._tried), None)
        if target is not None:
            self._tried.add(target)
        return target

    def attacked_sets(self) -> list[frozenset[int]]:
        """The attacked slots of each kept result (the attack it recovers from), oldest
        first."""
        return [key[1] for key in self._results]

    def keep(self, job: RecomputeJob, result: RecomputeResult, now: float) -> bool:
        """Keep ``result`` of a prepared ``job`` (made at ``now``), in place of an older one
        of the same structure; False (dropped) for a job that is never prepared, or when
        nothing is prepared (:attr:`limit` 0)."""
        key = job_key(job)
        if key is None or self.limit <= 0:
            return False
        self._results.pop(key, None)
        self._results[key] = Prepared(result, warm_key(job), cost_key(job.inputs, job.measured),
                                      now)
        while len(self._results) > self.limit:
            del self._results[next(iter(self._results))]  # the oldest
        return True

    def take(self, job: RecomputeJob, now: float) -> tuple[RecomputeResult | None, bool]:
        """(the prepared result for ``job``, a job just started, re-priced as its own result
        (:func:`reprice`), or None; whether one had its structure but was refused there).

        A job that recovers flows from an attack drops every prepared result either way:
        the swarm lost a UAV, and the relays are prepared again on what it routes."""
        key = job_key(job)
        if key is None or not self._results:
            return None, False
        kept = self._results.get(key)
        if job.recovered:
            self.clear()
        if kept is None:
            return None, False
        result = reprice(kept, job, now, self.ratio, self.min_excess_s)
        return result, result is None

    def clear(self) -> None:
        """Drop every prepared result and start the relays again."""
        self._results.clear()
        self._tried.clear()
        self._basis = None
