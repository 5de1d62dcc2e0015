"""Sarsa, one-step on-policy TD (Algorithm 1 without traces, eq. (16)-(17))."""

from __future__ import annotations

import numpy as np

from .config import LearnerParams


def update(q: np.ndarray, traces, s: int, a: int, r: float, q_next: np.ndarray | None,
           a_next: int, params: LearnerParams) -> float:
    """One Sarsa step (arguments as :func:`mavroute.rl.sarsa_lambda.update`; ``traces`` unused).

    Returns delta.

    Examples
    --------
    >>> q = np.zeros((2, 2))
    >>> update(q, None, 0, 1, -1.0, None, -1, LearnerParams(alpha=0.5))
    -1.0
    >>> float(q[0, 1])
    -0.5
    """
    target = r if q_next is None else r + params.gamma * q_next[a_next]
    delta = target - q[s, a]                                     # (17)
    q[s, a] += params.alpha * delta                              # (16)
    return float(delta)
