"""Load-aware multipath: loop-free next-hop sets and minimum-delay split weights, sans-IO.

The paper routes each (UAV, destination) over one next hop. Here a UAV gets up to ``k`` next
hops towards a destination and a split weight for each, in the manner of Gallager's
minimum-delay routing (R. G. Gallager, "A Minimum Delay Routing Algorithm Using Distributed
Computation", IEEE Trans. Commun. 25(1), 1977). This is the project's addition, not the
paper's; ``k = 1`` gives back the paper's single next hop.

Everything works on node indices of one (n, n) delay matrix (``inf``: no link; row = sender),
as :mod:`mavroute.optimum` does; callers map sysids to indices. The steps:

1. **Cost to go** (:func:`cost_to_go`): every node's delay to the destination, by Dijkstra on
   the same per-hop delays the routes use; a node on the primary tree (the learner's next
   hops) is costed along that tree instead.
2. **Next-hop sets** (:func:`next_hop_sets`): each node's primary next hop first, then its
   other neighbours that are *strictly closer* to the destination in that cost, nearest
   (hop delay + cost to go) first, up to ``k``. Every hop of every set goes strictly down
   the cost, so the union of the sets is a DAG: no packet split by them can loop.
3. **Marginal delays** (:func:`hop_marginal_delay_s`, :func:`marginal_delays_s`): what one more
   packet per second on a hop costs the traffic already on it. Queue model: M/M/1 at the
   sender. A hop whose packets wait and are sent in W seconds on average (queue plus own
   transmission; ``W = delay - propagation``, at least the transmission time t of one
   packet at the link's rate) carries utilisation rho with ``W = t / (1 - rho)``; the
   traffic's total delay ``f / (mu - f)`` then grows by ``mu / (mu - f)^2 = W^2 / t`` per
   unit of f (plus the propagation delay). With the model's delay, ``W = (eta + 1) t`` for a
   reported queue eta; with a measured delay, W is measured. A node's marginal delay to the
   destination is the weighted sum over its hops of hop marginal plus the next hop's.
4. **Weights** (:func:`gallager_step`): each drift check moves, at every node, a small step
   of traffic from each hop with a larger marginal delay to the one with the smallest,
   ``min(weight, step * excess / smallest, MAX_SHIFT)`` (Gallager's ``min(phi, eta a / t)``,
   with the excess taken relative to the smallest so that no traffic rate is needed, and
   capped), until the marginal delays of the hops in use are equal. Weights are integers
   summing to :data:`WEIGHT_SCALE` (255, one byte each on the wire), and a step of less
   than :data:`MIN_SHIFT` quanta moves nothing and nothing needs pushing: that is the
   hysteresis. Near saturation (a queue that grows steeply with its share) the split can
   swing by a step between checks instead of settling (seen on two M/M/1 relays from about
   55 % load on: 16/255 back and forth).
5. **Splitting** at the UAV (:class:`Splitter`): per packet, by smooth weighted round robin.

The API (stable; the field world builds on it)::

    potential = cost_to_go(delay_s, destination, primary)              # (n,) seconds
    sets = next_hop_sets(delay_s, destination, k, primary)             # {node: (hop, ...)}
    nodes = used_nodes(sets, sources)                                  # reachable from sources
    weights = carry_weights(sets, old_weights)                         # {node: (w, ...)}, sum 255
    t = transmission_s(distance_m, links, params)                      # (n, n) one packet's l_p/R
    marginal = hop_marginal_delay_s(delay_s, t, propagation_s)         # (n, n)
    weights = gallager_step(sets, weights, marginal, destination)      # one drift check
    Splitter().pick(hops, weights)                                     # per packet, at a UAV

``primary`` maps a node to its primary next hop (the learner's in-tree towards the
destination); without it the primary is the nearest hop in Dijkstra's cost, i.e. Dijkstra's.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence

import numpy as np

from ..channel import SPEED_OF_LIGHT_M_S, shannon_rate_bps
from ..delay import BITS_PER_BYTE
from ..link.events import MAX_ALTERNATES, WEIGHT_SCALE
from ..optimum import delays_to
from ..topology import NetworkParams

DEFAULT_PATHS = 2
"""Next hops per (UAV, destination) by default (``serve --paths``)."""
MAX_PATHS = 1 + MAX_ALTERNATES
"""Most next hops a set may hold: ROUTE_NEXT_HOP carries a primary and two more."""
# WEIGHT_SCALE (255): the weights of one set are integers summing to it (a uint8 each on
# the wire), from mavroute.link.events.
STEP = 0.25
"""Gallager's step size eta: a hop whose marginal delay exceeds the smallest by a fraction x
gives up ``STEP * x`` of the node's traffic per drift check (at most :data:`MAX_SHIFT`)."""
MAX_SHIFT = 16
"""Most weight (of 255) a hop gives up in one drift check: from all on one hop to all on
another takes 16 checks. Larger steps make the split swing between the hops at high load."""
MIN_SHIFT = 2
"""Least weight a step moves; a smaller one moves nothing. With single quanta, a split on
M/M/1 relays at 40 % load flickered between two neighbouring values (a push every step)."""

Sets = dict[int, tuple[int, ...]]
"""node -> its next hops towards one destination, primary first."""
Weights = dict[int, tuple[int, ...]]
"""node -> the integer weight of each of its next hops (same order), summing to 255."""


# --- 1. cost to go --------------------------------------------------------------------------

def cost_to_go(delay_s: np.ndarray, destination: int,
               primary: Mapping[int, int] | None = None) -> np.ndarray:
    """Every node's delay to ``destination``: Dijkstra's, or along ``primary`` for its nodes.

    A node of ``primary`` is costed along the primary chain from it (the sum of the hop
    delays of eq. (6)); every other node by Dijkstra on ``delay_s``. A chain that breaks (a
    link of ``inf`` delay) or loops leaves its nodes costed by Dijkstra. ``inf``: no way to
    the destination.

    Examples
    --------
    >>> inf = np.inf
    >>> d = np.array([[inf, 1.0, 2.0, inf], [1.0, inf, inf, 1.0],
    ...               [2.0, inf, inf, 1.5], [inf, 1.0, 1.5, inf]])
    >>> cost_to_go(d, 3).tolist(), cost_to_go(d, 3, {0: 2, 2: 3}).tolist()
    ([2.0, 1.0, 1.5, 0.0], [3.5, 1.0, 1.5, 0.0])
    """
    potential = np.array(delays_to(delay_s, destination), dtype=float)
    if not primary:
        return potential
    along: dict[int, float] = {destination: 0.0}
    for start in primary:
        chain, node = [], start
        while node not in along and node in primary and len(chain) <= len(primary):
            chain.append(node)
            node = primary[node]
        if node not in along:  # a loop, or a node without a next hop
            continue
        cost = along[node]
        for n in reversed(chain):
            cost += float(delay_s[n, primary[n]])
            along[n] = cost
    for n, cost in along.items():
        if math.isfinite(cost):
            potential[n] = cost
    return potential


# --- 2. loop-free next-hop sets -------------------------------------------------------------

def next_hop_sets(delay_s: np.ndarray, destination: int, k: int = DEFAULT_PATHS,
                  primary: Mapping[int, int] | None = None) -> Sets:
    """Up to ``k`` next hops of every node that can reach ``destination``, loop-free.

    Each hop of a node leads to a node strictly closer to the destination in
    :func:`cost_to_go` that has a set itself (or is the destination), so following any hops
    of the sets always ends at the destination. The node's primary hop comes first (when it
    is such a hop; else the nearest), then the others by hop delay plus cost to go.

    Parameters
    ----------
    delay_s : ndarray, shape (n, n)
        Per-hop delays, ``inf`` where there is no link.
    destination : int
    k : int
        Next hops per node at most (1: the primary alone, the single-path tree).
    primary : mapping node -> next hop, optional
        The primary in-tree towards ``destination`` (the learner's).

    Returns
    -------
    dict
        node -> tuple of next hops, primary first; in increasing cost to go, so each node
        comes after every node its hops lead to. The destination has no set.

    Examples
    --------
    The diamond 0-{1,2}-3: node 0 may send by 1 (the shorter) or 2; 1 and 2 only to 3.

    >>> inf = np.inf
    >>> d = np.array([[inf, 1.0, 2.0, inf], [1.0, inf, inf, 1.0],
    ...               [2.0, inf, inf, 1.5], [inf, 1.0, 1.5, inf]])
    >>> next_hop_sets(d, 3, k=2)
    {1: (3,), 2: (3,), 0: (1, 2)}
    >>> next_hop_sets(d, 3, k=2, primary={0: 2, 2: 3})  # the learner's primary first
    {1: (3,), 2: (3,), 0: (2, 1)}
    """
    if k < 1:
        raise ValueError(f"k must be at least 1, got {k}")
    primary = primary or {}
    potential = cost_to_go(delay_s, destination, primary)
    order = [int(i) for i in np.argsort(potential, kind="stable")
             if math.isfinite(potential[i]) and i != destination]
    usable = np.zeros(len(potential), dtype=bool)
    usable[destination] = True
    sets: Sets = {}
    for node in order:
        row = delay_s[node]
        closer = np.flatnonzero(usable & np.isfinite(row) & (potential < potential[node]))
        if closer.size == 0:
            continue
        via = row[closer] + potential[closer]
        ranked = [int(j) for j in closer[np.argsort(via, kind="stable")]]
        first = primary.get(node)
        if first in ranked:
            ranked.remove(first)
            ranked.insert(0, first)
        sets[node] = tuple(ranked[:k])
        usable[node] = True
    return sets


def used_nodes(sets: Mapping[int, Sequence[int]], sources: Iterable[int],
               weights: Mapping[int, Sequence[int]] | None = None) -> list[int]:
    """The nodes that traffic from ``sources`` can reach over the hops of ``sets`` (with
    ``weights``: over the hops of nonzero weight only), destination excluded; the nodes that
    need an entry. In order of discovery, sources first.

    >>> used_nodes({1: (3,), 2: (3,), 0: (1, 2)}, [0])
    [0, 1, 2]
    >>> used_nodes({1: (3,), 2: (3,), 0: (1, 2)}, [0], {0: (255, 0), 1: (255,), 2: (255,)})
    [0, 1]
    """
    seen: dict[int, None] = {}
    todo = [s for s in sources if s in sets]
    while todo:
        node = todo.pop(0)
        if node in seen:
            continue
        seen[node] = None
        hops = sets[node]
        w = None if weights is None else weights.get(node)
        for idx, hop in enumerate(hops):
            if hop in sets and hop not in seen and (w is None or w[idx] > 0):
                todo.append(hop)
    return list(seen)


# --- 3. marginal delays ---------------------------------------------------------------------

def transmission_s(distance_m: np.ndarray, links: np.ndarray,
                   params: NetworkParams = NetworkParams(), packet_bytes=None) -> np.ndarray:
    """t = l_p / R_ij: one packet's transmission time on each link (eq. (4)), ``inf`` off
    the links; row i's packet is the sender's, ``packet_bytes[i]`` (None:
    ``params.packet_bytes`` for every sender). ``distance_m / c`` is the propagation delay
    to go with it."""
    d = np.where(links, distance_m, 1.0)  # any positive stand-in; masked below
    lp = params.packet_bytes if packet_bytes is None else \
        np.asarray(packet_bytes, dtype=float)[:, None]
    t = lp * BITS_PER_BYTE / shannon_rate_bps(d, params.channel)
    return np.where(links, t, np.inf)


def propagation_s(distance_m: np.ndarray) -> np.ndarray:
    """d_ij / c of eq. (5)."""
    return np.asarray(distance_m, dtype=float) / SPEED_OF_LIGHT_M_S


def hop_marginal_delay_s(delay_s: np.ndarray, transmission: np.ndarray,
                         propagation: np.ndarray | float = 0.0) -> np.ndarray:
    """d/df of the delay of a hop's traffic, per packet: ``propagation + W^2 / t`` (M/M/1).

    ``W = max(delay - propagation, t)`` is the hop's waiting plus sending time (a packet
    takes at least its own transmission t, which eq. (5) as written leaves out). ``inf``
    where ``delay_s`` is.

    >>> float(hop_marginal_delay_s(np.array(4e-3), np.array(1e-3)))  # eta = 3: (3+1)^2 t
    0.016
    """
    delay = np.asarray(delay_s, dtype=float)
    with np.errstate(invalid="ignore"):
        wait = np.maximum(delay - propagation, transmission)
        marginal = propagation + wait * wait / transmission
    return np.where(np.isfinite(delay), marginal, np.inf)


def marginal_delays_s(sets: Mapping[int, Sequence[int]], weights: Mapping[int, Sequence[int]],
                      hop_marginal: np.ndarray, destination: int) -> dict[int, float]:
    """Each node's marginal delay to ``destination``: ``sum_k w_k (marginal(node, k) + D'_k)``,
    ``D'`` of the destination 0 (Gallager's dD_T/dr recursion, over the DAG of ``sets``).

    >>> m = np.array([[0, 1, 2, 0], [0, 0, 0, 1], [0, 0, 0, 1], [0, 0, 0, 0]], dtype=float)
    >>> d = marginal_delays_s({1: (3,), 2: (3,), 0: (1, 2)}, {0: (51, 204), 1: (255,),
    ...                       2: (255,)}, m, 3)
    >>> round(d[0], 3)  # 0.2 * (1 + 1) + 0.8 * (2 + 1)
    2.8
    """
    done: dict[int, float] = {destination: 0.0}
    for start in sets:
        stack = [start]
        while stack:
            node = stack[-1]
            if node in done:
                stack.pop()
                continue
            waiting = [h for h in sets[node] if h not in done]
            if waiting:
                stack.extend(waiting)
                continue
            stack.pop()
            hops, w = sets[node], weights[node]
            done[node] = sum(wk * (float(hop_marginal[node, h]) + done[h])
                             for h, wk in zip(hops, w)) / WEIGHT_SCALE
    return done


# --- 4. weights -----------------------------------------------------------------------------

def carry_weights(sets: Mapping[int, Sequence[int]],
                  old: Mapping[int, Mapping[int, int] | Sequence[int]] | None = None,
                  old_sets: Mapping[int, Sequence[int]] | None = None) -> Weights:
    """Weights for ``sets``: each node keeps the weights its hops had in ``old`` (aligned with
    ``old_sets``), scaled to :data:`WEIGHT_SCALE`; a new hop starts at 0, and a node with no
    weight left (new, or every hop new) sends all on its primary.

    >>> carry_weights({0: (1, 2), 1: (3,)})
    {0: (255, 0), 1: (255,)}
    >>> carry_weights({0: (2, 5)}, {0: (100, 155)}, {0: (1, 2)})  # hop 1 went, 2 keeps all
    {0: (255, 0)}
    """
    out: Weights = {}
    for node, hops in sets.items():
        had: dict[int, int] = {}
        if old is not None and node in old:
            before = old[node]
            if isinstance(before, Mapping):
                had = dict(before)
            elif old_sets is not None and node in old_sets:
                had = dict(zip(old_sets[node], before))
        out[node] = scaled([had.get(h, 0) for h in hops])
    return out


def scaled(raw: Sequence[float]) -> tuple[int, ...]:
    """``raw`` (non-negative) as integers summing to :data:`WEIGHT_SCALE`, largest remainder
    first; all on the first when ``raw`` sums to 0.

    >>> scaled([1, 1, 1]), scaled([0, 0]), scaled([3])
    ((85, 85, 85), (255, 0), (255,))
    """
    total = float(sum(raw))
    if total <= 0:
        return (WEIGHT_SCALE,) + (0,) * (len(raw) - 1)
    exact = [WEIGHT_SCALE * r / total for r in raw]
    out = [int(x) for x in exact]
    by_remainder = sorted(range(len(raw)), key=lambda i: out[i] - exact[i])
    for i in by_remainder[:WEIGHT_SCALE - sum(out)]:
        out[i] += 1
    return tuple(out)


def gallager_step(sets: Mapping[int, Sequence[int]], weights: Mapping[int, Sequence[int]],
                  hop_marginal: np.ndarray, destination: int, step: float = STEP) -> Weights:
    """One drift check's move of traffic towards the hops of least marginal delay.

    At each node, with ``m_k = marginal(node, k) + D'_k`` (:func:`marginal_delays_s` on the
    current weights) and ``m*`` the smallest, every other hop gives the hop of ``m*``
    ``min(w_k, round(255 * step * (m_k - m*) / m*), MAX_SHIFT)`` of its weight, when that is
    at least :data:`MIN_SHIFT` (or all ``w_k``). Nothing moves at a node whose marginal delays
    differ by less than about ``1.5 / (255 * step)`` of ``m*`` (2.4 % at the default step);
    repeated, the weights settle where the used hops' marginal delays are equal (to that
    quantum), or with all traffic on the least one.

    Examples
    --------
    Two hops to the destination; the first's queue grows, so its marginal delay is 4x:

    >>> m = np.array([[0.0, 4.0, 1.0, 0], [0, 0, 0, 1e-9], [0, 0, 0, 1e-9], [0, 0, 0, 0]])
    >>> w = {0: (255, 0), 1: (255,), 2: (255,)}
    >>> sets = {1: (3,), 2: (3,), 0: (1, 2)}
    >>> for _ in range(3):
    ...     w = gallager_step(sets, w, m, 3); w[0]
    (239, 16)
    (223, 32)
    (207, 48)
    """
    marginal = marginal_delays_s(sets, weights, hop_marginal, destination)
    out: Weights = {}
    for node, hops in sets.items():
        w = list(weights[node])
        if len(hops) > 1:
            m = [float(hop_marginal[node, h]) + marginal[h] for h in hops]
            best = min(range(len(hops)), key=m.__getitem__)
            for i, m_i in enumerate(m):
                if i == best or w[i] == 0:
                    continue
                excess = (m_i - m[best]) / m[best] if m[best] > 0 else math.inf
                shift = min(w[i], MAX_SHIFT) if not math.isfinite(excess) else \
                    min(w[i], MAX_SHIFT, round(WEIGHT_SCALE * step * excess))
                if shift < min(MIN_SHIFT, w[i]):
                    continue  # one quantum alone: the marginal delays are equal enough
                w[i] -= shift
                w[best] += shift
        out[node] = tuple(w)
    return out


# --- 5. splitting at a UAV ------------------------------------------------------------------

class Splitter:
    """Per-packet split over a node's next hops by their weights: smooth weighted round robin.

    Per packet rather than per flowlet: the weights are Gallager's fractions of each hop's
    traffic, which a per-packet split meets exactly over any 255 packets and a flowlet split
    only on average over many flowlets; the price is reordering, which MAVLink's receivers
    tolerate (its ``seq`` detects loss, it does not reorder). Deterministic (no random draw):
    each pick adds every hop's weight to its credit, takes the hop of largest credit and
    takes 255 from it (nginx's smooth weighted round robin), so the hops interleave.

    >>> s = Splitter()
    >>> [s.pick("d", (1, 2), (170, 85)) for _ in range(6)]
    [1, 2, 1, 1, 2, 1]
    """

    def __init__(self) -> None:
        self._credit: dict[object, dict[int, int]] = {}

    def pick(self, key, hops: Sequence[int], weights: Sequence[int]) -> int:
        """The next hop of the next packet of ``key`` (e.g. a destination); a hop of weight 0
        is never picked unless all are 0 (then the first)."""
        if len(hops) == 1 or not any(weights):
            return hops[0]
        credit = self._credit.setdefault(key, {})
        for h in list(credit):
            if h not in hops:
                del credit[h]
        best, best_credit = hops[0], -math.inf
        for h, w in zip(hops, weights):
            c = credit.get(h, 0) + w
            credit[h] = c
            if w > 0 and c > best_credit:
                best, best_credit = h, c
        credit[best] -= sum(weights)
        return best
