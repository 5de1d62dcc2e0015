"""Learned routing: the MDP of Sec. III-B and Sarsa(lambda), Sarsa, Q-learning, Q-routing.

Learners see only a delay matrix (seconds, ``inf`` where there is no link, row = sender), a
source index and a destination index. The entry point is :func:`learn_route`.
"""

from .config import PAPER, Q_ROUTING, TUNED, LearnerParams
from .mdp import REWARDS, QTable, RoutingMDP
from .train import ALGORITHMS, LearnResult, episodes_to_optimal, learn_route

__all__ = ["ALGORITHMS", "REWARDS", "LearnResult", "LearnerParams", "PAPER", "QTable",
           "Q_ROUTING", "RoutingMDP", "TUNED", "episodes_to_optimal", "learn_route"]
