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

import importlib.util

from .config import PAPER, Q_ROUTING, TUNED, LearnerParams
from .evaluate import episodes_to_optimal, measure_convergence
from .mdp import REWARDS, QTable, RoutingMDP
from .train import ALGORITHMS, LearnResult, learn_route

if importlib.util.find_spec("gymnasium") is not None:   # optional: the `rl` extra
    from .env import RoutingEnv  # noqa: F401  (importing it registers mavroute/Routing-v0)

__all__ = ["ALGORITHMS", "REWARDS", "LearnResult", "LearnerParams", "PAPER", "QTable",
           "Q_ROUTING", "RoutingMDP", "TUNED", "episodes_to_optimal", "learn_route",
           "measure_convergence"]
if "RoutingEnv" in globals():
    __all__.append("RoutingEnv")
