"""The certified stopping rule: the project's addition, not part of the paper's Algorithm 1.

Algorithm 1 runs episodes and gives no rule for when to stop. This module is the rule that
:func:`mavroute.rl.train.train` applies after every episode when ``learn_route`` is called
with ``episodes=None``. It has two halves:

1. **Stable greedy path** (:func:`greedy_path_is_stable`): the loop-free greedy path reaches
   the destination and every TD error (19) along it is within a tolerance, so
   Q(source, first hop) equals the path's return.
2. **Certificate** (``LearnerParams.certify``, on in the tuned preset): a Bellman-residual
   sweep over the model's reward matrix (:func:`underestimated_pairs`). No pair (s, a) that
   could lie on a better path may have r(s, a) + gamma max_a' Q(s', a') - Q(s, a) above the
   tolerance. Each pair that does is repaired by an exploring-start episode (start at s, take
   a, then follow the policy) and the rule is checked again.

What it certifies: with an optimistic initial Q (the hop bound of
:func:`mavroute.rl.mdp.initial_q`) and no residual left, Q >= TQ for the Bellman optimality
operator T of the *known* model, hence Q >= Q*; a greedy path whose own TD errors vanish is
then optimal. That is exactness on the delay matrix the learner was given, the same matrix
Dijkstra reads. The sweep reads every entry of the reward matrix, which a learner that only
sees the hops it takes could not do: with it the default learner is Sarsa(lambda) updates
run as real-time heuristic search (LRTA*/RTDP-like) on a known model. It says nothing about a
world that differs from that model.

Examples
--------
Two one-way routes to node 3: 0 -> 1 -> 3 (2 ms a hop) and 0 -> 2 -> 3 (1 ms a hop). Q is
consistent along the slower route, and Q(0, 2) sits below its backup, so the greedy path is
stable but not certified, and the rule names (0, 2) for repair:

>>> import numpy as np
>>> from mavroute.rl.config import TUNED
>>> from mavroute.rl.mdp import RoutingMDP, initial_q
>>> d = np.full((4, 4), np.inf)
>>> d[0, 1] = d[1, 3] = 2e-3
>>> d[0, 2] = d[2, 3] = 1e-3
>>> mdp = RoutingMDP(d, 3)
>>> q_values = initial_q(mdp, "hop-bound")
>>> q_values[0, 1], q_values[1, 3] = -0.4, -0.2     # exact along 0 -> 1 -> 3
>>> q_values[0, 2] = -1.0                           # true value -0.2: underestimated
>>> verdict = StoppingRule(mdp, 0, TUNED).check(q_values)
>>> verdict.stop, verdict.repairs
(False, [(0, 2)])
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .config import LearnerParams
from .mdp import REWARD_SCALE, RoutingMDP, hops_to
from .policy import greedy_path, path_td_errors


def tolerance(mdp: RoutingMDP, path_return: float, td_tol: float) -> float:
    """Absolute TD tolerance: ``td_tol`` times the path's return, or times one cheapest hop."""
    return td_tol * max(abs(path_return), mdp.cheapest_hop_reward)


def greedy_path_is_stable(q_values: np.ndarray, mdp: RoutingMDP, source: int, gamma: float,
                          td_tol: float) -> tuple[list[int], float, float] | None:
    """First half of the rule: the greedy path reaches the destination and its TD errors vanish.

    "Vanish" means every TD error (19) along the path is at most :func:`tolerance`.

    Returns
    -------
    (list of int, float, float) or None
        The greedy path, its return and the tolerance used when the rule holds, else None.
    """
    path = greedy_path(q_values, source, mdp.destination)
    if path is None:
        return None
    rewards = mdp.rewards(path)
    path_return = float(rewards.sum())
    tol = tolerance(mdp, path_return, td_tol)
    td = path_td_errors(q_values, path, rewards, gamma)
    return (path, path_return, tol) if np.abs(td).max() <= tol else None


def underestimated_pairs(q_values: np.ndarray, mdp: RoutingMDP, gamma: float, tol: float,
                         relevant: np.ndarray | None = None) -> list[tuple[int, int]]:
    """Pairs below their one-step optimistic backup: r + gamma max Q(s', .) - Q(s, a) > tol.

    If no pair is, Q >= TQ for the Bellman optimality operator T, hence Q >= Q* (T is monotone
    and its iterates converge to Q*), so a greedy path with vanishing TD errors is optimal.
    Sarsa(lambda)'s traces can break this: a disappointing hop late in an episode lowers the
    earlier pairs by gamma lambda delta even when the node after them has a better action left.

    Only pairs in ``relevant`` are checked, when given (see :func:`best_through`).

    Returns
    -------
    list of (state, action)
        Ordered from the destination outwards (by hops to go of the action), so that a pair is
        repaired after the pairs its backup depends on.
    """
    if relevant is None:
        relevant = mdp.actions
    rows = np.flatnonzero(relevant.any(axis=1))
    return _underestimated(q_values, mdp, gamma, tol, rows, relevant[rows])


def _underestimated(q_values: np.ndarray, mdp: RoutingMDP, gamma: float, tol: float,
                    rows: np.ndarray, relevant_rows: np.ndarray) -> list[tuple[int, int]]:
    """:func:`underestimated_pairs` given the rows that hold a relevant pair and the
    ``relevant`` mask of those rows only."""
    k, cols = np.nonzero(relevant_rows)            # the relevant pairs, row by row
    if cols.size == 0:
        return []
    states = rows[k]
    if cols.size <= FEW_PAIRS:
        return _underestimated_few(q_values, mdp, gamma, tol, states, cols)
    return _underestimated_many(q_values, mdp, gamma, tol, states, cols)


def _underestimated_many(q_values: np.ndarray, mdp: RoutingMDP, gamma: float, tol: float,
                         states: np.ndarray, cols: np.ndarray) -> list[tuple[int, int]]:
    """:func:`_underestimated` for the pairs ``(states[k], cols[k])``, as array operations."""
    # max Q(s', .) only for the s' of a relevant pair; the destination's is 0 (terminal).
    needed, at = np.unique(cols, return_inverse=True)
    best_next = q_values[needed].max(axis=1)
    best_next[needed == mdp.destination] = 0.0
    with np.errstate(invalid="ignore"):            # -inf - -inf where there is no action
        backup = mdp.rewards_of(states, cols) + gamma * best_next[at]
        low = (backup - q_values[states, cols]) > tol
    states, cols = states[low], cols[low]
    order = np.lexsort((states, mdp.hops_to_go[cols]))
    return [(int(states[i]), int(cols[i])) for i in order]


FEW_PAIRS = 64
"""Up to this many relevant pairs, :func:`_underestimated` checks them one by one: a
recovery's certificate usually has a dozen, and a dozen array operations on a dozen
elements cost more than the loop."""


def _underestimated_few(q_values: np.ndarray, mdp: RoutingMDP, gamma: float, tol: float,
                        states: np.ndarray, cols: np.ndarray) -> list[tuple[int, int]]:
    """:func:`_underestimated_many` pair by pair: the same floats, the same order."""
    needed = sorted(set(cols.tolist()))
    best_next = dict(zip(needed, q_values[needed].max(axis=1).tolist()))
    if mdp.destination in best_next:
        best_next[mdp.destination] = 0.0            # terminal
    hops = mdp.hops_to_go
    rewards = mdp.rewards_of(states, cols).tolist()
    low = []
    for s, a, r in zip(states.tolist(), cols.tolist(), rewards):
        if r + gamma * best_next[a] - float(q_values[s, a]) > tol:
            low.append((float(hops[a]), s, a))
    low.sort(key=lambda pair: pair[:2])         # stable: ties keep the row-by-row order
    return [(s, a) for _, s, a in low]


def still_low(q_values: np.ndarray, mdp: RoutingMDP, s: int, a: int, gamma: float,
              tol: float) -> bool:
    """Whether pair (s, a) is still below its one-step optimistic backup (an earlier repair
    episode may have fixed it already)."""
    best_next = 0.0 if a == mdp.destination else q_values[a].max()
    return mdp.reward(s, a) + gamma * best_next - q_values[s, a] > tol


def best_through(mdp: RoutingMDP, source: int) -> np.ndarray:
    """An optimistic bound on the return of any path from ``source`` that uses pair (x, b).

    Such a path reaches x after at least hops_from(x) hops, the first costing at least the
    source's cheapest link and each other one the cheapest link of the network; from x via b
    it costs at least the hop bound of :func:`~mavroute.rl.mdp.initial_q`. ``-inf`` where
    there is no action. A pair whose bound is below a known path's return cannot be on a
    better path.
    """
    upper = mdp.initial_values("hop-bound")
    with np.errstate(invalid="ignore"):
        return upper - _prefix_reward(mdp, source)[:, None]


def _prefix_reward(mdp: RoutingMDP, source: int) -> np.ndarray:
    """100 x the least delay any path from ``source`` needs to reach each node (the term
    :func:`best_through` subtracts from each row of the hop bound)."""
    hops_from = hops_to(mdp.actions.T, source)
    first_s = mdp.delay_s[source].min()
    cheapest_s = mdp.cheapest_hop_reward / REWARD_SCALE
    with np.errstate(invalid="ignore"):
        prefix_s = np.where(hops_from >= 1, first_s + (hops_from - 1.0) * cheapest_s, 0.0)
    return REWARD_SCALE * prefix_s


class _Bound:
    """:func:`best_through` of one flow, kept by rows: the row maxima once, and a row's bound
    only when the row can hold a relevant pair (same floats as the whole matrix: subtracting
    a row's constant keeps the order of its entries, so it commutes with the row maximum)."""

    def __init__(self, mdp: RoutingMDP, source: int):
        self.upper = mdp.initial_values("hop-bound")
        self.prefix = _prefix_reward(mdp, source)
        with np.errstate(invalid="ignore"):
            self.row_best = self.upper.max(axis=1) - self.prefix

    def relevant(self, threshold: float) -> tuple[np.ndarray, np.ndarray]:
        """The rows that hold a pair whose bound is >= ``threshold``, and those rows of the
        mask ``best_through(...) >= threshold``."""
        rows = np.flatnonzero(self.row_best >= threshold)
        with np.errstate(invalid="ignore"):
            bound = self.upper[rows] - self.prefix[rows, None]
        return rows, bound >= threshold


@dataclass(frozen=True)
class Verdict:
    """What :meth:`StoppingRule.check` decided after an episode."""

    stop: bool
    """The rule holds: training may stop on the current greedy path."""
    repairs: list[tuple[int, int]] = field(default_factory=list)
    """Underestimated (state, action) pairs to repair by exploring starts, in order; empty
    unless the greedy path is stable and the certificate failed."""
    tol: float = 0.0
    """The absolute TD tolerance the check used (for :meth:`StoppingRule.still_low`)."""
    path: list[int] | None = None
    """The greedy path of the checked Q-values when it was stable (the route, on a stop)."""


class StoppingRule:
    """The stopping rule of one flow: stable greedy path, plus the certificate if asked.

    Parameters
    ----------
    mdp : RoutingMDP
    source : int
    params : LearnerParams
        ``gamma``, ``td_tol`` and ``certify`` are read.
    """

    def __init__(self, mdp: RoutingMDP, source: int, params: LearnerParams):
        self.mdp = mdp
        self.source = source
        self.gamma = params.gamma
        self.td_tol = params.td_tol
        self.certify = params.certify
        self._bound: _Bound | None = None           # best_through, built on first need

    def check(self, q_values: np.ndarray) -> Verdict:
        """Whether training may stop, or which pairs to repair first."""
        stable = greedy_path_is_stable(q_values, self.mdp, self.source, self.gamma,
                                       self.td_tol)
        if stable is None:
            return Verdict(stop=False)
        path, path_return, tol = stable
        if not self.certify:
            return Verdict(stop=True, tol=tol, path=path)
        if self.gamma == 1.0:
            # Undiscounted, only pairs that could lie on a better path need checking.
            if self._bound is None:
                self._bound = _Bound(self.mdp, self.source)
            rows, relevant = self._bound.relevant(path_return - tol)  # False: no action
            suspects = _underestimated(q_values, self.mdp, self.gamma, tol, rows, relevant)
        else:
            suspects = underestimated_pairs(q_values, self.mdp, self.gamma, tol)
        return Verdict(stop=not suspects, repairs=suspects, tol=tol, path=path)

    def still_low(self, q_values: np.ndarray, pair: tuple[int, int], tol: float) -> bool:
        """:func:`still_low` for ``pair`` under this rule's discount."""
        s, a = pair
        return still_low(q_values, self.mdp, s, a, self.gamma, tol)
