"""What the learner does next: the epsilon-greedy policy (22) and the greedy path it converges to.

One policy serves Sarsa(lambda), Sarsa, Q-learning and Q-routing. A Q row holds ``-inf`` where
there is no action (no link, or an action masked for this episode).
"""

from __future__ import annotations

import numpy as np

NO_ACTION = -1
"""Returned by :func:`epsilon_greedy` when the row has no action at all."""


def epsilon_greedy(q_row: np.ndarray, epsilon: float, rng: np.random.Generator) -> int:
    """Eq. (22): with probability epsilon a uniformly random action, else argmax_a Q(s, a).

    Ties between greedy actions are broken uniformly at random (with Q = 0 everywhere, as in
    the paper's initialisation, the first action would otherwise always win).

    Parameters
    ----------
    q_row : ndarray, shape (n,)
        Q(s, .), ``-inf`` where there is no action.
    epsilon : float
        Exploration probability.
    rng : numpy.random.Generator

    Returns
    -------
    int
        The chosen next hop, or :data:`NO_ACTION` when every entry is ``-inf``.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> epsilon_greedy(np.array([-np.inf, -2.0, -1.0]), 0.0, rng)
    2
    """
    best = q_row.max()
    if best == -np.inf:
        return NO_ACTION
    if epsilon > 0.0 and rng.random() < epsilon:
        allowed = np.flatnonzero(q_row > -np.inf)
        return int(allowed[rng.integers(allowed.size)])
    ties = np.flatnonzero(q_row == best)
    if ties.size == 1:
        return int(ties[0])
    return int(ties[rng.integers(ties.size)])


def greedy_path(q_values: np.ndarray, source: int, destination: int) -> list[int] | None:
    """The loop-free greedy path: from ``source``, always the best-valued unvisited next hop.

    Parameters
    ----------
    q_values : ndarray, shape (n, n)
        Q(s, a), ``-inf`` where there is no action.
    source, destination : int

    Returns
    -------
    list of int or None
        Indices from source to destination; None when the greedy walk gets stuck (every
        neighbour already visited), i.e. Q does not yet describe a route.

    Examples
    --------
    >>> inf = np.inf
    >>> q_values = np.array([[-inf, -2.0, -3.0], [-1.0, -inf, -1.0], [-inf, -inf, -inf]])
    >>> greedy_path(q_values, 0, 2)
    [0, 1, 2]
    """
    path = [source]
    blocked = np.zeros(q_values.shape[0])
    node = source
    while node != destination:
        blocked[node] = -np.inf
        row = q_values[node] + blocked
        nxt = int(row.argmax())
        if row[nxt] == -np.inf:
            return None
        path.append(nxt)
        node = nxt
    return path


def path_td_errors(q_values: np.ndarray, path: list[int], rewards: np.ndarray,
                   gamma: float) -> np.ndarray:
    """TD errors (19) of the greedy policy along ``path``: r_t + gamma Q(s', a') - Q(s, a).

    The destination is terminal, so the last hop's target is its reward alone. All zero means
    Q(source, first hop) equals the (discounted) return of the path.
    """
    p = np.asarray(path, dtype=int)
    q_path = q_values[p[:-1], p[1:]]                 # Q(s, a) of each hop taken
    q_next = np.append(q_path[1:], 0.0)              # Q(s', a'); the destination's is 0
    return rewards + gamma * q_next - q_path
