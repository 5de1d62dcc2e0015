"""The episode loop of Algorithm 1 and the public entry point :func:`learn_route`.

Every learner runs the same loop; only its update rule differs. :func:`run_episode` reads
top to bottom in the order of Algorithm 1. Lines marked ``# paper:`` reproduce it; lines
marked ``# ours:`` are the project's additions:

    Q = initial Q (0 in the paper; ours: the hop bound, mdp.initial_q)
    for each episode:                                 (ours: until the stopping rule holds)
        E = 0; s = source; a = epsilon-greedy(Q, s)                       (22)
        repeat until s' is the destination (ours: or the step bound is hit):
            take a, observe r (13) and s'
            a' = epsilon-greedy(Q, s')                                    (22)
            update(Q, E, s, a, r, Q(s', .), a')   Sarsa(lambda) (19)-(21), Sarsa (18)-(19),
                                                  Q-learning, Q-routing
            s, a = s', a'

What the project adds beside the paper's loop:

- the hop-bound initial Q (``LearnerParams.q_init``), which Algorithm 1 allows;
- the certified stopping rule of :mod:`mavroute.rl.certified` (``episodes=None``), with its
  exploring-start repair episodes;
- tuned defaults (:data:`~mavroute.rl.config.TUNED`: alpha 1, gamma 1, lambda 0.2,
  epsilon 0) in place of the paper's (:data:`~mavroute.rl.config.PAPER`).

Scoring a learner against the Dijkstra optimum lives in :mod:`mavroute.rl.evaluate`.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ..delay import path_delay_s
from . import q_learning, q_routing, sarsa, sarsa_lambda
from .certified import StoppingRule
from .config import Q_ROUTING, TUNED, LearnerParams
from .mdp import REWARD_SCALE, QTable, RoutingMDP, initial_q, warm_start_q
from .policy import NO_ACTION, epsilon_greedy, greedy_path

PAPER_ALGORITHMS = ("sarsa-lambda", "sarsa", "q-learning")
"""The learners the paper compares (Q-routing is the distributed baseline beside them)."""
ALGORITHMS = (*PAPER_ALGORITHMS, "q-routing")
UPDATES: dict[str, Callable] = {
    "sarsa-lambda": sarsa_lambda.update,
    "sarsa": sarsa.update,
    "q-learning": q_learning.update,
    "q-routing": q_routing.update,
}
"""Algorithm name -> its update rule
``update(q_values, traces, s, a, r, q_next, a_next, params)``."""


@dataclass(eq=False)
class LearnResult:
    """What :func:`learn_route` found.

    Attributes
    ----------
    path : list of int or None
        The greedy (loop-free) path from source to destination, in indices; None when the
        destination is unreachable or when the learned Q does not yet lead there.
    delay_s : float
        End-to-end delay (6) of ``path`` in seconds; ``inf`` without a path.
    reachable : bool
        Whether the destination can be reached at all (a connectivity fact, checked first).
    episodes : int
        Episodes trained.
    train_s : float
        Wall time of the whole call in seconds.
    q_table : QTable
        The learned Q-values; pass as ``warm_start`` after the network changes. Also readable
        as ``q`` (the field's former name).
    rewards, steps : list
        Return and number of steps of each episode (repair episodes start elsewhere; see
        ``repairs``).
    converged : bool
        The stopping rule fired (greedy path reached the destination with vanishing TD errors,
        and with ``LearnerParams.certify`` the certificate held) before the episode budget ran
        out. Always False when ``episodes`` was given.
    repairs : int
        How many of the episodes were exploring starts that repaired underestimated pairs
        (``LearnerParams.certify``).
    """

    path: list[int] | None
    delay_s: float
    reachable: bool
    episodes: int
    train_s: float
    q_table: QTable
    rewards: list[float] = field(default_factory=list)
    steps: list[int] = field(default_factory=list)
    converged: bool = False
    repairs: int = 0

    @property
    def q(self) -> QTable:
        """The former name of :attr:`q_table`, kept for the code that reads it."""
        return self.q_table


@dataclass
class TrainLog:
    """What :func:`train` did: per-episode returns and steps, and how it ended."""

    rewards: list[float] = field(default_factory=list)
    steps: list[int] = field(default_factory=list)
    converged: bool = False
    """The stopping rule fired."""
    repairs: int = 0
    """Exploring-start episodes run to repair underestimated pairs (see :func:`train`)."""
    path: list[int] | None = None
    """The greedy path the stopping rule accepted (the Q-values have not changed since)."""


def run_episode(q_values: np.ndarray, mdp: RoutingMDP, source: int, update: Callable,
                params: LearnerParams, rng: np.random.Generator,
                traces: sarsa_lambda.Traces, max_steps: int,
                first_action: int | None = None) -> tuple[float, int]:
    """One episode of Algorithm 1 from ``source`` until the destination or ``max_steps`` hops.

    ``first_action`` forces the first hop (an exploring start, used by the certified stopping
    rule's repairs); the policy (22) takes every other one.

    Returns
    -------
    (float, int)
        The (undiscounted) return and the number of steps.
    """
    delay_s = mdp.delay_s                                   # r = -100 T (13), hop by hop
    free_last = mdp.last_hop_free                           # H_k = 0 into the destination
    destination = mdp.destination
    epsilon = params.epsilon
    # ours (mask_revisits): visited nodes get -inf added to their column, so a revisit is
    # never chosen while another action is left (a dead end falls back to the unmasked row).
    blocked = np.zeros(mdp.n) if params.mask_revisits else None

    def actions_of(s: int) -> np.ndarray:
        """Q(s, .) over the actions the policy may take from s in this episode."""
        if blocked is None:
            return q_values[s]
        blocked[s] = -np.inf
        row = q_values[s] + blocked
        return row if row.max() > -np.inf else q_values[s]

    traces.clear()                                          # paper: E = 0
    s = source                                              # paper: initialise s
    a = epsilon_greedy(actions_of(s), epsilon, rng)         # paper: a from s by (22)
    if first_action is not None:
        a = first_action                                    # ours: exploring start (repair)
    episode_return = 0.0
    for step in range(1, max_steps + 1):                    # ours: the step bound
        # paper: take a, observe r (13), s'
        r = 0.0 if free_last and a == destination else -REWARD_SCALE * delay_s[s, a]
        episode_return += r
        if a == destination:                                # paper: s' terminal, Q(s', .) = 0
            update(q_values, traces, s, a, r, None, NO_ACTION, params)
            return episode_return, step
        q_next = actions_of(a)
        a_next = epsilon_greedy(q_next, epsilon, rng)       # paper: a' from s' by (22)
        update(q_values, traces, s, a, r, q_next, a_next, params)  # paper: (18)-(21)
        s, a = a, a_next                                    # paper: s <- s', a <- a'
    return episode_return, max_steps


def train(q_values: np.ndarray, mdp: RoutingMDP, source: int, algorithm: str,
          params: LearnerParams, rng: np.random.Generator, episodes: int | None = None,
          after_episode: Callable[[np.ndarray], bool] | None = None) -> TrainLog:
    """Train ``q_values`` in place: Algorithm 1's loop over episodes.

    Parameters
    ----------
    q_values : ndarray, shape (n, n)
        The initial Q (see :func:`~mavroute.rl.mdp.initial_q`), updated in place.
    mdp : RoutingMDP
    source : int
    algorithm : str
        One of :data:`ALGORITHMS`.
    params : LearnerParams
    rng : numpy.random.Generator
    episodes : int, optional
        Exactly this many episodes from the source, no stopping rule (the paper's way).
        None: train until the stopping rule of :mod:`mavroute.rl.certified` holds, at most
        ``params.episode_budget`` episodes; each underestimated pair it names gets an
        exploring-start episode, after which training goes on.
    after_episode : callable, optional
        Called with ``q_values`` after every episode; returning True stops training.

    Returns
    -------
    TrainLog
    """
    update = UPDATES[algorithm]
    traces = sarsa_lambda.Traces()
    max_steps = params.max_steps or mdp.n
    budget = params.episode_budget if episodes is None else episodes
    rule = StoppingRule(mdp, source, params)
    log = TrainLog()

    def episode(start: int, first_action: int | None = None) -> bool:
        episode_return, n_steps = run_episode(q_values, mdp, start, update, params, rng,
                                              traces, max_steps, first_action)
        log.rewards.append(float(episode_return))
        log.steps.append(n_steps)
        return after_episode is not None and after_episode(q_values)

    while len(log.rewards) < budget:                        # paper: for each episode
        if episode(source):
            return log
        if episodes is not None:
            continue
        verdict = rule.check(q_values)                      # ours: the stopping rule
        if verdict.stop:
            log.converged, log.path = True, verdict.path
            return log
        for pair in verdict.repairs:                        # ours: repair episodes
            if len(log.rewards) >= budget:
                break
            if not rule.still_low(q_values, pair, verdict.tol):
                continue                    # an earlier repair episode fixed it already
            log.repairs += 1
            if episode(*pair):
                return log
    return log


class SeededOnUse:
    """``numpy.random.default_rng(seed)``, created when first drawn from: the same stream,
    but a call that never draws (epsilon 0 and no tied actions, the usual case of the tuned
    learner) does not pay the ~10 us of creating a generator.

    >>> int(SeededOnUse(7).integers(100)) == int(np.random.default_rng(7).integers(100))
    True
    """

    __slots__ = ("seed", "_rng")

    def __init__(self, seed):
        self.seed = seed
        self._rng = None

    def __getattr__(self, name: str):
        if self._rng is None:
            self._rng = np.random.default_rng(self.seed)
        return getattr(self._rng, name)


def check_arguments(delay_s, source: int, destination: int, algorithm: str,
                    reward: str) -> None:
    """Raise ValueError for an index out of range, an unknown algorithm, or Q-routing with
    the paper's reward (the MDP checks the reward name and the matrix itself)."""
    n = np.shape(delay_s)[0]
    for name, value in (("source", source), ("destination", destination)):
        if not 0 <= value < n:
            raise ValueError(f"{name} index {value} is outside 0..{n - 1}")
    if algorithm not in ALGORITHMS:
        raise ValueError(f"unknown algorithm {algorithm!r}; choose from {', '.join(ALGORITHMS)}")
    if algorithm == "q-routing" and reward != "objective":
        raise ValueError("q-routing estimates delivery time; only reward='objective' applies")


def default_params(algorithm: str) -> LearnerParams:
    """The preset used when ``params`` is None: Q_ROUTING for q-routing, else TUNED."""
    return Q_ROUTING if algorithm == "q-routing" else TUNED


def starting_q(mdp: RoutingMDP, params: LearnerParams,
               warm_start: QTable | None = None) -> np.ndarray:
    """The Q-values training starts from: the initial Q of ``params.q_init``, or
    ``warm_start`` adapted to ``mdp`` (:func:`~mavroute.rl.mdp.warm_start_q`)."""
    if warm_start is not None:  # a new array; the shared initial Q is only read
        return warm_start_q(warm_start, mdp, mdp.initial_values(params.q_init, params.gamma))
    return initial_q(mdp, params.q_init, params.gamma)


def learn_route(delay_s: np.ndarray, source: int, destination: int,
                algorithm: str = "sarsa-lambda", params: LearnerParams | None = None,
                episodes: int | None = None, seed: int = 0, warm_start: QTable | None = None,
                reward: str = "objective",
                after_episode: Callable[[np.ndarray], bool] | None = None) -> LearnResult:
    """Learn a route from ``source`` to ``destination`` over the delay matrix ``delay_s``.

    Parameters
    ----------
    delay_s : ndarray, shape (n, n)
        T_ij of eq. (5) in seconds, ``inf`` where there is no link; row = sender.
    source, destination : int
        Node indices.
    algorithm : {"sarsa-lambda", "sarsa", "q-learning", "q-routing"}
    params : LearnerParams, optional
        Default: :data:`~mavroute.rl.config.TUNED` (:data:`~mavroute.rl.config.Q_ROUTING` for
        q-routing).
    episodes : int, optional
        Train exactly this many episodes; None trains until the stopping rule
        (:mod:`mavroute.rl.certified`) fires or ``params.episode_budget`` episodes are used.
    seed : int
        Seeds the exploration; the result is deterministic for a given seed.
    warm_start : QTable, optional
        A previous result's ``q_table`` for the same destination (e.g. before an attack).
        Actions that no longer exist are removed; the rest keep their values.
    reward : {"objective", "paper"}
        See :mod:`mavroute.rl.mdp`.
    after_episode : callable, optional
        Called with the Q-values after every episode; returning True stops training (the
        result is then not ``converged``). An exception it raises abandons the call (the
        service's recompute budget does).

    Returns
    -------
    LearnResult
        ``reachable`` is False (with ``path`` None and ``episodes`` 0) when the destination
        cannot be reached; no episode is run then.

    Raises
    ------
    ValueError
        For an index out of range, an unknown algorithm or reward, a mismatched warm start, or
        a delay matrix with a NaN or negative entry (:func:`~mavroute.delay.check_delay_matrix`).

    Examples
    --------
    >>> inf = np.inf
    >>> d = np.array([[inf, 1.0, 5.0], [1.0, inf, 1.0], [5.0, 1.0, inf]])
    >>> res = learn_route(d, 0, 2)
    >>> res.path, res.delay_s, res.reachable
    ([0, 1, 2], 2.0, True)
    """
    start = time.perf_counter()
    check_arguments(delay_s, source, destination, algorithm, reward)
    params = params or default_params(algorithm)
    mdp = RoutingMDP(delay_s, destination, reward)
    q_values = starting_q(mdp, params, warm_start)
    q_table = QTable(q_values, destination, reward, algorithm)
    if source == destination:
        return LearnResult([source], 0.0, True, 0, time.perf_counter() - start, q_table,
                           converged=True)
    if not mdp.reachable(source):
        return LearnResult(None, float("inf"), False, 0, time.perf_counter() - start, q_table)
    rng = SeededOnUse(seed)
    log = train(q_values, mdp, source, algorithm, params, rng, episodes, after_episode)
    path = log.path if log.converged else greedy_path(q_values, source, destination)
    delay = path_delay_s(mdp.delay_s, path) if path is not None else float("inf")
    return LearnResult(path, delay, True, len(log.rewards), time.perf_counter() - start,
                       q_table, log.rewards, log.steps, log.converged, log.repairs)
