"""Scoring a learner against the Dijkstra optimum: how many episodes it needs to get there.

The learners themselves never read the optimum; only these helpers do, to measure them (the
paper's convergence claim, Fig. 2). Training runs exactly as in
:func:`mavroute.rl.learn_route`; after every episode the greedy path is compared with
:func:`mavroute.optimum.optimal_route` under objective (7).
"""

from __future__ import annotations

import numpy as np

from ..delay import path_delay_s
from ..optimum import optimal_route
from .config import LearnerParams
from .mdp import QTable, RoutingMDP
from .policy import greedy_path
from .train import TrainLog, check_arguments, default_params, starting_q, train


def episodes_to_optimal(delay_s: np.ndarray, source: int, destination: int,
                        algorithm: str = "sarsa-lambda", params: LearnerParams | None = None,
                        budget: int | None = None, seed: int = 0,
                        warm_start: QTable | None = None, reward: str = "objective",
                        rel_tol: float = 1e-9) -> int | None:
    """Episodes until the greedy path settles on a Dijkstra-optimal path (the paper's claim).

    Training runs as in :func:`~mavroute.rl.learn_route` (stopping rule, at most ``budget``
    episodes). After every episode the greedy path is compared with
    :func:`mavroute.optimum.optimal_route` under objective (7), whatever ``reward`` is trained
    on. The answer is the episode from which the greedy path is optimal at every check until
    training ends; a path that is optimal once by chance and then left does not count.

    Parameters
    ----------
    delay_s, source, destination, algorithm, params, seed, warm_start, reward
        As for :func:`~mavroute.rl.learn_route`.
    budget : int, optional
        Episode budget; default ``params.episode_budget``.
    rel_tol : float
        A path within ``rel_tol`` of the optimal delay counts as optimal.

    Returns
    -------
    int or None
        Episodes (0 when the initial Q already points the optimal way and stays so); None when
        training ends on a non-optimal path or the destination is unreachable.

    Examples
    --------
    >>> inf = np.inf
    >>> d = np.array([[inf, 1.0, 5.0], [1.0, inf, 1.0], [5.0, 1.0, inf]])
    >>> episodes_to_optimal(d, 0, 2)        # the hop-bound Q points the optimal way at once
    0
    """
    return measure_convergence(delay_s, source, destination, algorithm, params, budget, seed,
                               warm_start, reward, rel_tol)[0]


def measure_convergence(delay_s: np.ndarray, source: int, destination: int,
                        algorithm: str = "sarsa-lambda", params: LearnerParams | None = None,
                        budget: int | None = None, seed: int = 0,
                        warm_start: QTable | None = None, reward: str = "objective",
                        rel_tol: float = 1e-9) -> tuple[int | None, TrainLog]:
    """:func:`episodes_to_optimal` and the :class:`~mavroute.rl.train.TrainLog` of the same
    training run (``len(log.rewards)`` is the number of episodes the stopping rule used)."""
    check_arguments(delay_s, source, destination, algorithm, reward)
    params = params or default_params(algorithm)
    if budget is not None:
        params = params.with_(episode_budget=budget)
    if source == destination:
        return 0, TrainLog(converged=True)
    best_s = optimal_route(np.asarray(delay_s, dtype=float), source, destination).delay_s
    if not np.isfinite(best_s):
        return None, TrainLog()
    mdp = RoutingMDP(delay_s, destination, reward)
    q_values = starting_q(mdp, params, warm_start)
    limit_s = best_s * (1.0 + rel_tol)

    def optimal(values: np.ndarray) -> bool:
        path = greedy_path(values, source, destination)
        return path is not None and path_delay_s(mdp.delay_s, path) <= limit_s

    settled = 0 if optimal(q_values) else None
    episode = 0

    def record(values: np.ndarray) -> bool:
        nonlocal settled, episode
        episode += 1
        if not optimal(values):
            settled = None
        elif settled is None:
            settled = episode
        return False

    log = train(q_values, mdp, source, algorithm, params, np.random.default_rng(seed),
                after_episode=record)
    return settled, log
