"""The learners' hyperparameters: one frozen dataclass and its named presets.

The dataclass defaults are the paper's values (Sec. IV-A, Algorithm 1); each field's comment
gives the project's tuned value beside it. Three presets are named:

- :data:`PAPER`: exactly the paper, gamma 0.9, alpha 0.01, lambda 0.9, epsilon 0.001, Q = 0.
  The paper gives no stopping rule: ``learn_route(episodes=K)`` runs K episodes, and with
  ``episodes=None`` only the uncertified half of the project's rule applies.
- :data:`TUNED`: the project default (``learn_route(params=None)`` and the service). Why each
  value differs from the paper is said on the field; the measurements behind it are in
  ``docs/LEARNERS.md``.
- :data:`Q_ROUTING`: the Boyan & Littman (NIPS 1993) baseline, learning rate 0.5, epsilon 0.1.

Fields marked "ours" are the project's additions to Algorithm 1 (``q_init="hop-bound"``,
``certify``, ``td_tol``, ``mask_revisits``, ``max_steps``, ``episode_budget``).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

Q_INITS = ("zero", "hop-bound")
"""How Q is initialised (Algorithm 1 allows any initial Q):

- ``"zero"``: Q = 0, as the paper does.
- ``"hop-bound"`` (ours): an optimistic, admissible lower bound on the remaining delay, built
  from the delay matrix alone (hop counts times the cheapest hop); see
  :func:`mavroute.rl.mdp.initial_q`.
"""

TRACES = ("accumulating", "replacing")
"""The eligibility trace of Sarsa(lambda) on a visit to (s, a):

- ``"accumulating"``: E(s, a) <- E(s, a) + 1, eq. (20) of the paper.
- ``"replacing"``: E(s, a) <- 1, the variant of Singh and Sutton (1996); the two differ only
  when an episode visits the same (s, a) again while its trace is still nonzero.
"""


@dataclass(frozen=True, slots=True)
class LearnerParams:
    """Hyperparameters of Sarsa(lambda), Sarsa, Q-learning and Q-routing.

    Defaults are the paper's (:data:`PAPER`); ``# tuned:`` gives the value of :data:`TUNED`.

    Examples
    --------
    >>> LearnerParams() == PAPER
    True
    >>> TUNED.alpha, TUNED.gamma, TUNED.certify
    (1.0, 1.0, True)
    >>> PAPER.with_(alpha=0.5).alpha
    0.5
    """

    gamma: float = 0.9  # tuned: 1.0
    """Discount gamma of the TD target, eq. (18)-(19). Episodes always end (destination or step
    bound), so the undiscounted return is finite, and only gamma = 1 makes the learned optimum
    the least-delay path of objective (7): with gamma < 1 a path whose costly hops come late
    looks cheaper."""
    alpha: float = 0.01  # tuned: 1.0
    """Step size, eq. (18) and (21). The MDP is deterministic (a hop's reward and next state
    never vary), so nothing needs averaging: alpha < 1 spends episodes shrinking TD errors
    that alpha 1 removes at once."""
    lam: float = 0.9  # tuned: 0.2
    """lambda of the eligibility traces (20)-(21): E <- gamma lambda E after each update.
    Sarsa(lambda) only. With an optimistic Q the traces carry a disappointing late hop back to
    earlier pairs even when the node after them had a better action, pushing them below their
    true value; without :attr:`certify` that can leave a flow on a suboptimal path (more often
    as lambda grows, never at lambda 0), and with it every such pair costs a repair episode.
    In exchange the traces reach the optimal path in fewer episodes. 0.2 keeps them doing that
    work at a small cost in repairs."""
    traces: str = "accumulating"  # tuned: "accumulating"
    """Sarsa(lambda) only: the trace of a visited pair, one of :data:`TRACES`. Both presets
    keep the paper's accumulating traces (20); docs/LEARNERS.md measures the replacing ones."""
    epsilon: float = 0.001  # tuned: 0.0
    """Exploration probability of the epsilon-greedy policy, eq. (22). An optimistic initial
    Q explores by itself (every untried action looks better than a tried one); random
    exploration on top only adds detours."""
    q_init: str = "zero"  # tuned: "hop-bound"
    """Initial Q, one of :data:`Q_INITS`. The lever that pays most (see docs/LEARNERS.md)."""
    mask_revisits: bool = False  # tuned: False
    """Ours: forbid actions that return to a node already visited in this episode (unless no
    other action is left). It does not pay with the hop-bound Q (same optimality, same
    episodes, slightly slower), so the tuned preset leaves it off."""
    max_steps: int | None = None
    """Ours: step bound per episode; None means the number of nodes (a loop-free path has
    fewer hops). The paper gives none."""
    certify: bool = False  # tuned: True
    """Ours: the certified stopping rule of :mod:`mavroute.rl.certified`. Besides a stable
    greedy path it requires Q >= TQ (no pair below its one-step optimistic backup) on every
    pair that could lie on a better path, repairing each violation with an exploring-start
    episode. With an optimistic initial Q the stopped greedy path is then optimal on the
    given delay matrix; without it the traces (see :attr:`lam`) occasionally leave a better
    hop underestimated and never retried."""
    episode_budget: int = 3000
    """Ours: episodes the stopping rule may use at most (``learn_route(episodes=None)``)."""
    td_tol: float = 1e-3  # tuned: 1e-6
    """Ours: stopping-rule tolerance. Stop once the greedy path reaches the destination and
    every TD error along it is at most ``td_tol`` times the path's return (or one cheapest
    hop, if larger). 1e-3 leaves near-ties unresolved; 1e-6 resolves them."""

    def __post_init__(self):
        if not 0.0 < self.gamma <= 1.0:
            raise ValueError(f"gamma must be in (0, 1], got {self.gamma}")
        if not 0.0 < self.alpha <= 1.0:
            raise ValueError(f"alpha must be in (0, 1], got {self.alpha}")
        if not 0.0 <= self.lam <= 1.0:
            raise ValueError(f"lam must be in [0, 1], got {self.lam}")
        if self.traces not in TRACES:
            raise ValueError(f"traces must be one of {TRACES}, got {self.traces!r}")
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
