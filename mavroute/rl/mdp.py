"""The routing MDP of Sec. III-B, its reward (13), and the Q-table the learners share.

- State: the node (index) that holds the packet.
- Action: a next hop among that node's live neighbours (finite entries of its delay row) from
  which the destination can still be reached. In an undirected swarm that is every live
  neighbour of a node connected to the destination; the filter only matters for one-way links.
- Reward, two variants (``reward=``):

  - ``"objective"`` (default): r = -100 T_ij on every hop. The return of a path is then -100
    times its end-to-end delay (6), so the best policy is the least-delay path of objective (7).
  - ``"paper"``: literal to (13), r = -100 T_ij H_k with H_k = 0 when the next hop u_k is the
    destination. The last hop is free, so the learner minimises the delay of every hop but the
    last; it prefers paths whose final hop is slow, which (7) does not.

- Terminal state: the destination; its Q is 0.

The Q-table is an (n, n) array indexed by (state, action) = (holder, next hop), with ``-inf``
where there is no action. Higher is better; values are in reward units (-100 x seconds).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import shortest_path

REWARDS = ("objective", "paper")
REWARD_SCALE = 100.0
"""The factor 100 of eq. (13)."""


class RoutingMDP:
    """The MDP of one destination over one delay matrix.

    Parameters
    ----------
    delay_s : ndarray, shape (n, n)
        T_ij of eq. (5) in seconds, ``inf`` where there is no link; row = sender.
    destination : int
        Index of the destination (the terminal state).
    reward : {"objective", "paper"}
        Which reward, see the module docstring.

    Attributes
    ----------
    hops_to_go : ndarray, shape (n,)
        Fewest hops from each node to the destination (``inf`` if it cannot reach it), by a
        breadth-first search on the reversed links. It is a connectivity fact, not a delay.
    actions : ndarray, shape (n, n), bool
        ``actions[i, j]``: hop i -> j exists and j can reach the destination.

    Examples
    --------
    A line 0 - 1 - 2 with 1 s per hop:

    >>> inf = np.inf
    >>> line = np.array([[inf, 1.0, inf], [1.0, inf, 1.0], [inf, 1.0, inf]])
    >>> RoutingMDP(line, 2).reward(0, 1), RoutingMDP(line, 2).reward(1, 2)
    (-100.0, -100.0)
    >>> RoutingMDP(line, 2, reward="paper").reward(1, 2)   # H_k = 0: the last hop is free
    0.0
    >>> RoutingMDP(line, 2).hops_to_go.tolist()
    [2.0, 1.0, 0.0]
    """

    def __init__(self, delay_s: np.ndarray, destination: int, reward: str = "objective"):
        delay_s = np.asarray(delay_s, dtype=float)
        if delay_s.ndim != 2 or delay_s.shape[0] != delay_s.shape[1]:
            raise ValueError(f"delay_s must be a square (n, n) matrix, got shape {delay_s.shape}")
        n = delay_s.shape[0]
        if not 0 <= destination < n:
            raise ValueError(f"destination index {destination} is outside 0..{n - 1}")
        if reward not in REWARDS:
            raise ValueError(f"reward must be one of {REWARDS}, got {reward!r}")
        self.delay_s = delay_s
        self.n = n
        self.destination = int(destination)
        self.reward_kind = reward
        link = np.isfinite(delay_s)
        np.fill_diagonal(link, False)
        rows, cols = np.nonzero(link)
        reversed_links = csr_matrix((np.ones(rows.size), (cols, rows)), shape=(n, n))
        self.hops_to_go = shortest_path(reversed_links, unweighted=True, indices=destination)
        self.actions = link & np.isfinite(self.hops_to_go)[None, :]
        self.actions[destination, :] = False
        # H_k of (13): the hop into the destination is charged 0 under the paper's reward.
        self._charge = np.ones(n)
        if reward == "paper":
            self._charge[destination] = 0.0
        with np.errstate(invalid="ignore"):
            self.reward_matrix = np.where(link, -REWARD_SCALE * delay_s * self._charge, -np.inf)
        """r(s, a) of eq. (13) for every hop, ``-inf`` where there is no link."""

    def reachable(self, source: int) -> bool:
        """True when the destination can be reached from ``source``."""
        return bool(np.isfinite(self.hops_to_go[source]))

    def reward(self, s: int, a: int) -> float:
        """r of eq. (13) for the hop s -> a: -100 T_sa, times H_k under the paper's reward."""
        return float(self.reward_matrix[s, a]) + 0.0

    def rewards(self, path) -> np.ndarray:
        """Rewards of every hop of ``path`` (a list of indices)."""
        p = np.asarray(path, dtype=int)
        return self.reward_matrix[p[:-1], p[1:]]

    def remaining_cost_bound_s(self) -> np.ndarray:
        """A lower bound h(y) on the charged delay from each node y to the destination.

        Any path from y needs at least ``hops_to_go[y]`` hops; its first hop costs at least
        y's cheapest link and every other one at least the cheapest link of the network, so
        h(y) = min_j T_yj + (hops_to_go[y] - 1) min T (objective reward). Under the paper's
        reward the last hop is free, so one hop fewer is charged. h(destination) = 0.
        h is consistent (h(x) <= T_xy + h(y)), hence admissible.
        """
        finite = np.where(self.actions, self.delay_s, np.inf)
        cheapest_out_s = finite.min(axis=1)
        hops = self.hops_to_go
        if self.reward_kind == "paper":
            hops = hops - 1.0
        reach = np.isfinite(hops)
        if not reach.any() or not np.isfinite(cheapest_out_s).any():
            return np.where(reach, 0.0, np.inf)
        cheapest_s = float(cheapest_out_s[np.isfinite(cheapest_out_s)].min())
        with np.errstate(invalid="ignore"):
            bound = np.where(hops >= 1, cheapest_out_s + (hops - 1) * cheapest_s, 0.0)
        bound[self.destination] = 0.0
        return np.where(reach, bound, np.inf)


def initial_q(mdp: RoutingMDP, q_init: str) -> np.ndarray:
    """The initial Q-table of Algorithm 1, which allows any initialisation.

    Parameters
    ----------
    mdp : RoutingMDP
    q_init : {"zero", "hop-bound"}
        ``"zero"``: Q(s, a) = 0 for every action, as in the paper (with negative rewards this is
        optimistic, so greedy exploration tries every untried action first).
        ``"hop-bound"``: Q(s, a) = -100 (c(s, a) + h(a)), with c the charged delay of the hop
        and h :meth:`RoutingMDP.remaining_cost_bound_s`. It never underestimates the true Q of
        objective (7) (admissible, optimistic) and uses no delay-optimal path or distance.

    Returns
    -------
    ndarray, shape (n, n)
        Q-values, ``-inf`` where there is no action.
    """
    if q_init == "zero":
        return np.where(mdp.actions, 0.0, -np.inf)
    if q_init == "hop-bound":
        h_s = mdp.remaining_cost_bound_s()
        hop_s = mdp.delay_s * mdp._charge[None, :]
        with np.errstate(invalid="ignore"):
            q = -REWARD_SCALE * (hop_s + h_s[None, :])
        return np.where(mdp.actions, q, -np.inf)
    raise ValueError(f"unknown q_init {q_init!r}")


@dataclass(eq=False)
class QTable:
    """Learned Q-values of one destination, reusable as a warm start.

    ``values[s, a]`` is Q(s, a) in reward units (-100 x seconds of remaining delay),
    ``-inf`` where a is no action of s. Callers treat it as opaque.
    """

    values: np.ndarray
    destination: int
    reward: str
    algorithm: str


def warm_start_q(previous: QTable, mdp: RoutingMDP, fresh: np.ndarray) -> np.ndarray:
    """Q-values for a changed network, starting from ``previous`` (recovery after an attack).

    Every action that no longer exists (an attacked node's row and column are ``inf`` in the
    new delay matrix) is removed; the surviving actions keep their learned values; actions that
    are new take their value from ``fresh`` (the initial table of the new MDP).

    Raises
    ------
    ValueError
        When ``previous`` was learned for another destination, size or reward.
    """
    if previous.destination != mdp.destination:
        raise ValueError(f"warm start was learned for destination {previous.destination}, "
                         f"not {mdp.destination}")
    if previous.values.shape != (mdp.n, mdp.n):
        raise ValueError(f"warm start has shape {previous.values.shape}, the network has "
                         f"{mdp.n} nodes")
    if previous.reward != mdp.reward_kind:
        raise ValueError(f"warm start was learned with reward {previous.reward!r}, "
                         f"not {mdp.reward_kind!r}")
    learned = np.isfinite(previous.values)
    return np.where(mdp.actions, np.where(learned, previous.values, fresh), -np.inf)
