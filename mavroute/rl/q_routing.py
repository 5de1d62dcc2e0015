"""Q-routing (Boyan & Littman, "Packet routing in dynamically changing networks: a
reinforcement learning approach", NIPS 1993), the classic baseline.

Q_x(d, y) is node x's estimate of the time to deliver a packet to d when it sends it to its
neighbour y. Node x sends to argmin_y Q_x(d, y) (epsilon-greedy here, epsilon 0.1) and, when
y answers with its own best estimate, updates

    Q_x(d, y) <- Q_x(d, y) + lr (T_xy + min_z Q_y(d, z) - Q_x(d, y)),    lr = 0.5,

with min_z Q_d(d, z) = 0 at the destination. One packet is one episode. The estimates start at
0 (:data:`mavroute.rl.config.Q_ROUTING`).

It shares the episode loop and the policy of the other learners: the shared table stores
q_values[x, y] = -100 Q_x(d, y) (reward units, higher is better), so argmax over q_values is
argmin over Q_x(d, .). In these units the update above is Q-learning with gamma = 1; the code
below is written in Boyan & Littman's terms, in seconds.
"""

from __future__ import annotations

import numpy as np

from .config import LearnerParams
from .mdp import REWARD_SCALE


def update(q_values: np.ndarray, traces, s: int, a: int, r: float,
           q_next: np.ndarray | None, a_next: int, params: LearnerParams) -> float:
    """One Q-routing update for the hop x = s -> y = a; returns the error in reward units.

    Arguments as :func:`mavroute.rl.sarsa_lambda.update` (``traces`` and ``a_next`` unused):
    ``r`` is the objective reward -100 T_xy, ``q_next`` is node y's row (its estimates, negated
    and scaled), ``params.alpha`` is the learning rate lr.

    Examples
    --------
    Q_0(d=2, 1) = 0, T_01 = 1 s, and node 1's best estimate is 3 s: 0 + 0.5 (1 + 3 - 0) = 2 s.

    >>> inf = np.inf
    >>> q_values = np.array([[-inf, 0.0, -inf], [-400.0, -inf, -300.0], [-inf, -inf, -inf]])
    >>> _ = update(q_values, None, 0, 1, -100.0, q_values[1], 2,
    ...            LearnerParams(alpha=0.5, gamma=1.0))
    >>> float(-q_values[0, 1] / 100)
    2.0
    """
    t_xy_s = -r / REWARD_SCALE
    estimate_s = -q_values[s, a] / REWARD_SCALE                            # Q_x(d, y)
    best_from_y_s = 0.0 if q_next is None else -q_next.max() / REWARD_SCALE  # min_z Q_y(d, z)
    error_s = t_xy_s + best_from_y_s - estimate_s
    estimate_s += params.alpha * error_s                            # Boyan & Littman update
    q_values[s, a] = -REWARD_SCALE * estimate_s
    return float(-REWARD_SCALE * error_s)
