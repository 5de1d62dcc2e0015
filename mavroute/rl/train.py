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
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ..delay import path_delay_s
from ..routing import optimal_route
from . import q_learning, q_routing, sarsa, sarsa_lambda
from .config import Q_ROUTING, TUNED, LearnerParams
from .mdp import QTable, RoutingMDP, initial_q, warm_start_q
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
        Return and number of steps of each episode.
    converged : bool
        The stopping rule fired (greedy path reached the destination with vanishing TD errors)
        before the episode budget ran out. Always False when ``episodes`` was given.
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


def run_episode(q: np.ndarray, mdp: RoutingMDP, source: int, update: Callable,
                params: LearnerParams, rng: np.random.Generator,
                traces: sarsa_lambda.Traces, max_steps: int) -> tuple[float, int]:
    """One episode from ``source`` until the destination or ``max_steps`` hops.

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


def greedy_path_is_stable(q: np.ndarray, mdp: RoutingMDP, source: int, gamma: float,
                          td_tol: float) -> bool:
    """The stopping rule: the greedy path reaches the destination and its TD errors vanish.

    "Vanish" means every TD error (17) along the path is at most ``td_tol`` times the
    magnitude of the path's return. With an optimistic Q (never below the true value) this
    certifies the path: Q(source, first hop) >= the best return, and it equals this path's.
    """
    path = greedy_path(q, source, mdp.destination)
    if path is None:
        return False
    rewards = mdp.rewards(path)
    td = path_td_errors(q, path, rewards, gamma)
    return bool(np.abs(td).max() <= td_tol * abs(rewards.sum()))


def train(q: np.ndarray, mdp: RoutingMDP, source: int, algorithm: str, params: LearnerParams,
          rng: np.random.Generator, episodes: int | None = None,
          after_episode: Callable[[np.ndarray], bool] | None = None
          ) -> tuple[list[float], list[int], bool]:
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
        Exactly this many episodes. None: the stopping rule
        (:func:`greedy_path_is_stable`), at most ``params.episode_budget`` episodes.
    after_episode : callable, optional
        Called with ``q`` after every episode; returning True stops training.

    Returns
    -------
    (rewards, steps, converged)
        Per-episode returns and steps, and whether the stopping rule fired.
    """
    update = UPDATES[algorithm]
    traces = sarsa_lambda.Traces()
    max_steps = params.max_steps or mdp.n
    budget = params.episode_budget if episodes is None else episodes
    rewards: list[float] = []
    steps: list[int] = []
    for _ in range(budget):
        episode_return, n_steps = run_episode(q, mdp, source, update, params, rng, traces,
                                              max_steps)
        rewards.append(episode_return)
        steps.append(n_steps)
        if after_episode is not None and after_episode(q):
            break
        if episodes is None and greedy_path_is_stable(q, mdp, source, params.gamma,
                                                      params.td_tol):
            return rewards, steps, True
    return rewards, steps, False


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
    q = initial_q(mdp, params.q_init)
    if warm_start is not None:
        q = warm_start_q(warm_start, mdp, q)
    table = QTable(q, destination, reward, algorithm)
    if source == destination:
        return LearnResult([source], 0.0, True, 0, time.perf_counter() - start, table)
    if not mdp.reachable(source):
        return LearnResult(None, float("inf"), False, 0, time.perf_counter() - start, table)
    rng = np.random.default_rng(seed)
    rewards, steps, converged = train(q, mdp, source, algorithm, params, rng, episodes)
    path = greedy_path(q, source, destination)
    delay = path_delay_s(mdp.delay_s, path) if path is not None else float("inf")
    return LearnResult(path, delay, True, len(rewards), time.perf_counter() - start, table,
                       rewards, steps, converged)


def episodes_to_optimal(delay_s: np.ndarray, source: int, destination: int,
                        algorithm: str = "sarsa-lambda", params: LearnerParams | None = None,
                        budget: int | None = None, seed: int = 0,
                        warm_start: QTable | None = None, reward: str = "objective",
                        rel_tol: float = 1e-9) -> int | None:
    """Episodes until the greedy path settles on a Dijkstra-optimal path (the paper's claim).

    Training runs as in :func:`learn_route` (stopping rule, at most ``budget`` episodes). After
    every episode the greedy path is compared with :func:`mavroute.routing.optimal_route` under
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
    _check(delay_s, source, destination, algorithm, reward)
    params = params or default_params(algorithm)
    if budget is not None:
        params = params.with_(episode_budget=budget)
    best_s = optimal_route(np.asarray(delay_s, dtype=float), source, destination).delay_s
    if not np.isfinite(best_s):
        return None
    mdp = RoutingMDP(delay_s, destination, reward)
    q = initial_q(mdp, params.q_init)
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

    train(q, mdp, source, algorithm, params, np.random.default_rng(seed), after_episode=record)
    return settled
