"""The learners' hyperparameters: one frozen dataclass and its named presets.

The dataclass defaults are the paper's values (Sec. IV-A, Algorithm 1); each field's comment
gives the project's tuned value beside it. Three presets are named:

- :data:`PAPER`: exactly the paper, gamma 0.9, alpha 0.01, lambda 0.9, epsilon 0.001, Q = 0.
- :data:`TUNED`: the project default (``learn_route(params=None)``). Why each value differs from
  the paper is said on the field and measured by ``python -m mavroute.rl.bench``.
- :data:`Q_ROUTING`: the Boyan & Littman (NIPS 1993) baseline, learning rate 0.5, epsilon 0.1.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

Q_INITS = ("zero", "hop-bound")
"""How Q is initialised (Algorithm 1 allows any initial Q):

- ``"zero"``: Q = 0, as the paper does.
- ``"hop-bound"``: an optimistic, admissible lower bound on the remaining delay, built from the
  delay matrix alone (hop counts times the cheapest hop); see :func:`mavroute.rl.mdp.initial_q`.
"""


@dataclass(frozen=True, slots=True)
class LearnerParams:
    """Hyperparameters of Sarsa(lambda), Sarsa, Q-learning and Q-routing.

    Defaults are the paper's; ``# tuned:`` gives the value of :data:`TUNED`. Figures quoted
    below come from ``python -m mavroute.rl.bench`` (200 seeded flows per N).
    """

    gamma: float = 0.9  # tuned: 1.0
    """Discount, eq. (17). Episodes always end (destination or step bound), so the undiscounted
    return is finite, and only gamma = 1 makes the learned optimum the least-delay path of
    objective (7): with gamma < 1 a path whose costly hops come late looks cheaper (gamma 0.9,
    otherwise tuned: 98 / 96.5 / 87.5 % of flows exactly optimal at N = 20 / 100 / 250)."""
    alpha: float = 0.01  # tuned: 1.0
    """Step size, eq. (16)/(19). The MDP is deterministic (a hop's reward and next state never
    vary), so nothing needs averaging. alpha 0.5 spends its episodes halving TD errors: median
    17-18 episodes per flow at N = 100 / 250 against 1-2 for alpha 1."""
    lam: float = 0.9  # tuned: 0.2
    """lambda of the eligibility traces, eq. (19): E <- gamma lambda E. Sarsa(lambda) only.
    With an optimistic Q the traces carry a disappointing late hop back to earlier pairs even
    when the node after them had a better action, pushing them below their true value; without
    :attr:`certify` that left 0.1-0.7 % of 4000 N = 20 / 50 flows suboptimal (more as lambda
    grows, none at lambda 0). With :attr:`certify` every such pair costs a repair episode:
    cold recovery at N = 250 takes a median 16.5 / 21 / 27.5 / 39.5 episodes for lambda
    0 / 0.05 / 0.1 / 0.2. In exchange the traces reach the optimal path sooner (mean 14.2
    against 16.2 episodes at N = 250, multi-hop flows). 0.2 keeps them doing that work at a cost
    well inside the time budget."""
    epsilon: float = 0.001  # tuned: 0.0
    """Exploration probability of the epsilon-greedy policy, eq. (20). An optimistic initial
    Q explores by itself (every untried action looks better than a tried one); random
    exploration on top only adds detours (epsilon 0.01 and certification: the same optimality,
    the same or more episodes)."""
    q_init: str = "zero"  # tuned: "hop-bound"
    """Initial Q, one of :data:`Q_INITS`. The lever that pays most: at N = 250 with Q = 0 (and
    everything else tuned) a flow takes a median 277 episodes and 310 ms; with the hop bound,
    2 episodes and 1 ms."""
    mask_revisits: bool = False  # tuned: False
    """Forbid actions that return to a node already visited in this episode (unless no other
    action is left). Measured, it does not pay with the hop-bound Q (same optimality, same
    episodes, slightly slower), so the default leaves it off."""
    max_steps: int | None = None
    """Step bound per episode; None means the number of nodes (a loop-free path has fewer hops).
    The paper gives none."""
    certify: bool = False  # tuned: True
    """Stopping rule, second half: also require Q >= TQ (no pair below its one-step optimistic
    backup) on every pair that could lie on a better path, repairing each violation with an
    exploring-start episode. With an optimistic initial Q the stopped greedy path is then
    provably optimal; without it the traces (see :attr:`lam`) occasionally leave a better hop
    underestimated and never retried. Costs about 0.4 ms per flow at N = 250."""
    episode_budget: int = 3000
    """Episodes the stopping rule may use at most (``learn_route(episodes=None)``)."""
    td_tol: float = 1e-3  # tuned: 1e-6
    """Stopping rule: stop once the greedy path reaches the destination and every TD error along
    it is at most ``td_tol`` times the path's return (or one cheapest hop, if larger). 1e-3
    leaves near-ties unresolved (N = 250: 99.5 % exact, worst +0.03 %)."""

    def __post_init__(self):
        if not 0.0 < self.gamma <= 1.0:
            raise ValueError(f"gamma must be in (0, 1], got {self.gamma}")
        if not 0.0 < self.alpha <= 1.0:
            raise ValueError(f"alpha must be in (0, 1], got {self.alpha}")
        if not 0.0 <= self.lam <= 1.0:
            raise ValueError(f"lam must be in [0, 1], got {self.lam}")
        if not 0.0 <= self.epsilon <= 1.0:
            raise ValueError(f"epsilon must be in [0, 1], got {self.epsilon}")
        if self.q_init not in Q_INITS:
            raise ValueError(f"q_init must be one of {Q_INITS}, got {self.q_init!r}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {self.max_steps}")
        if self.episode_budget < 1:
            raise ValueError(f"episode_budget must be >= 1, got {self.episode_budget}")
        if self.td_tol < 0:
            raise ValueError(f"td_tol must be >= 0, got {self.td_tol}")

    def with_(self, **changes) -> "LearnerParams":
        """A copy with ``changes`` applied (validated again)."""
        return replace(self, **changes)


PAPER = LearnerParams()
"""The paper's values (Sec. IV-A): gamma 0.9, alpha 0.01, lambda 0.9, epsilon 0.001, Q = 0."""

TUNED = LearnerParams(gamma=1.0, alpha=1.0, lam=0.2, epsilon=0.0, q_init="hop-bound",
                      certify=True, td_tol=1e-6)
"""The project default: undiscounted, alpha 1, lambda 0.2, greedy, optimistic hop-bound Q,
certified stopping rule. See each field of :class:`LearnerParams` for why."""

Q_ROUTING = LearnerParams(gamma=1.0, alpha=0.5, lam=0.0, epsilon=0.1, q_init="zero")
"""Boyan & Littman's Q-routing baseline: learning rate 0.5, epsilon 0.1, estimates start at 0."""
