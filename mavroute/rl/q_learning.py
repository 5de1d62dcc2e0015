"""Q-learning, off-policy one-step TD: the target bootstraps on max_a' Q(s', a')."""

from __future__ import annotations

import numpy as np

from .config import LearnerParams


def update(q_values: np.ndarray, traces, s: int, a: int, r: float,
           q_next: np.ndarray | None, a_next: int, params: LearnerParams) -> float:
    """One Q-learning step (arguments as :func:`mavroute.rl.sarsa_lambda.update`; ``traces``
    and ``a_next`` unused). Returns delta.

    The max runs over the actions the policy may take from s'. With ``mask_revisits`` that
    excludes the nodes this episode has visited: the state is then really (node, visited set),
    and the max of Q-learning ranges over that state's actions. Taking the max over every
    neighbour instead would bootstrap from hops back to visited nodes, which the masked policy
    never tries, so their optimistic values would never be corrected.

    Examples
    --------
    >>> q_values = np.array([[0.0, -1.0], [-4.0, -2.0]])
    >>> update(q_values, None, 0, 1, -1.0, q_values[1], 0, LearnerParams(alpha=1.0, gamma=1.0))
    -2.0
    >>> float(q_values[0, 1])      # -1 + max(-4, -2)
    -3.0
    """
    target = r if q_next is None else r + params.gamma * q_next.max()
    delta = target - q_values[s, a]                              # (19) with a max target
    q_values[s, a] += params.alpha * delta                       # (18)
    return float(delta)
