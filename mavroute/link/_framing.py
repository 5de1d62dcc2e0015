"""MAVLink framing: find the frames of a datagram, check their CRC, resynchronise, join fragments.

Private to :mod:`mavroute.link`; :class:`~mavroute.link.codec.Codec` is the public face.

A frame starts with ``0xFE`` (MAVLink 1: 6-byte header) or ``0xFD`` (MAVLink 2: 10-byte
header, incompat flags, an optional 13-byte signature); :mod:`mavroute.link.wire` holds that
layout and a frame's length from its header. Its CRC (the "X.25" CRC,
CRC-16/MCRF4XX) covers the header after the start byte and the payload, followed by the
message's CRC extra byte. Only a frame whose CRC checks is handed on. pymavlink's own
``parse_buffer`` is not used: after a frame with a corrupt length byte it skips the claimed
length and so loses the packet behind it. Here a corrupt frame is resynchronised at the next
start byte, so every intact packet of a datagram is found.

Linear time
-----------
Every lookup runs forward only, so a datagram costs time linear in its length whatever it
holds:

* the next start byte is searched from the last hit (:class:`_Starts`), never from scratch
  for each candidate;
* the two look-aheads of the resync ("is there a good frame inside this one?", "where is the
  next valid frame?") remember their last answer (:class:`_Lookahead`), so each candidate
  start is tested once per look-ahead, not once per enclosing frame; the first one only
  visits headers of known messages, found by a regular expression (:class:`CrcTable`).

Each candidate start costs one header read and at most one CRC per pass (main loop and two
look-aheads), over at most one frame (280 bytes).

Cheap rejections
----------------
A MAVLink 1 frame of a known message whose length that message cannot have (MAVLink 1 never
trims a payload: a sender writes the base fields or all of them) is refused from its header,
before any CRC (``bad_length``). And once a run of failures is counted, a short inner loop
passes over the candidates that fail too, without the main loop's bookkeeping: a dense run
of fake headers costs little more than its CRCs.
"""

from __future__ import annotations

import binascii
import re
from collections import OrderedDict
from typing import Callable, Iterable, NamedTuple, Optional

from .wire import (HEADER_LEN_V1, HEADER_LEN_V2, IFLAG_SIGNED, MAX_FRAME_LEN, SIGNATURE_LEN, STX_V1,
                   STX_V2, frame_length)

#: ``drop(reason, detail, sysid=None)``: count one dropped frame (see ``codec.DROP_REASONS``).
DropCounter = Callable[..., None]


def _crc16_stdlib(data: bytes, crc: int) -> int:
    """CRC-16/MCRF4XX of ``data`` from register value ``crc``, with the stdlib (C code too)."""
    crc = binascii.crc_hqx(data.translate(_BIT_REVERSED), (_BIT_REVERSED[crc & 0xFF] << 8) | _BIT_REVERSED[crc >> 8])
    return (_BIT_REVERSED[crc & 0xFF] << 8) | _BIT_REVERSED[crc >> 8]


_BIT_REVERSED = bytes(int(f"{i:08b}"[::-1], 2) for i in range(256))


def _x25crc_stdlib(data: bytes) -> int:
    """CRC-16/MCRF4XX from the stdlib: the reflected CCITT CRC, init 0xFFFF, no final xor.

    Examples
    --------
    >>> hex(_x25crc_stdlib(b"123456789"))  # the catalogue's check value
    '0x6f91'
    """
    return _crc16_stdlib(data, 0xFFFF)


try:  # fastcrc's C implementation, a pymavlink dependency
    from fastcrc.crc16 import mcrf4xx as crc16
except ImportError:  # pragma: no cover
    crc16 = _crc16_stdlib
#: ``crc16(data, register)``: CRC-16/MCRF4XX, the "X.25" CRC of MAVLink, from a register value.
#: Every checksum of this module is computed by it (tests wrap it to count the work).


def x25crc(data: bytes) -> int:
    """The MAVLink checksum of ``data`` (CRC-16/MCRF4XX from 0xFFFF)."""
    return crc16(data, 0xFFFF)



class Frame(NamedTuple):
    """One frame whose CRC checked, as its header tells it."""

    msgid: int
    sysid: int
    compid: int
    payload: bytes  #: as on the wire: MAVLink 2 trims trailing zero bytes
    signed: Optional[bytes]  #: the whole frame when it carries a signature (unchecked here), else None


_frame = tuple.__new__  # Frame(...) without NamedTuple's Python-level __new__


def frame_msgid(data: bytes, i: int) -> int:
    """Message id of the frame (with a complete header) at ``data[i]``."""
    if data[i] == STX_V2:
        return data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16)
    return data[i + 5]


def crc_ok(data: bytes, i: int, crc_extra: bytes) -> bool:
    """True when the complete frame at ``data[i]`` carries the right checksum for the message's
    CRC extra (one byte)."""
    crc_end = i + (HEADER_LEN_V2 if data[i] == STX_V2 else HEADER_LEN_V1) + data[i + 1]
    return data[crc_end] | (data[crc_end + 1] << 8) == crc16(data[i + 1 : crc_end] + crc_extra, 0xFFFF)


class _Starts:
    """The next start byte at or after a position, for positions that never decrease.

    Each start byte's next hit is cached, so every byte of the datagram is searched at most
    once per start byte (a missing ``0xFD`` is not searched for again from every ``0xFE``).
    """

    __slots__ = ("data", "n", "v1", "v2")

    def __init__(self, data: bytes) -> None:
        self.data = data
        self.n = len(data)
        self.v1 = self.v2 = -1

    def next(self, start: int) -> int:
        """Index of the first ``0xFE`` or ``0xFD`` at or after ``start``, or ``len(data)``."""
        v1, v2 = self.v1, self.v2
        if v1 < start:
            v1 = self.data.find(b"\xfe", start)
            self.v1 = v1 = v1 if v1 >= 0 else self.n
        if v2 < start:
            v2 = self.data.find(b"\xfd", start)
            self.v2 = v2 = v2 if v2 >= 0 else self.n
        return v1 if v1 < v2 else v2


class _Lookahead:
    """The first candidate start at or after ``x`` that passes a test, for ``x`` that never
    decreases.

    The answer for ``x`` is also the answer for every position up to it, so it is kept: each
    candidate start is tested at most once over the whole datagram.

    Parameters
    ----------
    next_candidate : callable
        ``next_candidate(x)``: the first candidate start at or after ``x``, or ``n``; called
        with positions that never decrease.
    test : callable
        ``test(j)``: True when the frame at candidate ``j`` is the one looked for.
    n : int
        The datagram's length.
    """

    __slots__ = ("next_candidate", "test", "n", "low", "hit")

    def __init__(self, next_candidate: Callable[[int], int], test: Callable[[int], bool], n: int) -> None:
        self.next_candidate = next_candidate
        self.test = test
        self.n = n
        self.low = 0
        self.hit = -1

    def first(self, x: int) -> int:
        """Index of the first candidate at or after ``x`` that passes the test, or ``n``."""
        if self.low <= x <= self.hit:
            return self.hit
        next_candidate, test, n = self.next_candidate, self.test, self.n
        j = next_candidate(x)
        while j < n and not test(j):
            j = next_candidate(j + 1)
        self.low, self.hit = x, j
        return j


V1_UNKNOWN = 0  #: a MAVLink 1 header of a message the dialect does not define
V1_PLAUSIBLE = 1  #: a MAVLink 1 header of a known message, with a length it can have
V1_BAD_LENGTH = 2  #: a MAVLink 1 header of a known message, with a length it cannot have


class CrcTable(dict):
    """msgid -> CRC extra (as one byte) of every message of a dialect, a regular expression
    that finds the headers of those messages, and what a MAVLink 1 header's length and msgid
    say.

    Parameters
    ----------
    crc_extras : dict
        msgid -> CRC extra (an int 0..255).
    v1_lengths : dict, optional
        msgid -> (least, most) payload bytes of a MAVLink 1 frame of that message (MAVLink 1
        never trims a payload). A v1 frame of a known message with another length is
        ``bad_length``, dropped before its CRC is computed. Without it, any length passes.

    Attributes
    ----------
    v1_kind : bytes
        ``v1_kind[length << 8 | msgid]``: :data:`V1_UNKNOWN`, :data:`V1_PLAUSIBLE` or
        :data:`V1_BAD_LENGTH`, one index per MAVLink 1 header.
    """

    def __init__(self, crc_extras: dict, v1_lengths: Optional[dict] = None) -> None:
        super().__init__((msgid, bytes((extra,))) for msgid, extra in crc_extras.items())
        v1 = b"".join(re.escape(bytes((msgid,))) for msgid in sorted(self) if msgid < 256)
        v2 = b"|".join(re.escape(msgid.to_bytes(3, "little")) for msgid in sorted(self))
        # A MAVLink 1 header of a known message, or a MAVLink 2 one with valid incompat flags.
        self.known_header = re.compile(
            b"\xfe.{4}[" + v1 + b"]|\xfd.[\x00\x01].{4}(?:" + v2 + b")", re.DOTALL)
        kind = bytearray(1 << 16)
        for msgid in self:
            if msgid < 256:
                low, high = (v1_lengths or {}).get(msgid, (0, 255))
                for length in range(256):
                    kind[length << 8 | msgid] = V1_PLAUSIBLE if low <= length <= high else V1_BAD_LENGTH
        self.v1_kind = bytes(kind)


def _known_inside(data: bytes, table: CrcTable) -> _Lookahead:
    """Look-ahead for the next complete frame of a known message with a good CRC."""
    n = len(data)
    search = table.known_header.search

    def next_candidate(x: int) -> int:
        match = search(data, x)
        return match.start() if match else n

    def test(j: int) -> bool:
        flen = frame_length(data, j)
        return (0 < flen and j + flen <= n and plausible_length(data, j, table)
                and crc_ok(data, j, table[frame_msgid(data, j)]))

    return _Lookahead(next_candidate, test, n)


def _next_valid(data: bytes, table: CrcTable) -> _Lookahead:
    """Look-ahead for the next frame :func:`valid_frame_at` accepts."""
    return _Lookahead(_Starts(data).next, lambda j: valid_frame_at(data, j, table), len(data))


def plausible_length(data: bytes, j: int, table: CrcTable) -> bool:
    """False for a MAVLink 1 frame (complete header at ``data[j]``) of a known message whose
    length that message cannot have; True otherwise (MAVLink 2 trims payloads, and a newer
    dialect may extend them, so any MAVLink 2 length passes)."""
    return data[j] != STX_V1 or table.v1_kind[data[j + 1] << 8 | data[j + 5]] != V1_BAD_LENGTH


def valid_frame_at(data: bytes, j: int, crc_extras: CrcTable) -> bool:
    """A complete frame with a good CRC (and a length its message can have), or a plausible
    unknown one (its end is the end of the data or another start byte), starts at ``j``."""
    flen = frame_length(data, j)
    if flen <= 0 or j + flen > len(data):
        return False
    crc_extra = crc_extras.get(frame_msgid(data, j))
    if crc_extra is None:
        end = j + flen
        return end == len(data) or data[end] in (STX_V1, STX_V2)
    return plausible_length(data, j, crc_extras) and crc_ok(data, j, crc_extra)


def parse(data: bytes, crc_extras: CrcTable, drop: DropCounter, frames: list) -> bytes:
    """Append every CRC-valid :class:`Frame` of ``data`` to ``frames``; return a trailing fragment.

    Counting: the bytes between two good frames that fail to parse count as one drop, under
    the reason of the first failure (a corrupt packet often shows fake frame headers inside
    it). ``inside_until`` ends the claimed extent of the last frame with a bad CRC: a header
    found before it is not trusted for an unchecked (unknown message) length.

    Parameters
    ----------
    data : bytes
        One datagram (with a peer's pending fragment already joined in front).
    crc_extras : CrcTable
        The CRC extras of every message the dialect defines.
    drop : callable
        ``drop(reason, detail, sysid=None)`` counts a dropped frame.
    frames : list
        Receives the good frames, in order.

    Returns
    -------
    bytes
        A frame cut off by the end of ``data`` (to join with the peer's next datagram), or
        ``b""``.

    Examples
    --------
    >>> frames = []
    >>> heartbeat = bytes.fromhex("fd090000000301000000040000000203000303877b")
    >>> parse(b"junk" + heartbeat + heartbeat[:5], CrcTable({0: 50}), print, frames)
    not_mavlink 4 bytes
    b'\\xfd\\t\\x00\\x00\\x00'
    >>> [(f.msgid, f.sysid, f.compid, len(f.payload), f.signed) for f in frames]
    [(0, 3, 1, 9, None)]
    """
    n = len(data)
    i = 0
    # The common datagram first: whole, unsigned or signed MAVLink 2 frames of known messages
    # with good CRCs, back to back (wire.frame_length inlined: this loop is the valid data's). The first frame that is anything else goes to the loop
    # below, which starts from it as if it had found the frames before it itself.
    crc_extra_of = crc_extras.get
    crc = crc16
    append = frames.append
    while n - i >= 12 and data[i] == STX_V2:
        iflags = data[i + 2]
        crc_end = i + HEADER_LEN_V2 + data[i + 1]
        end = crc_end + 2 + (SIGNATURE_LEN if iflags else 0)
        if iflags & ~IFLAG_SIGNED or end > n:
            break
        msgid = data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16)
        crc_extra = crc_extra_of(msgid)
        if crc_extra is None or (data[crc_end] | (data[crc_end + 1] << 8)
                                 != crc(crc_extra, crc(data[i + 1 : crc_end], 0xFFFF))):
            break
        append(_frame(Frame, (msgid, data[i + 5], data[i + 6], data[i + 10 : crc_end],
                              data[i:end] if iflags else None)))
        i = end
    if i == n:
        return b""
    return _parse_from(data, i, crc_extras, drop, frames)


_V2_START = re.compile(rb"\xfd[\x00-\xff][\x00\x01]")
"""A MAVLink 2 start byte followed by valid incompat flags."""


class _Scan:
    """The state of one :func:`_parse_from` pass over a datagram, shared by its steps.

    ``failing``: in a run of failures already counted (the next failures of the run cost no
    count). ``inside_until``: the end of the claimed extent of the last frame that failed; a
    header before it is not trusted for an unchecked length. ``next_v1``, ``next_v2`` and
    ``next_v2_valid``: the next ``0xFE``, ``0xFD`` and ``0xFD`` with valid incompat flags at
    or after the last search, searched forward only, so every byte is read at most once per
    start byte. The two look-aheads are made on their first need: valid data needs neither.
    ``tail``: the fragment cut by the end of the datagram, to keep.
    """

    __slots__ = ("data", "n", "table", "drop", "frames", "failing", "inside_until", "next_v1",
                 "next_v2", "next_v2_valid", "known_inside", "next_valid", "tail")

    def __init__(self, data: bytes, table: CrcTable, drop: DropCounter, frames: list) -> None:
        self.data, self.n, self.table, self.drop, self.frames = data, len(data), table, drop, frames
        self.failing = False
        self.inside_until = 0
        self.next_v1 = self.next_v2 = self.next_v2_valid = -1
        self.known_inside: Optional[_Lookahead] = None
        self.next_valid: Optional[_Lookahead] = None
        self.tail = b""

    def fail(self, reason: str, detail: str, sysid: Optional[int] = None) -> None:
        """Count a failure, unless the run of failures it belongs to is counted already."""
        if not self.failing:
            if sysid is None:
                self.drop(reason, detail)
            else:
                self.drop(reason, detail, sysid)
            self.failing = True

    def failed_until(self, end: int) -> None:
        """A frame claiming the bytes up to ``end`` failed its checks."""
        if end > self.inside_until:
            self.inside_until = end


def _parse_from(data: bytes, i: int, crc_extras: CrcTable, drop: DropCounter, frames: list) -> bytes:
    """:func:`parse` from ``data[i]`` on, any input (``i`` starts a frame or ``i == 0``).

    Each step decides the candidate at ``i`` by its first byte (:func:`_at_v2`,
    :func:`_at_v1`, :func:`_at_other`) and gives the next one. After a failure the pass is in
    a run of failures that is already counted, so the candidates that fail in turn cost no
    count: :func:`_skip_failures` passes over them and hands the first other candidate back
    to this loop, which decides it as for any.
    """
    scan = _Scan(data, crc_extras, drop, frames)
    n = scan.n
    while i < n:
        stx = data[i]
        if stx == STX_V2:
            i = _at_v2(scan, i)
        elif stx == STX_V1:
            i = _at_v1(scan, i)
        else:
            i = _at_other(scan, i)
    return scan.tail


def _at_v2(scan: _Scan, i: int) -> int:
    """Decide the MAVLink 2 candidate at ``data[i]``; the next candidate."""
    data = scan.data
    flen = frame_length(data, i)
    if flen < 0:
        scan.fail("not_mavlink", "invalid incompat flags")
        return _skip_failures(scan, i)
    end = i + flen
    if flen == 0 or end > scan.n:
        return _cut(scan, i)
    iflags = data[i + 2]
    crc_end = i + HEADER_LEN_V2 + data[i + 1]
    msgid = data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16)
    crc_extra = scan.table.get(msgid)
    if crc_extra is None:
        return _unknown(scan, i, end, msgid)
    if data[crc_end] | (data[crc_end + 1] << 8) == crc16(crc_extra, crc16(data[i + 1 : crc_end], 0xFFFF)):
        scan.failing = False
        scan.frames.append(_frame(Frame, (msgid, data[i + 5], data[i + 6], data[i + 10 : crc_end],
                                          data[i:end] if iflags else None)))
        return end
    scan.fail("bad_crc", f"msgid {msgid}", data[i + 5])
    scan.failed_until(end)
    return _skip_failures(scan, i)


def _at_v1(scan: _Scan, i: int) -> int:
    """Decide the MAVLink 1 candidate at ``data[i]``; the next candidate. A known message
    with a length it cannot have fails from its header, without a CRC."""
    data = scan.data
    flen = frame_length(data, i)
    end = i + flen
    if flen == 0 or end > scan.n:
        return _cut(scan, i)
    msgid = data[i + 5]
    kind = scan.table.v1_kind[data[i + 1] << 8 | msgid]
    if kind == V1_UNKNOWN:
        return _unknown(scan, i, end, msgid)
    crc_end = end - 2
    if kind == V1_PLAUSIBLE and (data[crc_end] | (data[crc_end + 1] << 8)
                                 == crc16(scan.table[msgid], crc16(data[i + 1 : crc_end], 0xFFFF))):
        scan.failing = False
        scan.frames.append(_frame(Frame, (msgid, data[i + 3], data[i + 4], data[i + 6 : crc_end], None)))
        return end
    scan.fail("bad_length" if kind == V1_BAD_LENGTH else "bad_crc", f"msgid {msgid}", data[i + 3])
    scan.failed_until(end)
    return _skip_failures(scan, i)


def _at_other(scan: _Scan, i: int) -> int:
    """``data[i]`` is no start byte: count the bytes up to the next one; that one."""
    data, n, j = scan.data, scan.n, i + 1
    if scan.next_v1 < j:
        found = data.find(b"\xfe", j)
        scan.next_v1 = found if found >= 0 else n
    if scan.next_v2 < j:
        found = data.find(b"\xfd", j)
        scan.next_v2 = found if found >= 0 else n
    j = min(scan.next_v1, scan.next_v2)
    scan.fail("not_mavlink", f"{j - i} bytes")
    return j


def _cut(scan: _Scan, i: int) -> int:
    """The frame at ``data[i]`` is cut (its header or its end lies past the data): the next
    valid frame, or at the tail keep the fragment unless it lies in a failed frame."""
    if scan.next_valid is None:
        scan.next_valid = _next_valid(scan.data, scan.table)
    j = scan.next_valid.first(i + 1)
    if j >= scan.n:
        scan.tail = scan.data[i:] if i >= scan.inside_until else b""
        return scan.n
    scan.fail("truncated", "frame cut by the next one")
    return j


def _unknown(scan: _Scan, i: int, end: int, msgid: int) -> int:
    """A whole frame of a message the dialect does not define, at ``data[i:end]``.

    Its CRC cannot be checked, so its length is trusted only outside a failed frame, at a
    frame boundary, and when no frame we can check starts inside it (else it is a fake
    header in garbage or in a payload): then it is one ``unknown_message``.
    """
    if scan.known_inside is None:
        scan.known_inside = _known_inside(scan.data, scan.table)
    inner = scan.known_inside.first(i + 1)
    if inner >= end:
        inner = -1
    if (i >= scan.inside_until and inner < 0
            and (end == scan.n or scan.data[end] in (STX_V1, STX_V2))):
        scan.failing = False
        scan.drop("unknown_message", f"msgid {msgid}")
        return end
    scan.fail("not_mavlink", f"unknown msgid {msgid} without a frame boundary")
    return inner if inner >= 0 else _skip_failures(scan, i)


def _skip_failures(scan: _Scan, i: int) -> int:
    """After the counted failure at ``data[i]``: pass over the candidates after it that fail
    too (a header with invalid incompat flags, a MAVLink 1 length its message cannot have, a
    bad CRC, an unknown message not at a frame boundary); the first other candidate.

    It takes only candidates whose longest frame fits in the data, so it never meets a cut
    header or frame; near the end the main loop takes every start byte. The state it moves
    is held in locals while it runs, and wire.frame_length is inlined: this is the loop a
    dense run of fake headers costs.
    """
    data, n, table = scan.data, scan.n, scan.table
    find, search_v2, crc_extra_of, v1_kind = data.find, _V2_START.search, table.get, table.v1_kind
    next_v1, next_v2_valid, inside_until = scan.next_v1, scan.next_v2_valid, scan.inside_until
    whole = n - MAX_FRAME_LEN  # a candidate before this holds any frame it claims
    crc = crc16
    j = i + 1
    while True:
        if next_v1 < j:
            next_v1 = find(b"\xfe", j)
            if next_v1 < 0:
                next_v1 = n
        if next_v2_valid < j:
            match = search_v2(data, j)
            next_v2_valid = match.start() if match else n
        i = next_v1 if next_v1 < next_v2_valid else next_v2_valid
        if i >= whole:
            i = whole if whole > j else j
            break
        j = i + 1
        length = data[j]
        if data[i] == STX_V1:
            msgid = data[i + 5]
            kind = v1_kind[length << 8 | msgid]
            end = i + HEADER_LEN_V1 + 2 + length
            if kind == V1_BAD_LENGTH:
                if end > inside_until:
                    inside_until = end
                continue
            if kind == V1_UNKNOWN:
                if data[end] in (STX_V1, STX_V2):
                    break  # at a frame boundary: the main loop decides
                inside = scan.known_inside
                if inside is None:
                    inside = scan.known_inside = _known_inside(data, table)
                if (inside.hit if inside.low <= j <= inside.hit else inside.first(j)) < end:
                    break  # a frame inside: the main loop goes there
                continue
            crc_end = end - 2
            crc_extra = crc_extra_of(msgid)
        else:
            iflags = data[i + 2]
            crc_extra = crc_extra_of(data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16))
            if crc_extra is None:
                break  # an unknown MAVLink 2 message: the main loop decides
            crc_end = i + HEADER_LEN_V2 + length
            end = crc_end + 2 + (SIGNATURE_LEN if iflags else 0)
        if data[crc_end] | (data[crc_end + 1] << 8) == crc(crc_extra, crc(data[j:crc_end], 0xFFFF)):
            break  # a good frame
        if end > inside_until:
            inside_until = end
    scan.next_v1, scan.next_v2_valid, scan.inside_until = next_v1, next_v2_valid, inside_until
    return i


class _Peer:
    """Reassembly state for one peer address: the fragment of a frame cut at datagram end."""

    __slots__ = ("pending",)

    def __init__(self) -> None:
        self.pending = b""


class Framer:
    """Frames from datagrams, with a cut frame joined across one peer's datagrams.

    A frame cut off at the end of a datagram is kept per peer address. If the peer's next
    datagram continues it, the two are joined; if that datagram starts with a complete frame
    instead, the fragment is counted ``truncated``. At most ``max_peers`` peers are tracked;
    the least recently heard one is evicted (its fragment counted ``truncated``).

    Parameters
    ----------
    crc_extras : dict
        msgid -> CRC extra (an int) of every message of the dialect.
    max_peers : int
        Most peer addresses whose fragment is kept.
    drop : callable
        ``drop(reason, detail, sysid=None)`` counts a dropped frame.
    v1_lengths : dict, optional
        msgid -> (least, most) payload bytes of a MAVLink 1 frame (see :class:`CrcTable`).
    """

    def __init__(self, crc_extras: dict, max_peers: int, drop: DropCounter,
                 v1_lengths: Optional[dict] = None) -> None:
        self.crc_extras = CrcTable(crc_extras, v1_lengths)
        self.max_peers = max_peers
        self._drop = drop
        self._peers: OrderedDict[object, _Peer] = OrderedDict()

    @property
    def peer_count(self) -> int:
        """Number of peer addresses currently tracked."""
        return len(self._peers)

    def frames(self, datagram: bytes, peer: object) -> list[Frame]:
        """The good frames of one datagram from ``peer`` (its pending fragment joined in front).

        Raises
        ------
        TypeError
            For an unhashable ``peer`` (the caller counts it).
        """
        data = bytes(datagram)
        peers = self._peers
        state = peers.get(peer)
        if state is None:
            state = self._add_peer(peer)
        else:
            peers.move_to_end(peer)
        if state.pending:
            data = self._join_fragment(state, data)
        frames: list[Frame] = []
        state.pending = parse(data, self.crc_extras, self._drop, frames)
        return frames

    def flush(self, peer: object = None) -> None:
        """Count the fragments still waiting for a continuation as ``truncated`` (one peer's,
        or every peer's when ``peer`` is None)."""
        states: Iterable[_Peer] = self._peers.values() if peer is None else [self._peers.get(peer, _Peer())]
        for state in states:
            if state.pending:
                self._drop("truncated", "fragment flushed")
                state.pending = b""

    def _add_peer(self, peer: object) -> _Peer:
        """Start tracking a new peer; evict the least recently heard beyond ``max_peers``."""
        peers = self._peers
        state = peers[peer] = _Peer()
        while len(peers) > self.max_peers:
            _, evicted = peers.popitem(last=False)
            if evicted.pending:
                self._drop("truncated", "fragment of an evicted peer")
        return state

    def _join_fragment(self, state: _Peer, data: bytes) -> bytes:
        """Join the peer's pending fragment to ``data`` unless ``data`` starts a new frame."""
        fragment, state.pending = state.pending, b""
        if data and data[0] in (STX_V1, STX_V2) and valid_frame_at(data, 0, self.crc_extras):
            self._drop("truncated", "fragment not continued")
            return data
        return fragment + data
