"""Sarsa, one-step on-policy TD (Algorithm 1 without traces): delta (19), Q update (18)."""

from __future__ import annotations

import numpy as np

from .config import LearnerParams


def update(q_values: np.ndarray, traces, s: int, a: int, r: float,
           q_next: np.ndarray | None, a_next: int, params: LearnerParams) -> float:
    """One Sarsa step (arguments as :func:`mavroute.rl.sarsa_lambda.update`; ``traces`` unused).

    Returns delta.

    Examples
    --------
    >>> q_values = np.zeros((2, 2))
    >>> update(q_values, None, 0, 1, -1.0, None, -1, LearnerParams(alpha=0.5))
    -1.0
    >>> float(q_values[0, 1])
    -0.5
    """
    target = r if q_next is None else r + params.gamma * q_next[a_next]
    delta = target - q_values[s, a]                              # (19)
    q_values[s, a] += params.alpha * delta                       # (18)
    return float(delta)
