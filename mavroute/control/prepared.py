"""Recoveries prepared before the notice: a repair for each likely attack, learned in advance.

Not the paper's method: its learner recovers after the notice, and so does the router's
recompute job. This is the project's addition, after IP fast reroute (RFC 5714), which
computes a repair for each likely failure before it happens.

While nothing is due and the swarm holds the geometry the last job routed on, the router
builds, for each UAV that relays a pushed path, the recovery job that an attack on it alone
would start (:meth:`~mavroute.control.router.Router.next_preparation`), and the service runs
it (:meth:`~mavroute.control.recompute.RecomputeJob.run`) in its worker thread. Its
optimality gap is measured after it is installed, as for any job, so that every relay is
covered sooner.

When a notice comes, the job it starts is compared with the prepared ones in two parts:

- its **structure** (:func:`job_key`): the reason, the positions (geometry version), the live
  and attacked UAVs, the flows, the warm-start Q-tables and the learner. A prepared result
  is used only when all of it is equal, so its paths have the same links and avoid the same
  UAVs.
- its **costs** (:func:`cost_key`): the queues and the measured hop delays that price the
  links. When they are equal too the result is exact: the job is pure and its learner
  seeded, so the routes, Q-values and report are the ones learning after the notice gives.
  When they moved since, the result is used if it is at most ``max_age_s`` old (the
  service gives twice its drift-check period): every pushed route is priced on delays that
  get older until the next drift check prices it again, and that check prices this one too.

A second UAV in the notice, a UAV timed out, a flow added, a fix that moved or any job
installed since (new Q-values) changes the structure, and the job runs after the notice as
before. Prepared results belong to one basis (the route version and the geometry of the last
job) and are dropped with it; while the costs keep changing, each is prepared again every
:attr:`PreparedRecoveries.round_s` (a quarter of ``max_age_s``).
"""

from __future__ import annotations

import dataclasses

from .recompute import RecomputeJob, RecomputeResult

DEFAULT_PREPARED_RECOVERIES = 16
"""Relays whose recovery is prepared per basis (each holds about 1 MB at N = 250:
the new Q-table of each destination it recovers and the delay matrix)."""


def job_key(job: RecomputeJob) -> tuple | None:
    """The structure of a job (all it reads but the costs) as a hashable value; None for a
    job that is never prepared (a drift check, or one that must build its geometry).

    The warm-start Q-tables and the learner enter by identity: the router replaces a
    Q-table when it installs a job and never changes one in place, and a kept job holds
    them, so an identity is not reused while its key is.
    """
    inputs = job.inputs
    if job.drift is not None or inputs.geometry is None:
        return None
    return (job.reason, inputs.key[0], inputs.slots.tobytes(), frozenset(inputs.attacked_slots),
            tuple((d, tuple(sources)) for d, sources in job.groups.items()),
            tuple((d, id(q)) for d, q in job.warm.items()), job.recovered, job.full,
            id(job.learn))


def cost_key(inputs, measured) -> tuple:
    """What prices a job's links: the queues (eta) of its
    :class:`~mavroute.control.nodes.DelayInputs` and its measured hop delays (a
    :class:`~mavroute.control.measured.MeasuredCosts` or None). Two jobs with equal
    :func:`job_key` and equal cost keys return equal results."""
    costs = None if measured is None else tuple(
        a.tobytes() for a in (measured.senders, measured.receivers, measured.delay_s,
                              measured.samples))
    return inputs.queue_packets.tobytes(), costs


@dataclasses.dataclass(frozen=True, slots=True)
class Prepared:
    """One kept result: the job's cost key and when it was prepared."""

    result: RecomputeResult
    costs: tuple
    made_s: float


class PreparedRecoveries:
    """The prepared results of one basis, by :func:`job_key`.

    A basis is what every job of the router starts from: (route version, geometry version of
    the last job). Results of an older basis can never match a job again.

    Parameters
    ----------
    limit : int
        Most relays prepared per basis (0: none).
    max_age_s : float
        Oldest a result may be when the costs moved since it was prepared (0: it must be
        exact).
    """

    def __init__(self, limit: int = DEFAULT_PREPARED_RECOVERIES, max_age_s: float = 2.0):
        self.limit = limit
        self.max_age_s = max_age_s
        self._basis: tuple | None = None
        self._round: tuple[float, tuple | None] = (0.0, None)  # (start, cost key) of the round
        self._tried: set[int] = set()
        self._results: dict[tuple, Prepared] = {}

    def __len__(self) -> int:
        return len(self._results)

    @property
    def round_s(self) -> float:
        """How often the relays are prepared again while the costs move (0: never)."""
        return self.max_age_s / 4

    def next_target(self, basis: tuple, relays: list[int], costs: tuple, now: float
                    ) -> int | None:
        """The next relay to prepare on ``basis`` (``relays`` in order of preference), or
        None when every one, or :attr:`limit` of them, was tried in this round. ``costs`` is
        the :func:`cost_key` of the swarm now.

        A new basis drops every result; costs that moved since the round began start a new
        round once it is :attr:`round_s` old (its results stay until replaced).
        """
        if basis != self._basis:
            self.clear()
            self._basis = basis
            self._round = (now, costs)
        elif (costs != self._round[1] and self.max_age_s > 0
              and now - self._round[0] >= self.round_s):
            self._tried.clear()
            self._round = (now, costs)
        if len(self._tried) >= self.limit:
            return None
        target = next((r for r in relays if r not in self._tried), None)
        if target is not None:
            self._tried.add(target)
        return target

    def keep(self, job: RecomputeJob, result: RecomputeResult, basis: tuple, now: float
             ) -> bool:
        """Keep ``result`` of a prepared ``job`` (made at ``now``) while ``basis`` is the one
        it was built on; False (dropped) when a job was installed since."""
        key = job_key(job)
        if basis != self._basis or key is None:
            return False
        self._results[key] = Prepared(result, cost_key(job.inputs, job.measured), now)
        return True

    def take(self, job: RecomputeJob, now: float) -> RecomputeResult | None:
        """The prepared result for ``job`` (a job just started), as ``job``'s own result;
        None when none has its structure, or its costs moved and it is older than
        ``max_age_s``. Either way, unless ``job`` is one that is never prepared (a drift
        check), every prepared result is dropped: the job installs new Q-values."""
        key = job_key(job)
        if key is None or not self._results:
            return None
        kept = self._results.get(key)
        self.clear()
        if kept is None:
            return None
        exact = kept.costs == cost_key(job.inputs, job.measured)
        age_s = now - kept.made_s
        if not exact and (self.max_age_s <= 0 or age_s > self.max_age_s):
            return None
        return dataclasses.replace(kept.result, job=job, prepared_age_s=max(0.0, age_s),
                                   prepared_exact=exact,
                                   intact_key=kept.result.job.inputs.key)

    def clear(self) -> None:
        """Drop every prepared result and start the relays again."""
        self._results.clear()
        self._tried.clear()
        self._basis = None
