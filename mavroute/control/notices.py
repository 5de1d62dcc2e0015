"""Attack notices: sequence memory, apply, and the ACK policy (DESIGN "Service behaviour" 6).

Notices are idempotent by (sender, seq): a notice already applied is answered DUPLICATE and
changes nothing, also when it arrives again as a byte-identical copy of a signed packet (which
the codec refuses as ``replayed``: the signature was good, the network duplicated it). A
``replayed`` notice that was never applied is dropped without an ACK: it may be a replay, or a
genuine notice the network reordered behind a newer packet of its stream, and only silence
serves both (REJECTED would make a genuine sender give up; it retries with a fresh timestamp).

Memory is bounded whatever arrives: at most :data:`NOTICE_MEMORY` seqs per sender, and senders
are sysids, so at most 255 of them.
"""

from __future__ import annotations

import logging
from array import array
from collections import Counter
from collections.abc import Hashable, Iterator
from dataclasses import dataclass

from ..link.events import (
    ACCEPTED,
    DUPLICATE,
    REJECTED,
    STATE_ATTACKED,
    UNKNOWN_SYSTEM,
    AttackAck,
    AttackNotice,
    Refused,
)
from ..logutil import LogLimiter
from .nodes import NodeTable
from .outgoing import Outgoing

logger = logging.getLogger("mavroute.control.router")

NOTICE_MEMORY = 1024
"""(sender, seq) pairs remembered per sender to answer DUPLICATE (oldest forgotten first):
a :class:`SeqMemory` of 10 KiB per sender, so at most 2.6 MB for all 255 senders."""
NOTICE_PERSIST = 64
"""The newest seqs per sender that a snapshot keeps for a restart."""


class SeqMemory:
    """The last ``size`` distinct seqs (uint16) of one sender, in a fixed 8 KiB bitmap plus a
    ring of ``size`` uint16: membership is one bit test, memory never grows.

    Examples
    --------
    >>> seen = SeqMemory(size=2)
    >>> seen.add(7); seen.add(9); seen.add(7); seen.add(11)   # 7 is forgotten first
    >>> 7 in seen, 9 in seen, list(seen), len(seen)
    (False, True, [9, 11], 2)
    """

    __slots__ = ("_bits", "_ring", "_next", "_count")

    def __init__(self, size: int = NOTICE_MEMORY):
        self._bits = bytearray(65536 // 8)
        self._ring = array("H", bytes(2 * size))
        self._next = 0
        self._count = 0

    def __contains__(self, seq: int) -> bool:
        return 0 <= seq <= 0xFFFF and bool(self._bits[seq >> 3] >> (seq & 7) & 1)

    def add(self, seq: int) -> None:
        """Remember ``seq`` (a no-op when remembered); forget the oldest when full."""
        if seq in self:
            return
        ring = self._ring
        if self._count == len(ring):
            old = ring[self._next]
            self._bits[old >> 3] &= ~(1 << (old & 7)) & 0xFF
        else:
            self._count += 1
        ring[self._next] = seq
        self._bits[seq >> 3] |= 1 << (seq & 7)
        self._next = (self._next + 1) % len(ring)

    def __len__(self) -> int:
        return self._count

    def __iter__(self) -> Iterator[int]:
        """Oldest first."""
        ring, size = self._ring, len(self._ring)
        start = (self._next - self._count) % size
        return (ring[(start + k) % size] for k in range(self._count))


@dataclass(frozen=True, slots=True)
class NoticeOutcome:
    """What one notice did: the ACKs to send and what changed."""

    replies: list[Outgoing]
    remembered: bool = False
    """The (sender, seq) is new and remembered: a restart must not lose it."""
    attacked: int | None = None
    """The sysid newly destroyed (its flows' recompute is due at once)."""


class Notices:
    """Applies attack notices to a :class:`NodeTable` and answers each with an ACK.

    Parameters
    ----------
    nodes : NodeTable
    signing_required : bool
        Refuse unsigned notices (REJECTED).
    counters : collections.Counter
        ``notices_<result>`` is counted here (the router's counters).
    """

    def __init__(self, nodes: NodeTable, signing_required: bool, counters: Counter):
        self.nodes = nodes
        self.signing_required = signing_required
        self.counters = counters
        self._seen: dict[int, SeqMemory] = {}  # sender sysid -> seqs applied
        self._warnings = LogLimiter(logger)

    def senders(self) -> int:
        """How many senders have a sequence memory (at most 255)."""
        return len(self._seen)

    def remembered(self, sender: int) -> list[int]:
        """The seqs of ``sender`` remembered for DUPLICATE, oldest first."""
        return list(self._seen.get(sender, ()))

    def _ack(self, notice, address: Hashable, result: int, reason: str) -> list[Outgoing]:
        self.counters[f"notices_{reason}"] += 1
        ack = AttackAck(notice.sysid, notice.seq or 0, notice.attacked_system or 0, result)
        return [Outgoing(ack, address)]

    def receive(self, notice: AttackNotice, address: Hashable, now: float) -> NoticeOutcome:
        """Mark a UAV destroyed (or restored) and acknowledge.

        DUPLICATE for a (sender, seq) already applied, changing nothing; UNKNOWN_SYSTEM for a
        sysid never heard, changing nothing; REJECTED for an unsigned notice when signing is
        required.
        """
        nodes = self.nodes
        nodes.observe(notice.sysid, address, now)
        who = f"ROUTE_ATTACK_NOTICE (61501) seq {notice.seq} from sysid {notice.sysid}"
        if self.signing_required and not notice.signed:
            self._warnings.log(logging.WARNING, "unsigned notice", now, "%s refused: unsigned",
                               who)
            return NoticeOutcome(self._ack(notice, address, REJECTED, "rejected"))
        seen = self._seen.get(notice.sysid)
        if seen is not None and notice.seq in seen:
            return NoticeOutcome(self._ack(notice, address, DUPLICATE, "duplicate"))
        target = notice.attacked_system
        if not nodes.known(target):
            self._warnings.log(logging.WARNING, "unknown notice", now,
                               "%s names sysid %d, never heard: ignored", who, target)
            return NoticeOutcome(self._ack(notice, address, UNKNOWN_SYSTEM, "unknown"))
        if seen is None:
            seen = self._seen[notice.sysid] = SeqMemory()
        seen.add(notice.seq)
        attacked = None
        if notice.state == STATE_ATTACKED:
            if nodes.mark_attacked(target):
                attacked = target
                logger.info("uav %d destroyed (%s)", target, who)
        elif nodes.mark_restored(target):
            logger.info("uav %d restored (%s); links return on the next check", target, who)
        return NoticeOutcome(self._ack(notice, address, ACCEPTED, "accepted"), True, attacked)

    def refused(self, event: Refused, address: Hashable, now: float) -> list[Outgoing]:
        """A notice refused by signing: an unsigned or forged notice is answered REJECTED.

        A refused packet teaches nothing (not even its sender's address). A ``replayed``
        notice (good signature, old timestamp) is answered DUPLICATE when its (sender, seq)
        was applied (a copy the network made), and not at all otherwise (see the module
        docstring); ``notices_replayed`` counts those.
        """
        if event.reason == "replayed":
            if event.seq in self._seen.get(event.sysid, ()):
                return self._ack(event, address, DUPLICATE, "duplicate")
            self.counters["notices_replayed"] += 1
            self._warnings.log(logging.WARNING, "replayed notice", now,
                               "ROUTE_ATTACK_NOTICE (61501) seq %s from sysid %d about sysid %s "
                               "dropped unanswered: its signature timestamp is not newer than "
                               "its stream's (a replay, a reordered datagram or a sender clock "
                               "over a minute behind)", event.seq, event.sysid,
                               event.attacked_system)
            return []
        self._warnings.log(logging.WARNING, ("refused notice", event.reason), now,
                           "ROUTE_ATTACK_NOTICE (61501) seq %s from sysid %d about sysid %s "
                           "refused: %s", event.seq, event.sysid, event.attacked_system,
                           event.reason)
        return self._ack(event, address, REJECTED, "rejected")

    # --- persistence -----------------------------------------------------------------------

    def snapshot(self) -> dict[str, list[int]]:
        """The newest :data:`NOTICE_PERSIST` seqs of each sender, keyed by str(sender)."""
        return {str(s): list(seqs)[-NOTICE_PERSIST:] for s, seqs in self._seen.items()}

    @staticmethod
    def parse(state) -> dict[int, list[int]]:
        """Check a :meth:`snapshot`; raises ValueError (changing nothing) when malformed."""
        try:
            notices = {int(sender): [int(seq) for seq in seqs]
                       for sender, seqs in state.items()}
        except (TypeError, ValueError, AttributeError) as exc:
            raise ValueError(f"router state: {exc!r}") from None
        if any(not 0 <= sender <= 255 or not all(0 <= q <= 0xFFFF for q in seqs)
               for sender, seqs in notices.items()):
            raise ValueError("router state: a notice sender or a seq is out of range")
        return notices

    def restore(self, notices: dict[int, list[int]]) -> None:
        """Remember the seqs of a parsed snapshot (on top of those remembered)."""
        for sender, seqs in notices.items():
            seen = self._seen.setdefault(sender, SeqMemory())
            for seq in seqs[-NOTICE_MEMORY:]:
                seen.add(seq)
