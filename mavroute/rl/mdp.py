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
    last; it prefers paths whose final hop is slow, which (7) does not. How often that costs
    the least-delay path is measured in ``docs/LEARNERS.md``.

- Terminal state: the destination; its Q is 0.

The Q-table is an (n, n) array indexed by (state, action) = (holder, next hop), with ``-inf``
where there is no action. Higher is better; values are in reward units (-100 x seconds).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from ..delay import check_delay_matrix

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
    delay_s : ndarray, shape (n, n)
        The delays with the diagonal set to ``inf`` (no self-links): a copy, or the given
        matrix itself when it is read-only with an ``inf`` diagonal already (the service's
        recompute passes one matrix to every learner call of a job this way).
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
        delay_s = _without_self_links(delay_s)
        check_delay_matrix(delay_s)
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
        self.hops_to_go = hops_to(link, destination)
        self.actions = link & np.isfinite(self.hops_to_go)[None, :]
        self.actions[destination, :] = False
        self._cheapest_out_s = delay_s.min(axis=1)  # each node's cheapest link; inf: none
        cheapest_s = float(self._cheapest_out_s.min()) if link.any() else 1.0
        self.cheapest_hop_reward = REWARD_SCALE * cheapest_s
        """100 x the cheapest link delay: the reward scale of one hop, for tolerances."""
        self._initial: dict[tuple[str, float], np.ndarray] = {}  # initial_values, built once

    @property
    def last_hop_free(self) -> bool:
        """The paper's reward (13): H_k = 0, the hop into the destination costs nothing."""
        return self.reward_kind == "paper"

    @cached_property
    def reward_matrix(self) -> np.ndarray:
        """r(s, a) of eq. (13) for every hop, ``-inf`` where there is no link (built on first
        use: the learners read single rewards, :meth:`reward` and :meth:`rewards_of`)."""
        return _reward_matrix(self)

    def reachable(self, source: int) -> bool:
        """True when the destination can be reached from ``source``."""
        return bool(np.isfinite(self.hops_to_go[source]))

    def reward(self, s: int, a: int) -> float:
        """r of eq. (13) for the hop s -> a: -100 T_sa, times H_k under the paper's reward."""
        t_s = self.delay_s[s, a]
        if self.last_hop_free and a == self.destination and t_s < np.inf:
            return 0.0
        return float(-REWARD_SCALE * t_s) + 0.0

    def rewards_of(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """r of eq. (13) for the hops ``states[k] -> actions[k]`` (the same floats as
        :attr:`reward_matrix`)."""
        r = -REWARD_SCALE * self.delay_s[states, actions]
        if self.last_hop_free:
            r[(actions == self.destination) & np.isfinite(r)] = 0.0
        return r

    def rewards(self, path) -> np.ndarray:
        """Rewards of every hop of ``path`` (a list of indices)."""
        p = np.asarray(path, dtype=int)
        return self.rewards_of(p[:-1], p[1:])

    def initial_values(self, q_init: str, gamma: float = 1.0) -> np.ndarray:
        """:func:`initial_q` for this MDP, built once and shared: a read-only array (the
        learner's warm start and the stopping rule's bound read it; :func:`initial_q` returns
        a copy to train in place)."""
        key = (q_init, float(gamma))
        values = self._initial.get(key)
        if values is None:
            values = _initial_q(self, q_init, gamma)
            values.flags.writeable = False
            self._initial[key] = values
        return values

    def remaining_cost_bound_s(self, gamma: float = 1.0) -> np.ndarray:
        """A lower bound h(y) on the (discounted) charged delay from each node y to the destination.

        Any path from y needs at least ``hops_to_go[y]`` hops, and k of them are charged (all of
        them under the objective reward, all but the last under the paper's). The first costs at
        least y's cheapest link and each other one at least the cheapest link of the network,
        so h(y) = min_j T_yj + min T (gamma + gamma^2 + ... + gamma^(k-1)), and 0 when k <= 0.
        h is consistent (h(x) <= T_xy + gamma h(y)), hence admissible. It uses hop counts and
        single link delays only, never a least-delay path.
        """
        cheapest_out_s = self._cheapest_out_s          # inf for a node without links
        cheapest_s = self.cheapest_hop_reward / REWARD_SCALE
        charged_hops = self.hops_to_go - (1.0 if self.reward_kind == "paper" else 0.0)
        reach = np.isfinite(charged_hops)
        k = np.where(reach, np.maximum(charged_hops, 0.0), 0.0)
        if gamma == 1.0:
            later_hops = k - 1.0                      # gamma + ... + gamma^(k-1) with gamma = 1
        else:
            later_hops = gamma * (1.0 - gamma ** (k - 1.0)) / (1.0 - gamma)
        with np.errstate(invalid="ignore"):
            bound = np.where(k >= 1, cheapest_out_s + later_hops * cheapest_s, 0.0)
        bound[self.destination] = 0.0
        return np.where(reach, bound, np.inf)


def _without_self_links(delay_s) -> np.ndarray:
    """``delay_s`` as a float array with an ``inf`` diagonal: the array itself when it is
    read-only and has one already (nobody can change it under the MDP), else a copy."""
    given = np.asarray(delay_s)
    if (given.dtype == np.float64 and not given.flags.writeable and given.ndim == 2
            and (np.diagonal(given) == np.inf).all()):
        return given
    delay_s = np.array(delay_s, dtype=float)        # a copy: its diagonal is cleared
    if delay_s.ndim == 2:
        np.fill_diagonal(delay_s, np.inf)
    return delay_s


def _reward_matrix(mdp: "RoutingMDP") -> np.ndarray:
    """-100 T of eq. (13) for every hop, with the hop into the destination free (0) under
    the paper's reward."""
    reward = -REWARD_SCALE * mdp.delay_s
    if mdp.last_hop_free:
        column = reward[:, mdp.destination]
        column[np.isfinite(column)] = 0.0
    return reward


def hops_to(link: np.ndarray, destination: int) -> np.ndarray:
    """Fewest hops from every node to ``destination`` over ``link`` (row = sender), by a
    breadth-first search backwards from the destination; ``inf`` where it cannot be reached."""
    hops = np.full(link.shape[0], np.inf)
    hops[destination] = 0.0
    frontier = np.array([destination])
    level = 0
    while frontier.size:
        level += 1
        new = link[:, frontier].any(axis=1) & np.isinf(hops)
        hops[new] = level
        frontier = np.flatnonzero(new)
    return hops


def initial_q(mdp: RoutingMDP, q_init: str, gamma: float = 1.0) -> np.ndarray:
    """The initial Q-table of Algorithm 1, which allows any initialisation.

    Parameters
    ----------
    mdp : RoutingMDP
    q_init : {"zero", "hop-bound"}
        ``"zero"``: Q(s, a) = 0 for every action, as in the paper (with negative rewards this is
        optimistic, so greedy exploration tries every untried action first).
        ``"hop-bound"`` (ours, not the paper's): Q(s, a) = -100 (c(s, a) + gamma h(a)), with
        c the charged delay of the hop and h :meth:`RoutingMDP.remaining_cost_bound_s`. It
        never underestimates the true Q (admissible, optimistic) and uses no least-delay path.
    gamma : float
        The discount the bound is built for.

    Returns
    -------
    ndarray, shape (n, n)
        Q-values, ``-inf`` where there is no action (a new array, free to train in place).
    """
    return np.array(mdp.initial_values(q_init, gamma))


def _initial_q(mdp: RoutingMDP, q_init: str, gamma: float) -> np.ndarray:
    """:func:`initial_q`, computed."""
    if q_init == "zero":
        return np.where(mdp.actions, 0.0, -np.inf)
    if q_init == "hop-bound":
        # -inf exactly where there is no action: no link (r = -inf), a next hop that cannot
        # reach the destination (h = inf), or the destination's own row.
        h_s = mdp.remaining_cost_bound_s(gamma)
        q_values = _reward_matrix(mdp)                # r, in a new array
        q_values -= REWARD_SCALE * gamma * h_s[None, :]
        q_values[mdp.destination, :] = -np.inf
        return q_values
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


def warm_start_q(previous: QTable, mdp: RoutingMDP, fresh: np.ndarray,
                 tighten: bool = True) -> np.ndarray:
    """Q-values (an ndarray) for a changed network, from ``previous`` (recovery after an attack).

    Every action that no longer exists (an attacked node's row and column are ``inf`` in the
    new delay matrix) is removed; actions that are new take their value from ``fresh`` (the
    initial table of the new MDP); the surviving actions keep their learned values, or with
    ``tighten`` the smaller of the learned and the fresh value. Both are optimistic after an
    attack (removing nodes only lengthens paths), so their minimum is too, and it is tighter:
    the fresh hop bound already knows the hops that the attack added.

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
    learned = previous.values
    values = np.minimum(learned, fresh) if tighten else np.array(learned, dtype=float)
    # fresh where either is -inf; there ``values`` is fresh already except at the actions
    # that are new (learned -inf, fresh not), which are few: patch only those.
    wrong = ((learned == -np.inf) | (fresh == -np.inf)) & (values != fresh)
    index = np.flatnonzero(wrong)
    values.flat[index] = fresh.flat[index]
    return values
