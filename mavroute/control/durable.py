"""ACKs held until the state that holds their notice is durable (``serve --state-dir``).

An ACK that says a notice is applied (ACCEPTED, DUPLICATE) promises that a restart will not
forget it. With a state directory, :class:`DurableAcks` holds each such ACK with the state
version that holds its notice, and releases it once the driver says that version is on disk
(:meth:`DurableAcks.mark_durable`). Every other reply (a REJECTED ACK, a withdrawal) goes at
once. At most :data:`MAX_HELD_ACKS` wait; beyond that the oldest is dropped and counted
(``acks_dropped``): its sender retries.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable

from ..link.events import ACCEPTED, DUPLICATE, AttackAck
from .outgoing import Outgoing

MAX_HELD_ACKS = 4096
"""ACKs waiting for the disk; beyond this the oldest is dropped (its sender retries)."""


class DurableAcks:
    """The ACKs waiting for the state version that holds their notice.

    Parameters
    ----------
    counters : collections.Counter
        Where ``acks_dropped`` is counted.
    limit : int
        Most ACKs held at once (:data:`MAX_HELD_ACKS`).
    """

    def __init__(self, counters: Counter, limit: int = MAX_HELD_ACKS):
        self._counters = counters
        self._limit = limit
        self._held: list[tuple[int, Outgoing]] = []  # (state version, ACK), oldest first
        self.durable_version = -1
        """The newest state version on disk (-1: nothing saved yet)."""

    def __len__(self) -> int:
        return len(self._held)

    def hold(self, messages: Iterable[Outgoing], version: int) -> list[Outgoing]:
        """The replies of a state at ``version`` that may go now; the ACKs of applied notices
        wait, unless ``version`` is durable already."""
        if version <= self.durable_version:
            return list(messages)
        now = []
        for item in messages:
            event = item.event
            if isinstance(event, AttackAck) and event.result in (ACCEPTED, DUPLICATE):
                self._held.append((version, item))
                if len(self._held) > self._limit:
                    del self._held[0]
                    self._counters["acks_dropped"] += 1
            else:
                now.append(item)
        return now

    def mark_durable(self, version: int) -> list[Outgoing]:
        """State ``version`` is on disk: the ACKs it makes true, to send now."""
        self.durable_version = max(self.durable_version, version)
        ready = [item for v, item in self._held if v <= version]
        if ready:
            self._held = [(v, item) for v, item in self._held if v > version]
        return ready

    def drop(self) -> int:
        """The state will never reach the disk (the final save failed): drop every held ACK,
        never sent as if durable; returns how many (counted in ``acks_dropped``)."""
        n = len(self._held)
        self._counters["acks_dropped"] += n
        self._held.clear()
        return n
