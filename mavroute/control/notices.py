"""Attack notices: identity, order, apply, and the ACK policy (docs/PROTOCOL.md, "Notices:
identity and order").

Identity. A notice is the same notice only when its sender (sysid, compid), seq,
attacked_system and state are all equal: such a copy is answered DUPLICATE and changes nothing.
A seq reused with other content is a new notice (its sender restarted and counts from 0 again),
and two components of one system keep separate memories. A byte-identical copy of a signed
packet, which the codec refuses as ``replayed`` (the signature was good, the network duplicated
it), is answered DUPLICATE when it matches a remembered notice; a ``replayed`` notice that
matches none is dropped without an ACK: it may be a replay, or a genuine notice the network
reordered behind a newer packet of its stream, and only silence serves both (REJECTED would make
a genuine sender give up; it retries with a fresh timestamp).

Order. Per attacked UAV the notice with the newest ``time_usec`` wins: a new notice older than
the newest one applied about the same UAV is answered DUPLICATE ("received, changes nothing":
its sender stops) and not applied (``notices_superseded``). Equal times apply in arrival order.
Because of this rule, the identity memory is only a cache of answers: a notice forgotten and
applied again cannot undo a newer one.

Impossible notices (attacked_system 0 or 255, a state other than 0 or 1) reach the router as a
:class:`~mavroute.link.events.Refused` with reason ``"impossible"`` and are answered
UNKNOWN_SYSTEM (a sysid outside 1..254) or REJECTED (any other impossible value).

Memory is bounded whatever arrives: at most :data:`NOTICE_MEMORY` seqs per sender, and at most
:data:`MAX_SENDERS` senders (the one heard least recently is forgotten first).
"""

from __future__ import annotations

import logging
from array import array
from collections import Counter, OrderedDict
from collections.abc import Hashable, Iterator
from dataclasses import dataclass

from ..ids import MAX_UAV_SYSID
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
"""Notices remembered per sender to answer DUPLICATE (oldest forgotten first): a
:class:`SeqMemory` of 12 KiB per sender."""
MAX_SENDERS = 255
"""Senders (sysid, compid) with a memory; the one heard least recently is forgotten first
(at most 3 MB for all of them)."""
NOTICE_PERSIST = 64
"""The newest notices per sender that a snapshot keeps for a restart."""
UINT64_MAX = 0xFFFF_FFFF_FFFF_FFFF

Sender = tuple[int, int]
"""(sysid, compid) of a notice's sender."""


def content_code(attacked_system: int, state: int) -> int:
    """What a notice says, in one uint16: ``attacked_system * 2 + state`` (both in range).

    >>> content_code(8, 1), content_code(8, 0)
    (17, 16)
    """
    return attacked_system << 1 | state


class SeqMemory:
    """The last ``size`` distinct seqs (uint16) of one sender and what each said, in a fixed
    8 KiB bitmap plus two rings of ``size`` uint16: membership is one bit test, memory never
    grows.

    Examples
    --------
    >>> seen = SeqMemory(size=2)
    >>> seen.add(7); seen.add(9, 3); seen.add(7); seen.add(11)   # 7 is forgotten first
    >>> 7 in seen, 9 in seen, list(seen), len(seen), seen.get(9), seen.get(7)
    (False, True, [9, 11], 2, 3, None)
    >>> seen.add(9, 5); seen.get(9)              # a reused seq: the newer content replaces it
    5
    """

    __slots__ = ("_bits", "_ring", "_content", "_next", "_count")

    def __init__(self, size: int = NOTICE_MEMORY):
        self._bits = bytearray(65536 // 8)
        self._ring = array("H", bytes(2 * size))
        self._content = array("H", bytes(2 * size))
        self._next = 0
        self._count = 0

    def __contains__(self, seq: int) -> bool:
        return 0 <= seq <= 0xFFFF and bool(self._bits[seq >> 3] >> (seq & 7) & 1)

    def _index(self, seq: int) -> int:
        """Ring index of a remembered ``seq`` (one C-level scan of the live part)."""
        ring, size = self._ring, len(self._ring)
        if self._count < size:
            return ring.index(seq, 0, self._count)
        return ring.index(seq)

    def get(self, seq: int) -> int | None:
        """The content code remembered for ``seq``, or None."""
        if seq not in self:
            return None
        return self._content[self._index(seq)]

    def add(self, seq: int, content: int = 0) -> None:
        """Remember ``seq`` saying ``content`` (a reused seq takes the new content in place);
        forget the oldest when full."""
        if seq in self:
            self._content[self._index(seq)] = content
            return
        ring = self._ring
        if self._count == len(ring):
            old = ring[self._next]
            self._bits[old >> 3] &= ~(1 << (old & 7)) & 0xFF
        else:
            self._count += 1
        ring[self._next] = seq
        self._content[self._next] = content
        self._bits[seq >> 3] |= 1 << (seq & 7)
        self._next = (self._next + 1) % len(ring)

    def __len__(self) -> int:
        return self._count

    def __iter__(self) -> Iterator[int]:
        """Seqs, oldest first."""
        ring, size = self._ring, len(self._ring)
        start = (self._next - self._count) % size
        return (ring[(start + k) % size] for k in range(self._count))

    def items(self) -> Iterator[tuple[int, int]]:
        """(seq, content code), oldest first."""
        ring, content, size = self._ring, self._content, len(self._ring)
        start = (self._next - self._count) % size
        return ((ring[(start + k) % size], content[(start + k) % size])
                for k in range(self._count))


@dataclass(frozen=True, slots=True)
class NoticeOutcome:
    """What one notice did: the ACKs to send and what changed."""

    replies: list[Outgoing]
    remembered: bool = False
    """The notice is new and remembered: a restart must not lose it."""
    attacked: int | None = None
    """The sysid newly destroyed (its flows' recompute is due at once)."""


@dataclass(frozen=True, slots=True)
class ParsedNotices:
    """A checked snapshot (:meth:`Notices.parse`)."""

    memory: dict[Sender, list[tuple[int, int, int]]]
    """sender -> [(seq, attacked_system, state)], oldest first."""
    legacy: dict[int, list[int]]
    """sysid -> seqs of a state saved before notices had an identity (sysid and seq only)."""
    newest_usec: dict[int, int]
    """attacked sysid -> time_usec of the newest notice applied about it."""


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
        self._seen: OrderedDict[Sender, SeqMemory] = OrderedDict()  # least recent first
        self._legacy: dict[int, SeqMemory] = {}  # sysid -> seqs of an old-format state
        self._newest_usec: dict[int, int] = {}  # attacked sysid -> newest time_usec applied
        self._warnings = LogLimiter(logger)

    def senders(self) -> int:
        """How many senders (sysid, compid) have a memory (at most :data:`MAX_SENDERS`)."""
        return len(self._seen)

    def remembered(self, sender: int, compid: int | None = None) -> list[int]:
        """The seqs of ``sender`` remembered for DUPLICATE, oldest first (of every component
        of that sysid when ``compid`` is None)."""
        return [seq for (sysid, comp), seen in self._seen.items()
                if sysid == sender and compid in (None, comp) for seq in seen]

    def newest_usec(self, attacked_system: int) -> int | None:
        """time_usec of the newest notice applied about ``attacked_system`` (None: none)."""
        return self._newest_usec.get(attacked_system)

    def _memory(self, sysid: int, compid: int, create: bool = False) -> SeqMemory | None:
        key = (sysid, compid)
        seen = self._seen.get(key)
        if seen is not None:
            self._seen.move_to_end(key)
        elif create:
            if len(self._seen) >= MAX_SENDERS:
                self._seen.popitem(last=False)
            seen = self._seen[key] = SeqMemory()
        return seen

    def _ack(self, notice, address: Hashable, result: int, reason: str) -> list[Outgoing]:
        self.counters[f"notices_{reason}"] += 1
        ack = AttackAck(notice.sysid, notice.seq or 0, notice.attacked_system or 0, result)
        return [Outgoing(ack, address)]

    def receive(self, notice: AttackNotice, address: Hashable, now: float) -> NoticeOutcome:
        """Mark a UAV destroyed (or restored) and acknowledge.

        DUPLICATE for a copy of a remembered notice (same sender, seq, attacked_system and
        state) and for a notice older than the newest applied about the same UAV, changing
        nothing; UNKNOWN_SYSTEM for a sysid never heard, changing nothing; REJECTED for an
        unsigned notice when signing is required.
        """
        nodes = self.nodes
        nodes.observe(notice.sysid, address, now)
        who = (f"ROUTE_ATTACK_NOTICE (61501) seq {notice.seq} from sysid {notice.sysid} "
               f"compid {notice.compid}")
        if self.signing_required and not notice.signed:
            self._warnings.log(logging.WARNING, "unsigned notice", now, "%s refused: unsigned",
                               who)
            return NoticeOutcome(self._ack(notice, address, REJECTED, "rejected"))
        target = notice.attacked_system
        content = content_code(target, notice.state)
        seen = self._memory(notice.sysid, notice.compid)
        if seen is not None and seen.get(notice.seq) == content:
            return NoticeOutcome(self._ack(notice, address, DUPLICATE, "duplicate"))
        if not nodes.known(target):
            self._warnings.log(logging.WARNING, "unknown notice", now,
                               "%s names sysid %d, never heard: ignored", who, target)
            return NoticeOutcome(self._ack(notice, address, UNKNOWN_SYSTEM, "unknown"))
        self._memory(notice.sysid, notice.compid, create=True).add(notice.seq, content)
        newest = self._newest_usec.get(target)
        if newest is not None and notice.time_usec < newest:
            self._warnings.log(logging.INFO, ("superseded notice", target), now,
                               "%s about sysid %d not applied: its time_usec %d is older than "
                               "that of the newest notice applied about it (%d); answered "
                               "DUPLICATE", who, target, notice.time_usec, newest)
            return NoticeOutcome(self._ack(notice, address, DUPLICATE, "superseded"), True)
        self._newest_usec[target] = notice.time_usec
        attacked = None
        if notice.state == STATE_ATTACKED:
            if nodes.mark_attacked(target):
                attacked = target
                logger.info("uav %d destroyed (%s)", target, who)
        elif nodes.mark_restored(target):
            logger.info("uav %d restored (%s); links return on the next check", target, who)
        return NoticeOutcome(self._ack(notice, address, ACCEPTED, "accepted"), True, attacked)

    def refused(self, event: Refused, address: Hashable, now: float) -> list[Outgoing]:
        """A notice the codec refused: answered by its reason.

        A refused packet teaches nothing (not even its sender's address). ``impossible`` (a
        value out of range): UNKNOWN_SYSTEM for an attacked_system outside 1..254, REJECTED
        otherwise (``notices_impossible``). ``replayed`` (good signature, old timestamp):
        DUPLICATE when it matches a remembered notice (a copy the network made), no answer
        otherwise (see the module docstring; ``notices_replayed``). ``signature_ahead`` (a
        sender clock further ahead than its saved lead): no answer, so that the sender retries
        once the lead is saved. Unsigned or forged: REJECTED.
        """
        if event.reason == "impossible":
            return self._impossible(event, address, now)
        if event.reason == "replayed":
            if self._matches(event):
                return self._ack(event, address, DUPLICATE, "duplicate")
            self.counters["notices_replayed"] += 1
            self._warnings.log(logging.WARNING, "replayed notice", now,
                               "ROUTE_ATTACK_NOTICE (61501) seq %s from sysid %d about sysid %s "
                               "dropped unanswered: its signature timestamp is not newer than "
                               "its stream's (a replay, a reordered datagram or a sender clock "
                               "over a minute behind)", event.seq, event.sysid,
                               event.attacked_system)
            return []
        if event.reason == "signature_ahead":
            self._warnings.log(logging.WARNING, "notice ahead", now,
                               "ROUTE_ATTACK_NOTICE (61501) seq %s from sysid %d unanswered "
                               "until its stream's clock lead is saved (its clock runs ahead "
                               "of ours); its retry is taken", event.seq, event.sysid)
            return []
        self._warnings.log(logging.WARNING, ("refused notice", event.reason), now,
                           "ROUTE_ATTACK_NOTICE (61501) seq %s from sysid %d about sysid %s "
                           "refused: %s", event.seq, event.sysid, event.attacked_system,
                           event.reason)
        return self._ack(event, address, REJECTED, "rejected")

    def _matches(self, event: Refused) -> bool:
        """True when a refused notice is a copy of a remembered one."""
        if event.seq is None or event.attacked_system is None:
            return False
        seen = self._seen.get((event.sysid, event.compid))
        if seen is not None:
            code = seen.get(event.seq)
            if code is not None and code >> 1 == event.attacked_system and \
                    (event.state is None or code & 1 == event.state):
                return True
        legacy = self._legacy.get(event.sysid)
        return legacy is not None and event.seq in legacy

    def _impossible(self, event: Refused, address: Hashable, now: float) -> list[Outgoing]:
        target = event.attacked_system
        unknown = target is not None and not 1 <= target <= MAX_UAV_SYSID
        self.counters["notices_impossible"] += 1
        self._warnings.log(logging.WARNING, "impossible notice", now,
                           "ROUTE_ATTACK_NOTICE (61501) seq %s from sysid %d about sysid %s "
                           "state %s refused: impossible value; answered %s", event.seq,
                           event.sysid, target, event.state,
                           "UNKNOWN_SYSTEM" if unknown else "REJECTED")
        if unknown:
            return self._ack(event, address, UNKNOWN_SYSTEM, "unknown")
        return self._ack(event, address, REJECTED, "rejected")

    # --- persistence -----------------------------------------------------------------------

    def snapshot(self) -> dict:
        """The newest :data:`NOTICE_PERSIST` notices of each sender and the newest time_usec
        applied per UAV.

        ``{"senders": {"SYSID:COMPID": [[seq, attacked_system, state], ...]},
        "newest_usec": {"SYSID": time_usec}}``, plus ``{"SYSID": [seq, ...]}`` entries kept
        from a state saved before notices had an identity.
        """
        state: dict = {str(s): list(seen)[-NOTICE_PERSIST:] for s, seen in self._legacy.items()}
        state["senders"] = {f"{s}:{c}": [[q, code >> 1, code & 1] for q, code in
                                         list(seen.items())[-NOTICE_PERSIST:]]
                            for (s, c), seen in self._seen.items()}
        state["newest_usec"] = {str(t): usec for t, usec in self._newest_usec.items()}
        return state

    @staticmethod
    def parse(state) -> ParsedNotices:
        """Check a :meth:`snapshot` (the current form or the old ``{"SYSID": [seq, ...]}``);
        raises ValueError (changing nothing) when malformed."""
        memory: dict[Sender, list[tuple[int, int, int]]] = {}
        legacy: dict[int, list[int]] = {}
        newest: dict[int, int] = {}
        try:
            for key, value in state.items():
                if key == "senders":
                    for sender, entries in value.items():
                        sysid, compid = (int(v) for v in sender.split(":"))
                        memory[(sysid, compid)] = [(int(q), int(a), int(s)) for q, a, s in entries]
                elif key == "newest_usec":
                    newest = {int(t): int(usec) for t, usec in value.items()}
                else:
                    legacy[int(key)] = [int(seq) for seq in value]
        except (TypeError, ValueError, AttributeError) as exc:
            raise ValueError(f"router state: {exc!r}") from None
        if any(not 0 <= sender <= 255 or not all(0 <= q <= 0xFFFF for q in seqs)
               for sender, seqs in legacy.items()):
            raise ValueError("router state: a notice sender or a seq is out of range")
        if any(not (0 <= s <= 255 and 0 <= c <= 255) or
               not all(0 <= q <= 0xFFFF and 1 <= a <= MAX_UAV_SYSID and st in (0, 1)
                       for q, a, st in entries) for (s, c), entries in memory.items()):
            raise ValueError("router state: a notice sender, seq, system or state is out of range")
        if any(not 1 <= t <= MAX_UAV_SYSID or not 0 <= usec <= UINT64_MAX
               for t, usec in newest.items()):
            raise ValueError("router state: a notice time is out of range")
        return ParsedNotices(memory, legacy, newest)

    def restore(self, parsed: ParsedNotices) -> None:
        """Remember the notices of a parsed snapshot (on top of those remembered).

        Entries of an old-format state carry no compid and no content: they can only prove
        a signed ``replayed`` copy to be a copy (answered DUPLICATE); a fresh notice under
        such a seq is applied as new (the attacked set was saved with them, so applying a
        copy again changes nothing).
        """
        for (sysid, compid), entries in parsed.memory.items():
            seen = self._memory(sysid, compid, create=True)
            for seq, target, state in entries[-NOTICE_MEMORY:]:
                seen.add(seq, content_code(target, state))
        for sysid, seqs in parsed.legacy.items():
            seen = self._legacy.setdefault(sysid, SeqMemory(NOTICE_PERSIST))
            for seq in seqs[-NOTICE_PERSIST:]:
                seen.add(seq)
        for target, usec in parsed.newest_usec.items():
            self._newest_usec[target] = max(usec, self._newest_usec.get(target, 0))
