"""Every time the router waits for, in one object (sans-IO: ``now`` is always passed in).

- the link check: the link set is compared with the one the flows were routed on at most once
  per ``link_check_s``, and only when the node table changed since the last check;
- the debounce: a full recompute is due ``debounce_s`` after a link change was noticed;
- the repeats of new updates, every ``repeat_interval_s``, and the refresh, every
  ``refresh_s``;
- the drift check: at most once per link check, when the costs changed since the last check or
  full recompute and the planner finds the change large enough
  (:meth:`~mavroute.control.plan.Planner.cost_moved`), a job prices the pushed paths against
  the optimum (:class:`~mavroute.control.recompute.DriftCheck`);
- the job in flight (at most one) and whether a recompute may be due at once (an attack, a new
  flow, a passed debounce, a drift check): :attr:`Schedule.wake`.

Its fields are read from outside, never written: the router's parts tell it what happened
through its verbs (:meth:`Schedule.request`, :meth:`Schedule.poll`, :meth:`Schedule.job_started`,
:meth:`Schedule.job_finished`, :meth:`Schedule.job_abandoned`, :meth:`Schedule.repeated`, ...).
The other deadlines of the router live with the parts that own them (the node table's
timeouts, the measured delays' staleness, the online trigger, the prepared recoveries' round);
:meth:`mavroute.control.router.Router.next_deadline_s` is the earliest of them all.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

ATTACK, FLOW, DRIFT, LEARNED, RETRY = "attack", "flow", "drift", "learned", "retry"
REQUESTS = (ATTACK, FLOW, DRIFT, LEARNED, RETRY)
"""Why a recompute may be due at once (:meth:`Schedule.request`)."""


@dataclass
class Schedule:
    """The router's deadlines (seconds on the caller's clock; None: not scheduled)."""

    debounce_s: float
    refresh_s: float
    repeat_interval_s: float
    link_check_s: float
    last_check_s: float = -math.inf
    checked_version: int = -1
    """Node-table version at the last link check."""
    links_due_s: float | None = None
    """When the full recompute for a noticed link change is due."""
    debounce_fired: bool = False
    """``links_due_s`` has passed and raised :attr:`wake`."""
    next_refresh_s: float | None = None
    next_repeat_s: float | None = None
    in_flight: object | None = None
    """The :class:`~mavroute.control.recompute.RecomputeJob` started and not yet finished."""
    wake: bool = False
    """A recompute may be due now; cleared when one is asked for while none is in flight."""
    drift_check_s: float = 0.0
    """0: no drift checks; else the measured change is looked at once per ``link_check_s``
    while the costs move (:meth:`drift_due`)."""
    last_drift_s: float = -math.inf
    drift_version: int = -1
    """Cost version at the last drift check or full recompute."""
    last_look_s: float = -math.inf
    looked_version: int = -1
    """Cost version at the last look at the measured change (:meth:`drift_due`)."""
    drift_requested: bool = False
    """A drift check is due: the next :meth:`Router.start_recompute` with nothing else to do
    starts one."""

    # --- verbs -----------------------------------------------------------------------------

    def request(self, reason: str) -> None:
        """A recompute may be due at once (one of :data:`REQUESTS`); a :data:`DRIFT` request
        also asks the next :meth:`poll` with nothing else to do for a drift check."""
        if reason not in REQUESTS:
            raise ValueError(f"unknown request {reason!r}; choose from {', '.join(REQUESTS)}")
        if reason == DRIFT:
            self.drift_requested = True
        self.wake = True

    @property
    def busy(self) -> bool:
        """A job was started and is not finished yet."""
        return self.in_flight is not None

    def poll(self) -> bool:
        """A recompute is asked for: False while a job is in flight (ask again once it is
        finished), else True and :attr:`wake` cleared."""
        if self.in_flight is not None:
            return False
        self.wake = False
        return True

    def job_started(self, job) -> None:
        """``job`` runs now; it is the one in flight until :meth:`job_finished`."""
        if self.in_flight is not None:
            raise ValueError("a job is in flight already")
        self.in_flight = job

    def job_finished(self, job) -> None:
        """``job``'s result is being installed. Raises ValueError for a job not in flight."""
        if job is not self.in_flight:
            raise ValueError("finish_recompute got a job this router did not start")
        self.in_flight = None

    def job_abandoned(self, job) -> bool:
        """``job`` failed: its flows stay due (a full job's link change too). False when it
        was not the job in flight (nothing changes)."""
        if job is not self.in_flight:
            return False
        self.in_flight = None
        self.wake = True
        if job.full:
            self.links_changed(-math.inf)  # its link change is still to be routed
        return True

    def repeated(self, now: float, more: bool) -> None:
        """The due repeats were sent at ``now``; ``more``: some are left."""
        self.next_repeat_s = now + self.repeat_interval_s if more else None

    def _may_look(self, version: int) -> bool:
        return (self.drift_check_s > 0 and not self.drift_requested and self.links_due_s is None
                and version != self.drift_version and version != self.looked_version)

    def drift_due(self, now: float, version: int) -> bool:
        """True when the measured change since the last drift check should be looked at now
        (and record that it is): the costs (``version``) moved since the last look, which
        was at least ``link_check_s`` ago."""
        if not self._may_look(version) or now - self.last_look_s < self.link_check_s:
            return False
        self.last_look_s, self.looked_version = now, version
        return True

    def drift_checked(self, now: float, version: int) -> None:
        """The pushed paths were priced (or all recomputed) on node-table ``version``."""
        self.last_drift_s = now
        self.drift_version = version
        self.drift_requested = False

    def link_check_due(self, now: float, version: int) -> bool:
        """True when the link set should be compared now (and record that it is)."""
        if self.links_due_s is not None or version == self.checked_version:
            return False
        if now - self.last_check_s < self.link_check_s:
            return False
        self.last_check_s = now
        self.checked_version = version
        return True

    def links_changed(self, due_s: float) -> None:
        """A link change is to be routed: the full recompute is due at ``due_s``."""
        self.links_due_s = due_s
        self.debounce_fired = False

    def links_taken(self) -> None:
        """A full recompute took the link change in."""
        self.links_due_s = None
        self.debounce_fired = False

    def debounce_passed(self, now: float) -> bool:
        return self.links_due_s is not None and now >= self.links_due_s

    def fire_debounce(self, now: float) -> None:
        """Raise :attr:`wake` once when the debounce has passed."""
        if self.debounce_passed(now) and not self.debounce_fired:
            self.debounce_fired = True
            self.wake = True

    def refresh_due(self, now: float) -> bool:
        """True (and the next refresh scheduled) when the refresh is due; it takes the place
        of the pending repeats."""
        if self.next_refresh_s is None or now < self.next_refresh_s:
            return False
        self.next_refresh_s = now + self.refresh_s
        self.next_repeat_s = None
        return True

    def repeat_due(self, now: float) -> bool:
        return self.next_repeat_s is not None and now >= self.next_repeat_s

    def installed(self, now: float, repeats: bool) -> None:
        """A recompute was installed: start the refresh, and the repeats when there are."""
        if self.next_refresh_s is None:
            self.next_refresh_s = now + self.refresh_s
        if repeats and self.next_repeat_s is None:
            self.next_repeat_s = now + self.repeat_interval_s

    def next_deadline_s(self, version: int, expiry_s: float, cost_version: int | None = None
                        ) -> float | None:
        """The earliest time the router has timed work (None: none).

        ``version`` is the node table's; ``expiry_s`` the earliest a UAV can time out;
        ``cost_version`` the node table's cost version when there are pushed paths to check
        for drift (None: none). A passed debounce is not a deadline any more: it raised
        :attr:`wake`.
        """
        at = expiry_s
        if cost_version is not None and self.in_flight is None and self._may_look(cost_version):
            at = min(at, self.last_look_s + self.link_check_s)
        for t in (self.next_refresh_s, self.next_repeat_s):
            if t is not None and t < at:
                at = t
        if self.links_due_s is not None:
            if not self.debounce_fired and self.links_due_s < at:
                at = self.links_due_s
        elif version != self.checked_version:
            at = min(at, self.last_check_s + self.link_check_s)
        return None if at == math.inf else at
