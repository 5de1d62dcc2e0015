"""The shared episode loop, the stopping rule, and the public entry point :func:`learn_route`.

Every learner runs the same loop (Algorithm 1); only its update rule differs:

    for each episode:
        E = 0; s = source; a = epsilon-greedy(Q, s)                       (20)
        repeat until s' is the destination or the step bound is hit:
            take a, observe r (13) and s'
            a' = epsilon-greedy(Q, s')                                    (20)
            update(Q, E, s, a, r, Q(s', .), a')  Sarsa(lambda) (17)-(19), Sarsa (16)-(17),
                                                 Q-learning, Q-routing
            s, a = s', a'

Stopping rule (``learn_route(episodes=None)``): after each episode, extract the loop-free greedy
path; stop when it reaches the destination and every TD error along it vanishes. With
``LearnerParams.certify`` the rule also checks that no pair that could lie on a better path is
below its one-step optimistic backup, and repairs any such pair with an exploring-start episode
(start at its state, take its action, then follow the policy). With an optimistic initial Q the
path it stops on is then optimal, whatever lambda did on the way.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ..delay import path_delay_s
from ..optimum import optimal_route
from . import q_learning, q_routing, sarsa, sarsa_lambda
from .config import Q_ROUTING, TUNED, LearnerParams
from .mdp import REWARD_SCALE, QTable, RoutingMDP, hops_to, initial_q, warm_start_q
from .policy import NO_ACTION, epsilon_greedy, greedy_path, path_td_errors

ALGORITHMS = ("sarsa-lambda", "sarsa", "q-learning", "q-routing")
UPDATES: dict[str, Callable] = {
    "sarsa-lambda": sarsa_lambda.update,
    "sarsa": sarsa.update,
    "q-learning": q_learning.update,
    "q-routing": q_routing.update,
}
"""Algorithm name -> its update rule ``update(q, traces, s, a, r, q_next, a_next, params)``."""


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
    q : QTable
        The learned Q-values; pass as ``warm_start`` after the network changes.
    rewards, steps : list
        Return and number of steps of each episode (repair episodes start elsewhere; see
        ``repairs``).
    converged : bool
        The stopping rule fired (greedy path reached the destination with vanishing TD errors)
        before the episode budget ran out. Always False when ``episodes`` was given.
    repairs : int
        How many of the episodes were exploring starts that repaired underestimated pairs
        (``LearnerParams.certify``).
    """

    path: list[int] | None
    delay_s: float
    reachable: bool
    episodes: int
    train_s: float
    q: QTable
    rewards: list[float] = field(default_factory=list)
    steps: list[int] = field(default_factory=list)
    converged: bool = False
    repairs: int = 0


def run_episode(q: np.ndarray, mdp: RoutingMDP, source: int, update: Callable,
                params: LearnerParams, rng: np.random.Generator,
                traces: sarsa_lambda.Traces, max_steps: int,
                first_action: int | None = None) -> tuple[float, int]:
    """One episode from ``source`` until the destination or ``max_steps`` hops.

    ``first_action`` forces the first hop (an exploring start); the policy (20) takes every
    other one.

    Returns
    -------
    (float, int)
        The (undiscounted) return and the number of steps.
    """
    reward = mdp.reward_matrix
    destination = mdp.destination
    epsilon = params.epsilon
    # Visited nodes get -inf added to their column, so a revisit is never chosen while
    # another action is left (a dead end falls back to the unmasked row).
    blocked = np.zeros(mdp.n) if params.mask_revisits else None

    def actions_of(s: int) -> np.ndarray:
        """Q(s, .) over the actions the policy may take from s in this episode."""
        if blocked is None:
            return q[s]
        blocked[s] = -np.inf
        row = q[s] + blocked
        return row if row.max() > -np.inf else q[s]

    traces.clear()                                                    # E = 0
    s = source
    a = epsilon_greedy(actions_of(s), epsilon, rng)                   # (20)
    if first_action is not None:
        a = first_action
    episode_return = 0.0
    for step in range(1, max_steps + 1):
        r = reward[s, a]                                              # (13)
        episode_return += r
        if a == destination:                                          # terminal: Q = 0
            update(q, traces, s, a, r, None, NO_ACTION, params)
            return episode_return, step
        q_next = actions_of(a)
        a_next = epsilon_greedy(q_next, epsilon, rng)                 # (20)
        update(q, traces, s, a, r, q_next, a_next, params)
        s, a = a, a_next
    return episode_return, max_steps


@dataclass
class TrainLog:
    """What :func:`train` did: per-episode returns and steps, and how it ended."""

    rewards: list[float] = field(default_factory=list)
    steps: list[int] = field(default_factory=list)
    converged: bool = False
    """The stopping rule fired."""
    repairs: int = 0
    """Exploring-start episodes run to repair underestimated pairs (see :func:`train`)."""


def tolerance(mdp: RoutingMDP, path_return: float, td_tol: float) -> float:
    """Absolute TD tolerance: ``td_tol`` times the path's return, or times one cheapest hop."""
    return td_tol * max(abs(path_return), mdp.cheapest_hop_reward)


def greedy_path_is_stable(q: np.ndarray, mdp: RoutingMDP, source: int, gamma: float,
                          td_tol: float) -> tuple[float, float] | None:
    """The stopping rule: the greedy path reaches the destination and its TD errors vanish.

    "Vanish" means every TD error (17) along the path is at most :func:`tolerance`.

    Returns
    -------
    (float, float) or None
        The path's return and the tolerance used when the rule holds, else None.
    """
    path = greedy_path(q, source, mdp.destination)
    if path is None:
        return None
    rewards = mdp.rewards(path)
    path_return = float(rewards.sum())
    tol = tolerance(mdp, path_return, td_tol)
    td = path_td_errors(q, path, rewards, gamma)
    return (path_return, tol) if np.abs(td).max() <= tol else None


def underestimated_pairs(q: np.ndarray, mdp: RoutingMDP, gamma: float, tol: float,
                         relevant: np.ndarray | None = None) -> list[tuple[int, int]]:
    """Pairs whose value is below their one-step optimistic backup: r + gamma max Q(s', .) - Q > tol.

    If no pair is, Q >= TQ for the Bellman optimality operator T, hence Q >= Q* (T is monotone
    and its iterates converge to Q*), so a greedy path with vanishing TD errors is optimal.
    Sarsa(lambda)'s traces can break this: a disappointing hop late in an episode lowers the
    earlier pairs by gamma lambda delta even when the node after them has a better action left.

    Only pairs in ``relevant`` are checked, when given (see :func:`best_through`).

    Returns
    -------
    list of (state, action)
        Ordered from the destination outwards (by hops to go of the action), so that a pair is
        repaired after the pairs its backup depends on.
    """
    if relevant is None:
        relevant = mdp.actions
    rows = np.flatnonzero(relevant.any(axis=1))
    if rows.size == 0:
        return []
    best_next = q.max(axis=1)
    best_next[mdp.destination] = 0.0
    with np.errstate(invalid="ignore"):            # -inf - -inf where there is no action
        backup = mdp.reward_matrix[rows] + gamma * best_next[None, :]
        low = ((backup - q[rows]) > tol) & relevant[rows]
    k, cols = np.nonzero(low)
    order = np.lexsort((rows[k], mdp.hops_to_go[cols]))
    return [(int(rows[k[i]]), int(cols[i])) for i in order]


def _still_low(q: np.ndarray, mdp: RoutingMDP, s: int, a: int, gamma: float,
               tol: float) -> bool:
    """Whether pair (s, a) is still below its one-step optimistic backup."""
    best_next = 0.0 if a == mdp.destination else q[a].max()
    return mdp.reward_matrix[s, a] + gamma * best_next - q[s, a] > tol


def best_through(mdp: RoutingMDP, source: int) -> np.ndarray:
    """An optimistic bound on the return of any path from ``source`` that uses pair (x, b).

    Such a path reaches x after at least hops_from(x) hops, the first costing at least the
    source's cheapest link and each other one the cheapest link of the network; from x via b
    it costs at least the hop bound of :func:`initial_q`. ``-inf`` where there is no action.
    A pair whose bound is below a known path's return cannot be on a better path.
    """
    upper = initial_q(mdp, "hop-bound")
    hops_from = hops_to(mdp.actions.T, source)
    first_s = mdp.delay_s[source].min()
    cheapest_s = mdp.cheapest_hop_reward / REWARD_SCALE
    with np.errstate(invalid="ignore"):
        prefix_s = np.where(hops_from >= 1, first_s + (hops_from - 1.0) * cheapest_s, 0.0)
        return upper - REWARD_SCALE * prefix_s[:, None]


def train(q: np.ndarray, mdp: RoutingMDP, source: int, algorithm: str, params: LearnerParams,
          rng: np.random.Generator, episodes: int | None = None,
          after_episode: Callable[[np.ndarray], bool] | None = None) -> TrainLog:
    """Train ``q`` in place.

    Parameters
    ----------
    q : ndarray, shape (n, n)
    mdp : RoutingMDP
    source : int
    algorithm : str
        One of :data:`ALGORITHMS`.
    params : LearnerParams
    rng : numpy.random.Generator
    episodes : int, optional
        Exactly this many episodes from the source, no stopping rule. None: train until the
        stopping rule (:func:`greedy_path_is_stable`) holds, at most ``params.episode_budget``
        episodes. With ``params.certify`` the rule also requires that no pair is
        :func:`underestimated_pairs`; each one found gets an exploring-start episode (start at
        its state, take its action, then follow the policy), after which training goes on.
        Undiscounted, pairs that cannot lie on a path better than the greedy one
        (:func:`best_through`) are left out of that check.
    after_episode : callable, optional
        Called with ``q`` after every episode; returning True stops training.

    Returns
    -------
    TrainLog
    """
    update = UPDATES[algorithm]
    traces = sarsa_lambda.Traces()
    max_steps = params.max_steps or mdp.n
    budget = params.episode_budget if episodes is None else episodes
    log = TrainLog()
    bound = None

    def episode(start: int, first_action: int | None = None) -> bool:
        episode_return, n_steps = run_episode(q, mdp, start, update, params, rng, traces,
                                              max_steps, first_action)
        log.rewards.append(float(episode_return))
        log.steps.append(n_steps)
        return after_episode is not None and after_episode(q)

    while len(log.rewards) < budget:
        if episode(source):
            return log
        if episodes is not None:
            continue
        stable = greedy_path_is_stable(q, mdp, source, params.gamma, params.td_tol)
        if stable is None:
            continue
        path_return, tol = stable
        suspects = []
        if params.certify:
            # Undiscounted, only pairs that could lie on a better path need checking.
            relevant = None
            if params.gamma == 1.0:
                if bound is None:
                    bound = best_through(mdp, source)
                relevant = bound >= path_return - tol     # False where there is no action
            suspects = underestimated_pairs(q, mdp, params.gamma, tol, relevant)
        if not suspects:
            log.converged = True
            return log
        for state, action in suspects:
            if len(log.rewards) >= budget:
                break
            if not _still_low(q, mdp, state, action, params.gamma, tol):
                continue                    # an earlier repair episode fixed it already
            log.repairs += 1
            if episode(state, action):
                return log
    return log


def _check(delay_s, source, destination, algorithm, reward) -> None:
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


def learn_route(delay_s: np.ndarray, source: int, destination: int,
                algorithm: str = "sarsa-lambda", params: LearnerParams | None = None,
                episodes: int | None = None, seed: int = 0, warm_start: QTable | None = None,
                reward: str = "objective") -> LearnResult:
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
        Train exactly this many episodes; None trains until the stopping rule fires or
        ``params.episode_budget`` episodes are used.
    seed : int
        Seeds the exploration; the result is deterministic for a given seed.
    warm_start : QTable, optional
        A previous result's ``q`` for the same destination (e.g. before an attack). Actions
        that no longer exist are removed; the rest keep their values.
    reward : {"objective", "paper"}
        See :mod:`mavroute.rl.mdp`.

    Returns
    -------
    LearnResult
        ``reachable`` is False (with ``path`` None and ``episodes`` 0) when the destination
        cannot be reached; no episode is run then.

    Raises
    ------
    ValueError
        For an index out of range, an unknown algorithm or reward, or a mismatched warm start.

    Examples
    --------
    >>> inf = np.inf
    >>> d = np.array([[inf, 1.0, 5.0], [1.0, inf, 1.0], [5.0, 1.0, inf]])
    >>> res = learn_route(d, 0, 2)
    >>> res.path, res.delay_s, res.reachable
    ([0, 1, 2], 2.0, True)
    """
    start = time.perf_counter()
    _check(delay_s, source, destination, algorithm, reward)
    params = params or default_params(algorithm)
    mdp = RoutingMDP(delay_s, destination, reward)
    q = initial_q(mdp, params.q_init, params.gamma)
    if warm_start is not None:
        q = warm_start_q(warm_start, mdp, q)
    table = QTable(q, destination, reward, algorithm)
    if source == destination:
        return LearnResult([source], 0.0, True, 0, time.perf_counter() - start, table,
                           converged=True)
    if not mdp.reachable(source):
        return LearnResult(None, float("inf"), False, 0, time.perf_counter() - start, table)
    rng = np.random.default_rng(seed)
    log = train(q, mdp, source, algorithm, params, rng, episodes)
    path = greedy_path(q, source, destination)
    delay = path_delay_s(mdp.delay_s, path) if path is not None else float("inf")
    return LearnResult(path, delay, True, len(log.rewards), time.perf_counter() - start, table,
                       log.rewards, log.steps, log.converged, log.repairs)


def episodes_to_optimal(delay_s: np.ndarray, source: int, destination: int,
                        algorithm: str = "sarsa-lambda", params: LearnerParams | None = None,
                        budget: int | None = None, seed: int = 0,
                        warm_start: QTable | None = None, reward: str = "objective",
                        rel_tol: float = 1e-9) -> int | None:
    """Episodes until the greedy path settles on a Dijkstra-optimal path (the paper's claim).

    Training runs as in :func:`learn_route` (stopping rule, at most ``budget`` episodes). After
    every episode the greedy path is compared with :func:`mavroute.optimum.optimal_route` under
    objective (7), whatever ``reward`` is trained on. The answer is the episode from which the
    greedy path is optimal at every check until training ends; a path that is optimal once by
    chance and then left does not count.

    Parameters
    ----------
    budget : int, optional
        Episode budget; default ``params.episode_budget``.
    rel_tol : float
        A path within ``rel_tol`` of the optimal delay counts as optimal.

    Returns
    -------
    int or None
        Episodes (0 when the initial Q already points the optimal way and stays so); None when
        training ends on a non-optimal path or the destination is unreachable.
    """
    return measure_convergence(delay_s, source, destination, algorithm, params, budget, seed,
                               warm_start, reward, rel_tol)[0]


def measure_convergence(delay_s: np.ndarray, source: int, destination: int,
                        algorithm: str = "sarsa-lambda", params: LearnerParams | None = None,
                        budget: int | None = None, seed: int = 0,
                        warm_start: QTable | None = None, reward: str = "objective",
                        rel_tol: float = 1e-9) -> tuple[int | None, TrainLog]:
    """:func:`episodes_to_optimal` and the :class:`TrainLog` of the same training run
    (``len(log.rewards)`` is the number of episodes the stopping rule used)."""
    _check(delay_s, source, destination, algorithm, reward)
    params = params or default_params(algorithm)
    if budget is not None:
        params = params.with_(episode_budget=budget)
    if source == destination:
        return 0, TrainLog(converged=True)
    best_s = optimal_route(np.asarray(delay_s, dtype=float), source, destination).delay_s
    if not np.isfinite(best_s):
        return None, TrainLog()
    mdp = RoutingMDP(delay_s, destination, reward)
    q = initial_q(mdp, params.q_init, params.gamma)
    if warm_start is not None:
        q = warm_start_q(warm_start, mdp, q)
    limit_s = best_s * (1.0 + rel_tol)

    def optimal(values: np.ndarray) -> bool:
        path = greedy_path(values, source, destination)
        return path is not None and path_delay_s(mdp.delay_s, path) <= limit_s

    settled = 0 if optimal(q) else None
    episode = 0

    def record(values: np.ndarray) -> bool:
        nonlocal settled, episode
        episode += 1
        if not optimal(values):
            settled = None
        elif settled is None:
            settled = episode
        return False

    log = train(q, mdp, source, algorithm, params, np.random.default_rng(seed),
                after_episode=record)
    return settled, log
