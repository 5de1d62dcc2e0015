"""Online Sarsa(lambda) from measured hop delays: ``mavroute serve --learning online``.

The service keeps one Q-table per destination d, ``Q_d[x, y]``: the value of UAV x sending a
packet for d to neighbour y, in the reward units of :mod:`mavroute.rl.mdp` (r = -100 T, so
-100 times the delay to go). Every update comes from a ROUTE_HOP_REPORT, a delay some UAV
really measured, but the model is planned on too, in two places:

- the prior: a Q entry no report has updated holds ``-100 (T_xy + V_y)``, the link's delay
  and the least delay on from its far end, by Dijkstra on the model's delay matrix (priced by
  the measured delays where fresh), computed again by every recompute job for each flow
  it routes (:meth:`OnlineQ.route`, :meth:`OnlineQ.prime`). It is an estimate, not a
  bound: the true delay may be above or below it, and a greedy push follows it wherever no
  report has reached, so an unmeasured path is chosen on the model's word;
- the links: a next hop must be a link the model has (never a link it says is down, never an
  attacked UAV).

The update, for a report "x sent a packet for d to y, it took T" (numbers as in PAPER.md):

    r      = -100 T                                              reward, eq. (13) objective
    a'     = the next hop y was pushed for d (the policy's action at s' = y), Q_d[d, .] = 0
    delta  = r + gamma Q_d[y, a'] - Q_d[x, y]                                          (19)
    E(x, y) = 1; E(u_k, v_k) = (gamma lambda)^k for the pair k hops upstream of x  (20), ours
    Q_d   <- Q_d + alpha delta E                                                       (21)

(19) and (21) are the paper's. The trace (20) is the paper's accumulating trace as one
packet's episode would hold it when its hop at x is reported: 1 for the pair just taken,
(gamma lambda)^k for the pair taken k hops earlier, 0 elsewhere. What is ours is where the
earlier pairs come from: the service never sees one packet's whole path (reports of many
packets interleave), so the pairs upstream of x are read off the pushed paths of the flows
to d that run through the reported hop, each pair credited once with its nearest k. With
lambda = 0 this is one-step Sarsa (18)-(19): a measured delay reaches the UAVs upstream only
through later reports bootstrapping on it.

Pushes use the greedy next hops of Q_d (argmax over the model's links, eq. (22) with epsilon
0), except that a push may explore (:meth:`OnlineQ.route`): with probability ``explore``, and
only while explored pushes stay at most that fraction of all pushes, one UAV of the flow's
greedy path sends over a random other neighbour from which the destination can be reached;
the path continues greedily from there, and a detour that loops is not taken.

A learned value is evidence with an age (docs/TRUST.md): an entry no report has updated for
``forget_s`` goes back to the model's prior (:meth:`OnlineQ.expire`), and the router then
re-pushes the flows, so a route abandoned because of reports is tried again (probed) and a
lie cannot hold it once it stops; a UAV whose QUEUE_STATUS moves far has its learned entries
returned to the prior too (:meth:`OnlineQ.forget_sender`). A learned entry is the value of
its pushed continuation a'; when a push finds its far end with a better one (a lie expired,
a prior primed again), the entry is compared on that one (:meth:`OnlineQ._improve`), not on
the old detour until it expires in turn. A report's step is scaled by its
reporter's weight when it makes a hop cheaper, and a hop's cost is its delay times its loss
factor 1 / (1 - p) (:mod:`mavroute.control.measured`).

Defaults (:class:`OnlineParams`): alpha 0.1, gamma 1, lambda 0.9. Ours against the paper's
0.01 / 0.9 / 0.9 (PAPER.md): gamma 1 makes the return the end-to-end delay of eq. (6), so the
greedy path is objective (7)'s; alpha 0.1 follows a measured mean over about the last ten
reports of a hop instead of a hundred (measured delays are noisy, and queues move).
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass

import numpy as np

from ..argtypes import Number
from ..ids import SLOTS
from .mdp import REWARD_SCALE

EXPLORE_FRACTION = Number(0, 1)
"""The check of ``explore`` wherever it is set (``serve --explore``, the simulator): the
most fraction of pushes over a non-greedy next hop."""


@dataclass(frozen=True)
class OnlineParams:
    """Hyperparameters of the online learner (see the module docstring)."""

    alpha: float = 0.1
    """Step size of (21). Ours; the paper's is 0.01."""
    gamma: float = 1.0
    """Discount of (19). Ours; the paper's is 0.9."""
    lam: float = 0.9
    """lambda of the trace (20): the paper's. 0 is one-step Sarsa."""
    explore: float = 0.0
    """Most fraction of pushes that may send a flow over a non-greedy next hop."""
    forget_s: float = 5.0
    """A learned entry no report updated for this long returns to the model's prior."""

    def __post_init__(self):
        if not 0 < self.alpha <= 1 or not 0 < self.gamma <= 1 or not 0 <= self.lam <= 1:
            raise ValueError(f"need 0 < alpha <= 1, 0 < gamma <= 1, 0 <= lambda <= 1; got "
                             f"{self.alpha}, {self.gamma}, {self.lam}")
        if self.explore not in EXPLORE_FRACTION:
            raise ValueError(f"explore must be in [0, 1], got {self.explore}")
        if not self.forget_s > 0:
            raise ValueError(f"forget_s must be > 0, got {self.forget_s}")


@dataclass
class OnlineRoute:
    """What :meth:`OnlineQ.route` returns (the router's learner result): the path, no
    episodes (nothing is simulated), the primed Q-table, and whether the push explored."""

    path: list[int] | None
    q: np.ndarray
    explored: bool = False
    episodes: int = 0


class OnlineQ:
    """Q-values per (uav, destination, next hop), learned from measured hop delays.

    Indices are slots (sysid - 1). Entries are ``nan`` until primed from the model.

    Parameters
    ----------
    params : OnlineParams
    seed : int
        Seeds the exploration.

    Attributes
    ----------
    counters : collections.Counter
        ``online_updates`` (TD updates), ``online_unprimed`` (reports on an entry the model
        has not primed yet: recorded as a measurement, not learned), ``online_pushes``,
        ``online_explored`` (pushes over a non-greedy next hop), ``online_forgotten``
        (learned entries returned to the prior: no report for ``forget_s``, or the sender's
        queue moved).

    Examples
    --------
    A line 0 - 1 - 2 to destination 2, primed at 1 ms a hop; the hop 1 -> 2 is measured at
    3 ms. With alpha 1 and lambda 1 the trace carries the error to the hop upstream at once:

    >>> inf = np.inf
    >>> delay = np.full((254, 254), inf); delay[0, 1] = delay[1, 0] = delay[1, 2] = 1e-3
    >>> learner = OnlineQ(OnlineParams(alpha=1.0, lam=1.0))
    >>> learner.adopt(2, learner.route(delay, 0, 2).q)
    >>> round(float(learner.q[2][0, 1]), 6), round(float(learner.q[2][1, 2]), 6)
    (-0.2, -0.1)
    >>> round(learner.observe(1, 2, 2, 3e-3, next_hop=None, upstream=[(0, 1, 1)]), 6)
    -0.2
    >>> round(float(learner.q[2][0, 1]), 6), round(float(learner.q[2][1, 2]), 6)
    (-0.4, -0.3)
    """

    def __init__(self, params: OnlineParams = OnlineParams(), seed: int = 0):
        self.params = params
        self.q: dict[int, np.ndarray] = {}
        """Destination slot -> Q_d, shape (254, 254)."""
        self.visited: dict[int, np.ndarray] = {}
        """Destination slot -> bool (254, 254): the entries a report has updated. The others
        hold the model's prior, re-primed at every recompute (see :meth:`table`)."""
        self.updated_s: dict[int, np.ndarray] = {}
        """Destination slot -> float (254, 254): when each visited entry was last updated
        (``+inf`` for entries restored from a saved table until the first :meth:`expire`
        stamps them: they age from then)."""
        self.continuation: dict[int, np.ndarray] = {}
        """Destination slot -> int (254, 254): the next hop a' each directly updated entry
        (x, y) bootstrapped on, -1 for none (terminal, trace-only or restored)."""
        self._continued: dict[int, np.ndarray] = {}
        """Destination slot -> the copy of :attr:`continuation` taken with :meth:`table`
        (what the job's :meth:`route` corrects with)."""
        self.counters: Counter[str] = Counter()
        self._next_expiry_s = math.inf
        self._rng = np.random.default_rng(seed)

    # --- learning from a report ----------------------------------------------------------

    def observe(self, x: int, y: int, d: int, delay_s: float, next_hop: int | None,
                upstream: list[tuple[int, int, int]] = (), now: float = 0.0,
                weight: float = 1.0) -> float | None:
        """One measured hop x -> y of a packet for d (slots) at ``now``; returns delta, or
        None.

        ``next_hop`` is a', the hop y was pushed for d (None when y is d, or has none: then
        the target is the reward alone when y is d, and the report is not learned
        otherwise). ``upstream`` lists (u, v, k): pair (u, v) was taken k hops before x on
        a pushed path through x -> y. ``delay_s`` is the cost to learn: the router passes
        the measured delay times the link's loss factor, and for a lost packet the link's
        estimate so priced (:meth:`~mavroute.control.measured.MeasuredDelays.learning_delay_s`).
        ``weight`` (the reporter's, in [0, 1]) scales the step alpha of an update that makes
        the hop cheaper (a pull-in); one that makes it dearer is bounded by the measured
        ceiling instead and taken whole.
        """
        q = self.q.get(d)
        if q is None or math.isnan(q[x, y]):
            self.counters["online_unprimed"] += 1
            return None
        p = self.params
        r = -REWARD_SCALE * delay_s
        if y == d:
            q_next = 0.0                                                # terminal
        elif next_hop is None or math.isnan(q[y, next_hop]):
            self.counters["online_unprimed"] += 1
            return None
        else:
            q_next = float(q[y, next_hop])
        delta = r + p.gamma * q_next - float(q[x, y])                   # (19)
        alpha = p.alpha * (weight if delta > 0 else 1.0)  # only a pull-in is weighted
        q[x, y] += alpha * delta                                        # (21), E(x, y) = 1
        self.continuation[d][x, y] = -1 if y == d else next_hop
        visited, updated = self.visited[d], self.updated_s[d]
        visited[x, y] = True
        updated[x, y] = now
        decay = p.gamma * p.lam
        if decay > 0:
            for u, v, k in upstream:                                    # (20): (gamma lambda)^k
                if not math.isnan(q[u, v]):
                    q[u, v] += alpha * delta * decay ** k               # (21)
                    visited[u, v] = True
                    updated[u, v] = now
        self._next_expiry_s = min(self._next_expiry_s, now + p.forget_s)
        self.counters["online_updates"] += 1
        return delta

    def expire(self, now: float) -> bool:
        """Return every entry no report updated for ``forget_s`` to the prior (it is primed
        again by the next recompute); True when one was. Cheap when none can be due."""
        if now < self._next_expiry_s:
            return False
        horizon = now - self.params.forget_s
        forgot, nxt = 0, math.inf
        for d, visited in self.visited.items():
            updated = self.updated_s[d]
            updated[np.isposinf(updated)] = now  # restored: they age from now
            old = visited & (updated < horizon)
            n = int(old.sum())
            if n:
                visited[old] = False
                forgot += n
            if visited.any():
                nxt = min(nxt, float(updated[visited].min()) + self.params.forget_s)
        self._next_expiry_s = nxt
        self.counters["online_forgotten"] += forgot
        return forgot > 0

    def next_expiry_s(self) -> float | None:
        """The earliest time :meth:`expire` may return an entry to the prior (None: none)."""
        return None if self._next_expiry_s == math.inf else self._next_expiry_s

    def forget_sender(self, x: int) -> bool:
        """Return every learned entry of UAV ``x`` (a slot) sending to a neighbour to the
        prior, for every destination; True when there was one."""
        forgot = 0
        for visited in self.visited.values():
            n = int(visited[x].sum())
            if n:
                visited[x] = False
                forgot += n
        self.counters["online_forgotten"] += forgot
        return forgot > 0

    def greedy(self, d: int, x: int, allowed: np.ndarray) -> int | None:
        """x's greedy next hop for d among ``allowed`` (bool over slots); None if none."""
        q = self.q.get(d)
        return None if q is None else _best_next(q[x], allowed)

    def better(self, d: int, x: int, pushed: int, allowed: np.ndarray, min_excess_s: float,
               ratio: float) -> int | None:
        """x's greedy next hop for d when it beats the ``pushed`` one by more than
        ``max(min_excess_s, ratio * delay to go over pushed)`` (the drift check's hysteresis,
        so noise in the measured delays does not re-push); else None."""
        best = self.greedy(d, x, allowed)
        if best is None or best == pushed:
            return None
        q = self.q[d]
        now = float(q[x, pushed])
        if math.isnan(now):
            return best
        margin = REWARD_SCALE * max(min_excess_s, ratio * -now / REWARD_SCALE)
        return best if q[x, best] > now + margin else None

    # --- the prior and the pushes (run in the recompute job: pure but for the counters) --

    def prime(self, delay_s: np.ndarray, d: int, table: np.ndarray | None = None,
              value_s: np.ndarray | None = None) -> np.ndarray:
        """A copy of Q_d with every unset entry of a model link set from the model.

        The prior of hop x -> y is ``-100 (T_xy + V_y)``, V the model's least delay from y to
        d (Dijkstra on ``delay_s``, or ``value_s`` when given); ``-inf`` when d cannot be
        reached from y. Entries already learned are kept. The prior is the model's estimate
        of the delay to go, not a bound on it.
        """
        q = np.full((SLOTS, SLOTS), np.nan) if table is None else table.copy()
        if value_s is None:
            from ..optimum import DelayGraph

            value_s = DelayGraph(delay_s).delays_to(d)
        unset = np.isnan(q) & np.isfinite(delay_s)
        prior = -REWARD_SCALE * (delay_s + value_s[None, :])
        q[unset] = prior[unset]
        return q

    def route(self, delay_s: np.ndarray, source: int, destination: int, *, warm_start=None,
              explore: bool = True, **_settings) -> OnlineRoute:
        """The path to push for a flow: greedy on Q_d over the model's links, maybe explored.

        ``warm_start`` is a copy of Q_d (:meth:`table`) or None; the result carries it primed
        (give it to :meth:`adopt`). The path is None when the greedy walk loops or dead-ends
        (the router then falls back to Dijkstra and counts it). ``explore`` False keeps this
        push greedy (the router's recovery from an attack).
        """
        d = destination
        from ..optimum import DelayGraph

        value_s = DelayGraph(delay_s).delays_to(d)
        q = self.prime(delay_s, d, warm_start, value_s)
        allowed = np.isfinite(delay_s)
        reach = np.isfinite(value_s)
        if warm_start is not None and d in self._continued:
            self._improve(q, ~np.isnan(warm_start), self._continued[d], allowed & reach, d)
        path = _greedy_path(q, allowed, reach, source, d)
        self.counters["online_pushes"] += 1
        explored = False
        p = self.params
        if explore and path is not None and p.explore > 0 and len(path) > 1 and \
                self.counters["online_explored"] + 1 <= p.explore * self.counters["online_pushes"] \
                and self._rng.random() < p.explore:
            detour = self._explore(q, allowed, reach, path, d)
            if detour is not None:
                path, explored = detour, True
                self.counters["online_explored"] += 1
        return OnlineRoute(path, q, explored)

    def _improve(self, q, learned, continuation, allowed, d, passes: int = 8) -> None:
        """Raise each learned entry (x, y) whose continuation a' is no longer y's best by
        gamma (max_a Q[y, a] - Q[y, a']), in place: Sarsa's value of x -> y is that of the
        pushed continuation from y, and when y now has a better one (a lie on it expired, a
        prior was primed again) the greedy walk must not compare x -> y on the old one.
        Never lowers a value (a worse continuation is taught by the next reports); repeated
        while it moves something (a chain of such entries), at most ``passes`` times."""
        gamma = self.params.gamma
        xs, ys = np.nonzero(learned & (continuation >= 0))
        if not len(xs):
            return
        embedded = q[ys, continuation[xs, ys]]  # the continuation's value each entry holds
        for _ in range(passes):
            row = np.where(allowed[ys] & ~np.isnan(q[ys]), q[ys], -np.inf)
            best = row.max(axis=1)
            ok = np.isfinite(best) & np.isfinite(embedded) & (ys != d)
            gain = np.where(ok, np.maximum(best - embedded, 0.0), 0.0)
            moved = gain > 1e-12
            if not np.any(moved):
                return
            q[xs, ys] += gamma * gain
            embedded = np.where(moved, best, embedded)
            self.counters["online_improved"] += int(np.count_nonzero(moved))

    def _explore(self, q, allowed, reach, path, d) -> list[int] | None:
        """``path`` with one UAV sending over a random non-greedy neighbour (None: no such
        detour that reaches d without a loop)."""
        rng = self._rng
        for at in rng.permutation(len(path) - 1).tolist():
            x = path[at]
            options = [y for y in np.flatnonzero(allowed[x] & reach).tolist()
                       if y != path[at + 1] and y not in path[:at + 1]]
            if not options:
                continue
            y = options[int(rng.integers(len(options)))]
            rest = [y] if y == d else _greedy_path(q, allowed, reach, y, d)
            if rest is not None and set(rest).isdisjoint(path[:at + 1]):
                return path[:at + 1] + rest
        return None

    def adopt(self, d: int, primed: np.ndarray) -> None:
        """Take a recompute's priors for every entry no report has updated (learned ones
        win, also those learned while the job ran)."""
        q = self.q.get(d)
        if q is None:
            self.q[d] = primed.copy()
            self.visited[d] = np.zeros(primed.shape, dtype=bool)
            self.updated_s[d] = np.full(primed.shape, -math.inf)
            self.continuation[d] = np.full(primed.shape, -1, dtype=np.int16)
            return
        prior = ~self.visited[d] & ~np.isnan(primed)
        q[prior] = primed[prior]

    def table(self, d: int) -> np.ndarray | None:
        """A copy of Q_d for a recompute job, with the entries no report has updated unset:
        the job primes them again from its delay matrix, which holds the measured delays, so
        an untried detour is priced with what was measured since. None when there is none."""
        q = self.q.get(d)
        if q is None:
            return None
        out = q.copy()
        out[~self.visited[d]] = np.nan
        self._continued[d] = self.continuation[d].copy()
        return out

    def restore(self, d: int, values: np.ndarray) -> None:
        """Take back a saved :meth:`table` of destination ``d`` (a restart with
        ``--state-dir``): its learned entries stay learned, the ``nan`` ones are primed again
        by the next recompute.

        Raises
        ------
        ValueError
            For a table of the wrong shape, or with an entry above 0 (a Q-value is -100 times
            a delay) or +inf.
        """
        values = np.array(values, dtype=float)
        if values.shape != (SLOTS, SLOTS):
            raise ValueError(f"online Q-table has shape {values.shape}, not {(SLOTS, SLOTS)}")
        if np.any(values > 0):  # nan compares False: unset entries pass
            raise ValueError("online Q-table holds a value above 0")
        self.q[d] = values
        self.visited[d] = ~np.isnan(values)
        self.updated_s[d] = np.full(values.shape, math.inf)
        self.continuation[d] = np.full(values.shape, -1, dtype=np.int16)
        self._next_expiry_s = -math.inf  # restored values age from the first expiry

    def forget(self, d: int) -> None:
        """Drop Q_d (no flow goes to d any more)."""
        self.q.pop(d, None)
        self.visited.pop(d, None)
        self.updated_s.pop(d, None)
        self.continuation.pop(d, None)
        self._continued.pop(d, None)


def _greedy_path(q: np.ndarray, allowed: np.ndarray, reach: np.ndarray, source: int,
                 destination: int) -> list[int] | None:
    """Follow argmax Q from ``source`` over allowed links to reachable nodes; None on a loop
    or a dead end."""
    path, seen, x = [source], {source}, source
    while x != destination:
        y = _best_next(q[x], allowed[x] & reach)
        if y is None or y in seen:
            return None
        path.append(y)
        seen.add(y)
        x = y
    return path


def _best_next(q_row: np.ndarray, allowed: np.ndarray) -> int | None:
    """The next hop of highest Q among ``allowed`` (unset, nan, entries never count); None
    when no allowed entry is finite."""
    row = np.where(allowed & ~np.isnan(q_row), q_row, -np.inf)
    best = int(np.argmax(row))
    return best if math.isfinite(row[best]) else None
