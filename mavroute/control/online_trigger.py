"""The online learning trigger (``serve --learning online``): when learned values re-route.

Every accepted ROUTE_HOP_REPORT is one update of the online learner
(:class:`mavroute.rl.online.OnlineQ`), with the trace carried up the pushed paths that take the
reported hop. When the greedy next hop of a UAV on a pushed path then differs from the pushed
one by more than the drift margin, a full recompute is due ``debounce_s`` later, and at most
once per ``drift_check_s`` (as the model mode's drift check). With ``explore`` > 0 the flows
are also re-pushed every :data:`~mavroute.control.config.DEFAULT_EXPLORE_S` so that a
fraction of the pushes can explore.

What reports taught is evidence with an age (docs/TRUST.md). The flows are also re-pushed
(a full recompute, which primes every entry no report holds from the model):

- when learned entries no report refreshed went back to the prior
  (:meth:`~mavroute.rl.online.OnlineQ.expire`): a route abandoned because of reports is tried
  again, so a lie cannot hold it once it stops;
- when a UAV's QUEUE_STATUS moved far (:func:`queue_moved_far`): its learned entries go back
  to the prior, which the new queue prices;
- when a measured loss rate the prior is priced with moved (a delay is learned from the
  reports themselves, a loss only through the prior's loss factor).

A report's cost is its delay times the link's loss factor
(:meth:`~mavroute.control.measured.MeasuredDelays.learning_delay_s`), its step scaled by the
reporter's weight.

The trigger owns that deadline: :meth:`OnlineTrigger.next_deadline_s` says when it may be due,
:meth:`OnlineTrigger.due` whether it is and why.
"""

from __future__ import annotations

import math

import numpy as np

from ..ids import SLOT_IDS, slot
from .config import DEFAULT_EXPLORE_S

QUEUE_MOVE_FACTOR = 4.0
QUEUE_MOVE_PACKETS = 8.0


def queue_moved_far(old: float, new: float) -> bool:
    """True when a reported queue moved by a factor of :data:`QUEUE_MOVE_FACTOR` or more and
    by :data:`QUEUE_MOVE_PACKETS` packets or more (the learner then forgets that UAV's hops).

    Examples
    --------
    >>> queue_moved_far(1, 400), queue_moved_far(1, 4), queue_moved_far(20, 60)
    (True, False, False)
    """
    low, high = min(old, new), max(old, new)
    return high - low >= QUEUE_MOVE_PACKETS and high >= QUEUE_MOVE_FACTOR * low


EXPLORE_REASON = "explore"
"""The reason of a recompute that only re-pushes the flows so that some pushes explore; its
report is logged at DEBUG."""


class OnlineTrigger:
    """The online learner's updates and the recompute they make due.

    Parameters
    ----------
    online : mavroute.rl.online.OnlineQ
    config : RouterConfig
        ``debounce_s``, ``drift_check_s``, ``drift_ratio``, ``drift_min_excess_s`` and
        ``explore``.
    tables : NextHopTables
        What was pushed (the next hop each report is compared with).
    flows : dict
        The router's flows (their pushed paths carry the traces).
    measured : MeasuredDelays
        The measured hop delays (each report's loss-priced cost; their version).
    """

    def __init__(self, online, config, tables, flows, measured):
        self.online = online
        self._config = config
        self._tables = tables
        self._flows = flows
        self._measured = measured
        self._primed_loss = measured.loss_version
        """The measured loss version the last full recompute primed the prior with."""
        self.due_s: float | None = None
        """When a recompute for a changed greedy next hop (or an exploring push) is due."""
        self.reason = ""
        self._last_full_s = -math.inf
        """When the last full recompute started (the trigger waits drift_check_s after it)."""
        self._next_explore_s = -math.inf
        self._links: np.ndarray | None = None
        """The links of the last installed job (attacked UAVs cut), where a learned change may
        send (the link set changing makes a full recompute anyway)."""
        self._paths: tuple[tuple[int, int], dict[int, list[list[int]]]] | None = None
        """((route_version, flows), destination -> pushed paths), for the traces."""

    # --- verbs -----------------------------------------------------------------------------

    def observe(self, hop, now: float) -> None:
        """One online update from an accepted report (slot indices); makes a recompute due
        (after the debounce) when a greedy next hop on a pushed path now differs from the
        pushed one."""
        dest = SLOT_IDS[hop.destination]
        pushed = self._tables.next_hops(dest)
        x, y, d = hop.sender, hop.next_hop, hop.destination
        a_next = pushed.get(SLOT_IDS[y]) if y != d else None
        delay_s = self._measured.learning_delay_s(hop)
        if delay_s is None:
            return
        upstream = self._upstream(dest, SLOT_IDS[x], SLOT_IDS[y])
        if self.online.observe(x, y, d, delay_s, None if not a_next else slot(a_next), upstream,
                               now, hop.weight) is None:
            return
        if self.due_s is not None or self._links is None:
            return
        cfg = self._config
        for u in {x, *(u for u, _, _ in upstream)}:
            was = pushed.get(SLOT_IDS[u])
            if not was:
                continue
            best = self.online.better(d, u, slot(was), self._links[u], cfg.drift_min_excess_s,
                                      cfg.drift_ratio)
            if best is not None:
                # after the debounce, and at most once per drift_check_s (as the drift check)
                self.due_s = max(now + cfg.debounce_s, self._last_full_s + cfg.drift_check_s)
                self.reason = (f"learned: {SLOT_IDS[u]} now sends to {SLOT_IDS[best]} for "
                               f"{dest} (was {was})")
                return

    def queue_moved(self, sysid: int, old: float, new: float, now: float) -> None:
        """``sysid``'s QUEUE_STATUS went from ``old`` to ``new``: when that is far
        (:func:`queue_moved_far`), what was learned of its hops goes back to the prior and the
        flows are re-pushed after the debounce."""
        if not queue_moved_far(old, new):
            return
        self.online.forget_sender(slot(sysid))
        if self.due_s is None:
            self.due_s = now + self._config.debounce_s
            self.reason = f"queue of {sysid} {old:g} -> {new:g}"

    def tick(self, now: float) -> bool:
        """The timed work at ``now``: re-push when learned values expired or the measured
        costs moved, or for an exploring push. True when a recompute is due now
        (:meth:`due`)."""
        if self.online.expire(now) and self.due_s is None and self._flows:
            self.due_s, self.reason = now, "learned values expired"
        if self._measured.loss_version != self._primed_loss and self.due_s is None \
                and self._flows:
            cfg = self._config
            self.due_s = max(now + cfg.debounce_s, self._last_full_s + cfg.drift_check_s)
            self.reason = "measured loss moved"
        explore_s = self._explore_due_s()
        if self.due_s is None and explore_s is not None and now >= explore_s:
            self._next_explore_s = now + DEFAULT_EXPLORE_S
            self.due_s, self.reason = now, EXPLORE_REASON
        return self.due(now) is not None

    def due(self, now: float) -> str | None:
        """The reason of the full recompute due at ``now``, or None."""
        if self.due_s is not None and now >= self.due_s and self._flows:
            return self.reason
        return None

    def full_started(self, now: float) -> None:
        """A full recompute started at ``now``: it takes in what was learned."""
        self.due_s, self._last_full_s = None, now
        self._primed_loss = self._measured.loss_version

    def installed(self, q: dict, delay_s: np.ndarray) -> None:
        """A job was installed: its primed Q-tables (destination slot -> values; what the
        reports learned meanwhile stays) and the links it routed on."""
        for d, values in q.items():
            self.online.adopt(d, values)
        if q:
            self._links = np.isfinite(delay_s)

    def next_deadline_s(self) -> float | None:
        """When :meth:`tick` may find a recompute due (None: never, or no flows)."""
        if not self._flows:
            return None
        if self.due_s is not None:
            return self.due_s
        at = [t for t in (self._explore_due_s(), self.online.next_expiry_s()) if t is not None]
        if self._measured.loss_version != self._primed_loss:
            at.append(self._last_full_s + self._config.drift_check_s)
        return min(at, default=None)

    # --- helpers ---------------------------------------------------------------------------

    def _pushed(self):
        return ((f.key, path) for f in self._flows.values()
                if f.computed and (path := f.path) is not None)

    def _explore_due_s(self) -> float | None:
        """When the next exploring re-push is due: every :data:`DEFAULT_EXPLORE_S` with
        ``explore`` > 0 while some flow has a pushed path; None otherwise (nothing to explore
        from, so no deadline)."""
        if self._config.explore <= 0 or next(self._pushed(), None) is None:
            return None
        return self._next_explore_s

    def _upstream(self, dest: int, x: int, y: int) -> list[tuple[int, int, int]]:
        """(u, v, k) in slots: the pairs k hops before x on the pushed paths to ``dest`` that
        take x -> y, each once with its nearest k (the trace of :mod:`mavroute.rl.online`)."""
        key = (self._tables.route_version, len(self._flows))
        if self._paths is None or self._paths[0] != key:
            paths: dict[int, list[list[int]]] = {}
            for f in self._flows.values():
                if (p := f.path) is not None:
                    paths.setdefault(f.destination, []).append(p)
            self._paths = (key, paths)
        nearest: dict[tuple[int, int], int] = {}
        for path in self._paths[1].get(dest, ()):
            for at in range(1, len(path) - 1):
                if path[at] == x and path[at + 1] == y:
                    for k in range(1, at + 1):
                        pair = (slot(path[at - k]), slot(path[at - k + 1]))
                        nearest[pair] = min(nearest.get(pair, k), k)
        return [(u, v, k) for (u, v), k in nearest.items()]
