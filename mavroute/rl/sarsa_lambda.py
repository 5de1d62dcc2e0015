"""Sarsa(lambda), backward view with eligibility traces (Algorithm 1, eq. (19)-(21)).

Per step, in this order:

1. delta = r + gamma Q(s', a') - Q(s, a)                      (19)
2. E(s, a) <- E(s, a) + 1 (accumulating, the paper's (20))
   or E(s, a) <- 1 (replacing, Singh and Sutton 1996)
3. Q <- Q + alpha delta E, for every pair                     (21)
4. E <- gamma lambda E, only after (21)

``LearnerParams.traces`` picks step 2. The two differ only when an episode takes the same
(s, a) again before its trace has decayed away: an accumulating trace then exceeds 1, so
that pair takes more than the full TD error of later steps; a replacing trace never exceeds
1. Both presets keep the paper's accumulating traces.

Decaying E before step 3 (a known bug in public code) would scale every update by an extra
gamma lambda. E is zero at the start of each episode and Q of the terminal state is 0.

The traces are sparse: E is nonzero only on the pairs visited in this episode, so "every
pair" of (21) is exactly those pairs; the others would add alpha delta 0.
"""

from __future__ import annotations

import numpy as np

from .config import LearnerParams


class Traces:
    """Sparse eligibility traces E(s, a): the pairs visited this episode.

    Pair k of the episode is (``states[k]``, ``actions[k]``) with trace ``values[k]``; only the
    first ``size`` entries are in use. The arrays grow on demand.
    """

    __slots__ = ("index", "states", "actions", "values", "size")

    def __init__(self, capacity: int = 64):
        self.index: dict[tuple[int, int], int] = {}
        self.states = np.zeros(capacity, dtype=np.intp)
        self.actions = np.zeros(capacity, dtype=np.intp)
        self.values = np.zeros(capacity)
        self.size = 0

    def clear(self) -> None:
        """E = 0 everywhere (the start of an episode)."""
        self.index.clear()
        self.size = 0

    def accumulate(self, s: int, a: int) -> None:
        """E(s, a) <- E(s, a) + 1, eq. (20) (accumulating traces)."""
        k = self.index.get((s, a))
        if k is not None:
            self.values[k] += 1.0
            return
        self._append(s, a)

    def replace(self, s: int, a: int) -> None:
        """E(s, a) <- 1 (replacing traces, Singh and Sutton 1996)."""
        k = self.index.get((s, a))
        if k is not None:
            self.values[k] = 1.0
            return
        self._append(s, a)

    def _append(self, s: int, a: int) -> None:
        """A new pair with E(s, a) = 1."""
        k = self.size
        if k == self.values.size:
            self.states = np.resize(self.states, 2 * k)
            self.actions = np.resize(self.actions, 2 * k)
            self.values = np.resize(self.values, 2 * k)
        self.index[(s, a)] = k
        self.states[k], self.actions[k], self.values[k] = s, a, 1.0
        self.size = k + 1

    def get(self, s: int, a: int) -> float:
        """E(s, a)."""
        k = self.index.get((s, a))
        return 0.0 if k is None else float(self.values[k])


def update(q_values: np.ndarray, traces: Traces, s: int, a: int, r: float,
           q_next: np.ndarray | None, a_next: int, params: LearnerParams) -> float:
    """One Sarsa(lambda) step. Returns the TD error delta.

    Parameters
    ----------
    q_values : ndarray, shape (n, n)
        Q(s, a), updated in place.
    traces : Traces
        This episode's eligibility traces, updated in place.
    s, a, r : int, int, float
        The hop just taken and its reward (13).
    q_next : ndarray or None
        Q(s', .) over the actions the policy could take from s'; None when s' is the
        destination (terminal, Q = 0).
    a_next : int
        a', the action the policy chose from s'.
    params : LearnerParams
        gamma, alpha, lam, and ``traces`` ("accumulating" or "replacing").

    Examples
    --------
    Two steps with alpha = 1, gamma = 1, lambda = 0.5. After the first step E(0, 1) has
    decayed to 0.5, so the second step's delta moves Q(0, 1) by half of it:

    >>> inf = np.inf
    >>> q_values = np.array([[-inf, -1.0, -inf], [-inf, -inf, -1.0], [-inf, -inf, -inf]])
    >>> p = LearnerParams(gamma=1.0, alpha=1.0, lam=0.5)
    >>> e = Traces()
    >>> update(q_values, e, 0, 1, -1.0, q_values[1], 2, p)  # delta = -1 + Q(1,2) - Q(0,1) = -1
    -1.0
    >>> update(q_values, e, 1, 2, -3.0, None, -1, p)        # delta = -3 + 0 - Q(1,2) = -2
    -2.0
    >>> float(q_values[0, 1]), float(q_values[1, 2])        # -1 - 1 - 0.5 * 2, and -1 - 2
    (-3.0, -3.0)
    """
    target = r if q_next is None else r + params.gamma * q_next[a_next]
    delta = target - q_values[s, a]                              # (19)
    if params.traces == "replacing":
        traces.replace(s, a)                                     # E(s, a) = 1
    else:
        traces.accumulate(s, a)                                  # (20)
    k = traces.size
    e = traces.values[:k]
    q_values[traces.states[:k], traces.actions[:k]] += params.alpha * delta * e  # (21), every pair
    e *= params.gamma * params.lam                               # after (21), not before
    return float(delta)
