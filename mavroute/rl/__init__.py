"""Learned routing: the MDP of Sec. III-B and Sarsa(lambda), Sarsa, Q-learning, Q-routing.

Learners see only a delay matrix (seconds, ``inf`` where there is no link, row = sender), a
source index and a destination index. The entry point is :func:`learn_route`.

- :mod:`~mavroute.rl.config`: :class:`LearnerParams` and the presets :data:`PAPER`,
  :data:`TUNED` (the default) and :data:`Q_ROUTING`;
- :mod:`~mavroute.rl.mdp`: the MDP, its reward (13), the initial Q and :class:`QTable`;
- :mod:`~mavroute.rl.policy`: epsilon-greedy (22) and the greedy path;
- :mod:`~mavroute.rl.sarsa_lambda`, :mod:`~mavroute.rl.sarsa`, :mod:`~mavroute.rl.q_learning`,
  :mod:`~mavroute.rl.q_routing`: the update rules;
- :mod:`~mavroute.rl.train`: the episode loop of Algorithm 1 and :func:`learn_route`;
- :mod:`~mavroute.rl.certified`: the certified stopping rule (the project's addition);
- :mod:`~mavroute.rl.evaluate`: episodes to the Dijkstra optimum (:func:`episodes_to_optimal`);
- :mod:`~mavroute.rl.env`: the same MDP as a Gymnasium environment, :class:`RoutingEnv`
  (``mavroute/Routing-v0``), seen from the UAV holding the packet. It needs the optional
  ``gymnasium`` (the ``rl`` extra); with it installed, importing this package registers it.

What the default learner really is, and the measurements behind its settings, are in
``docs/LEARNERS.md``.
"""

from .config import PAPER, Q_ROUTING, TUNED, LearnerParams
from .evaluate import episodes_to_optimal, measure_convergence
from .mdp import REWARDS, QTable, RoutingMDP
from .train import ALGORITHMS, PAPER_ALGORITHMS, LearnResult, learn_route

__all__ = ["ALGORITHMS", "PAPER_ALGORITHMS", "REWARDS", "LearnResult", "LearnerParams",
           "PAPER", "QTable", "Q_ROUTING", "RoutingEnv", "RoutingMDP", "TUNED",
           "episodes_to_optimal", "learn_route", "measure_convergence"]


def __getattr__(name: str):
    """``RoutingEnv`` on first use: importing :mod:`mavroute.rl.env` loads gymnasium (the
    ``rl`` extra) and registers ``mavroute/Routing-v0``; the service never pays for it."""
    if name == "RoutingEnv":
        from .env import RoutingEnv

        return RoutingEnv
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
