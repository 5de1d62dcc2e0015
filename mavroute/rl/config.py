"""The learners' hyperparameters: one frozen dataclass and its named presets.

The dataclass defaults are the paper's values (Sec. IV-A, Algorithm 1); each field's comment
gives the project's tuned value beside it. Three presets are named:

- :data:`PAPER`: exactly the paper, gamma 0.9, alpha 0.01, lambda 0.9, epsilon 0.001, Q = 0.
- :data:`TUNED`: the project default (``learn_route(params=None)``). Why each value differs from
  the paper is said on the field and measured in ``tools/bench/rl.py``.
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

    Defaults are the paper's; ``# tuned:`` gives the value of :data:`TUNED`.
    """

    gamma: float = 0.9  # tuned: 1.0
    """Discount, eq. (17). Episodes always terminate (destination or step bound), so the
    undiscounted return is finite, and only gamma = 1 makes the learned optimum the least-delay
    path of objective (7): with gamma < 1 a path whose costly hops come late looks cheaper."""
    alpha: float = 0.01  # tuned: 0.5
    """Step size, eq. (16)/(19). The MDP is deterministic, so a large step is safe."""
    lam: float = 0.9  # tuned: 0.5
    """lambda of the eligibility traces, eq. (19): E <- gamma lambda E. Sarsa(lambda) only."""
    epsilon: float = 0.001  # tuned: 0.0
    """Exploration probability of the epsilon-greedy policy, eq. (20). With an optimistic
    initial Q, the greedy policy explores on its own (optimism in the face of uncertainty)."""
    q_init: str = "zero"  # tuned: "hop-bound"
    """Initial Q, one of :data:`Q_INITS`."""
    mask_revisits: bool = False  # tuned: True
    """Forbid actions that return to a node already visited in this episode (unless no other
    action is left). A least-delay path never revisits a node, since every hop costs > 0."""
    max_steps: int | None = None
    """Step bound per episode; None means the number of nodes (a loop-free path has fewer hops).
    The paper gives none."""
    episode_budget: int = 3000
    """Episodes the stopping rule may use at most (``learn_route(episodes=None)``)."""
    td_tol: float = 1e-3
    """Stopping rule: stop once the greedy path reaches the destination and every TD error along
    it is at most ``td_tol`` times the path's return."""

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

TUNED = LearnerParams(gamma=1.0, alpha=0.5, lam=0.2, epsilon=0.0, q_init="hop-bound",
                      mask_revisits=True, td_tol=1e-6)
"""The project default. See each field of :class:`LearnerParams` for why."""

Q_ROUTING = LearnerParams(gamma=1.0, alpha=0.5, lam=0.0, epsilon=0.1, q_init="zero")
"""Boyan & Littman's Q-routing baseline: learning rate 0.5, epsilon 0.1, estimates start at 0."""
