"""When the state and the Q-tables are written (``serve --state-dir``), sans-IO.

The state a restart needs (flows, attacked set, notices' seqs, route version; state.json) is
written whenever it changed, at most once per ``state_save_interval_s``; the ACKs of applied
notices wait for it (:mod:`~mavroute.control.durable`). The Q-tables are only a warm start, so
they are written apart and paced: a recompute changes them, a save writes at most
``Q_SAVE_BYTES_PER_S * q_save_interval_s`` bytes of changed tables (at least one table, so a
table larger than that still goes), and the next save waits until the rate allows what was
written. Each learned report of the online mode changes them too, but only the last save (at
stop) counts those: written every interval while reports flow, they would keep the disk busy.

:class:`SavePolicy` decides; the service does the writing in its state thread and tells the
policy what happened.
"""

from __future__ import annotations

import math

Q_SAVE_BYTES_PER_S = 1 << 20
"""Q files are written at most this fast on average: a save writes tables up to
``Q_SAVE_BYTES_PER_S * q_save_interval_s`` bytes (at least one table), and the next waits
until the rate allows what it wrote."""


class SavePolicy:
    """Which save is due, and how much of the Q-tables it may write.

    Parameters
    ----------
    q_save_interval_s : float
        Least time between two Q saves (0: a save writes one table, then waits what the rate
        asks).
    bytes_per_s : int
        The Q files' average write rate (:data:`Q_SAVE_BYTES_PER_S`).
    """

    def __init__(self, q_save_interval_s: float, bytes_per_s: int = Q_SAVE_BYTES_PER_S):
        if not q_save_interval_s >= 0 or not bytes_per_s > 0:
            raise ValueError(f"q_save_interval_s must be >= 0 and bytes_per_s > 0, got "
                             f"{q_save_interval_s} and {bytes_per_s}")
        self.q_save_interval_s = q_save_interval_s
        self.bytes_per_s = bytes_per_s
        self.q_saved_version: tuple[int, int] = (-1, -1)
        """The engine's q_version whose tables are on disk ((-1, -1): none yet)."""
        self.next_q_save_s = -math.inf
        """The earliest time of the next Q save."""

    def q_due(self, q_version: tuple[int, int], pending: int, final: bool = False) -> bool:
        """Q-tables changed since they were last written, or ``pending`` of them wait for
        their turn (the last save's budget ran out). Online updates alone (the second part
        of ``q_version``) count only for the ``final`` save."""
        if pending > 0:
            return True
        if final:
            return q_version != self.q_saved_version
        return q_version[0] != self.q_saved_version[0]

    def state_due(self, state_version: int, durable_version: int, q_version: tuple[int, int],
                  pending: int, now: float) -> bool:
        """Something is not on disk yet: a state change, or Q-tables past their interval."""
        return state_version != durable_version or (
            self.q_due(q_version, pending) and now >= self.next_q_save_s)

    def q_save_now(self, q_version: tuple[int, int], pending: int, now: float,
                   final: bool = False) -> bool:
        """A Q save should run now (after the state save): due, and its interval passed or
        it is the ``final`` one."""
        return self.q_due(q_version, pending, final) and (final or now >= self.next_q_save_s)

    def q_budget(self, final: bool = False) -> int | None:
        """Bytes the Q save starting now may write (None: no limit, the ``final`` save)."""
        return None if final else int(self.bytes_per_s * self.q_save_interval_s)

    def q_started(self, now: float) -> None:
        """A Q save starts at ``now``: the next waits an interval at least (also when this one
        fails)."""
        self.next_q_save_s = now + self.q_save_interval_s

    def q_saved(self, q_version: tuple[int, int], written: int, now: float) -> None:
        """The Q save started at ``now`` wrote ``written`` bytes of the tables of
        ``q_version``: the next waits until the rate allows them."""
        self.q_saved_version = q_version
        self.next_q_save_s = now + max(self.q_save_interval_s, written / self.bytes_per_s)

    def next_deadline_s(self, q_version: tuple[int, int], pending: int) -> float | None:
        """When a Q save is next due by time alone (None: none is due)."""
        return self.next_q_save_s if self.q_due(q_version, pending) else None
