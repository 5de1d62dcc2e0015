"""Telemetry logs (.tlog): the format MAVProxy, QGroundControl and pymavlink write.

A tlog is a sequence of records, each an 8-byte big-endian UNIX timestamp in microseconds
followed by one raw MAVLink packet (MAVLink 1 ``0xFE`` or MAVLink 2 ``0xFD`` framing, its
length taken from the header, including a MAVLink 2 signature). There is no file header.

Real logs are not always clean: a writer killed mid-record leaves a truncated last record,
and some logs carry torn writes (a few stray bytes between records, or a record cut short
by the next one). :func:`read_tlog` counts a truncated last record instead of failing, and
resynchronises the way pymavlink does: the next timestamp within three days of the
previous one that is followed by a frame, and by another record or the end of the file.

A log's clock may also jump (a vehicle that logged 1970 until its GPS gave it the date):
a record further than three days from the previous one is still read when the records
after it keep to three days of *it*, in either direction (one such record right where the
previous one ends, two after stray bytes). A file whose first record is damaged (cut at
the start, or garbage before it) is read from its first whole record, found within
:data:`MAX_LEADING_GARBAGE_BYTES`; a file with no whole record there raises
:class:`TlogFormatError`.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from os import PathLike
from pathlib import Path
from typing import BinaryIO, Iterator, Mapping, Optional, Union

from ._framing import x25crc
from .wire import MAX_FRAME_LEN, STX_V1, STX_V2, frame_length

__all__ = ["TlogFormatError", "TlogRecord", "TlogReader", "TlogWriter", "LogTimeline",
           "read_tlog"]

_TIMESTAMP = struct.Struct(">Q")
TIMESTAMP_LEN = _TIMESTAMP.size
#: Timestamps of neighbouring records differ by at most this (pymavlink's rule, 3 days).
MAX_TIMESTAMP_JUMP_US = 3 * 24 * 3600 * 1_000_000
#: A first timestamp must be below 2**56 us (year 4253): text files fail this at once.
MAX_TIMESTAMP_US = 1 << 56
#: The first whole record of a damaged file is looked for this far in (then: not a tlog).
MAX_LEADING_GARBAGE_BYTES = 1 << 16
_CHUNK_BYTES = 1 << 20


#: The longest step forward that a :class:`LogTimeline` follows; a longer one, or a step back
#: by more than this, is a clock jump.
MAX_LOG_STEP_S = 60.0


class TlogFormatError(ValueError):
    """The file is not a tlog (its first record is not a timestamp and a MAVLink packet)."""


@dataclass(frozen=True, slots=True)
class TlogRecord:
    """One tlog record: when it was logged (UNIX us) and the raw MAVLink packet."""

    time_usec: int
    packet: bytes


class TlogWriter:
    """Append records to a tlog; flushed after each record so a crash loses at most one.

    Parameters
    ----------
    path : str or path-like
        The file to write.
    append : bool
        Append to an existing log instead of truncating it.
    autoflush : bool
        Flush after every record (default). Turn off for bulk writes; close() flushes.

    Examples
    --------
    >>> import tempfile, os
    >>> path = os.path.join(tempfile.mkdtemp(), "demo.tlog")
    >>> with TlogWriter(path) as log:
    ...     log.write(bytes.fromhex("fd01000000010100000003a1b2"), time_usec=1_700_000_000_000_000)
    >>> [r.time_usec for r in read_tlog(path)]
    [1700000000000000]
    """

    def __init__(self, path: Union[str, PathLike], append: bool = False, autoflush: bool = True) -> None:
        self.path = Path(path)
        self.autoflush = autoflush
        self.records = 0
        self._file: Optional[BinaryIO] = open(self.path, "ab" if append else "wb")

    def write(self, packet: bytes, time_usec: int) -> None:
        """Write one record.

        Parameters
        ----------
        packet : bytes
            Exactly one MAVLink 1 or 2 packet.
        time_usec : int
            UNIX time in microseconds, 0 <= time_usec < 2**64.

        Raises
        ------
        ValueError
            If ``packet`` is not exactly one MAVLink packet by its header, or the time is
            out of range. Nothing is written then.
        """
        if self._file is None:
            raise ValueError(f"tlog {self.path} is closed")
        expected = frame_length(packet)
        if expected <= 0 or expected != len(packet):
            raise ValueError(
                f"tlog {self.path}: not one MAVLink packet ({len(packet)} bytes, header says "
                f"{expected if expected > 0 else 'no packet'})"
            )
        if not 0 <= time_usec < 1 << 64:
            raise ValueError(f"tlog {self.path}: time_usec {time_usec} out of range")
        self._file.write(_TIMESTAMP.pack(time_usec) + bytes(packet))
        self.records += 1
        if self.autoflush:
            self._file.flush()

    def flush(self) -> None:
        """Flush buffered records to the operating system."""
        if self._file is not None:
            self._file.flush()

    def close(self) -> None:
        """Flush and close; closing twice is harmless."""
        if self._file is not None:
            self._file.close()
            self._file = None

    def __enter__(self) -> "TlogWriter":
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


class TlogReader:
    """Iterator over the records of a tlog, with counters for what could not be read.

    Use :func:`read_tlog` to make one. Iterating reads the file lazily, in chunks.

    Attributes
    ----------
    path : Path
    records : int
        Records yielded so far.
    truncated : int
        1 when the last record was cut short (it is not yielded), else 0.
    skipped_bytes : int
        Stray bytes skipped between records.
    resyncs : int
        How many times the reader had to skip stray bytes.
    cut_records : int
        Records whose packet is shorter than its header says, because the next record
        starts inside it (a torn write). They are yielded as they are; the codec counts
        such a packet as ``truncated``.

    Raises
    ------
    TlogFormatError
        While iterating, when no whole record starts within the first
        :data:`MAX_LEADING_GARBAGE_BYTES`: the file is not a tlog.
    """

    def __init__(self, path: Union[str, PathLike],
                 crc_extras: Optional[Mapping[int, int]] = None) -> None:
        self.path = Path(path)
        self._crc_extras = crc_extras
        self.records = 0
        self.truncated = 0
        self.skipped_bytes = 0
        self.resyncs = 0
        self.cut_records = 0
        self._iterator = self._records()

    def __iter__(self) -> "TlogReader":
        return self

    def __next__(self) -> TlogRecord:
        return next(self._iterator)

    @property
    def dropped(self) -> dict[str, int]:
        """What could not be read, by reason (``truncated``, ``tlog_garbage`` bytes)."""
        return {"truncated": self.truncated, "tlog_garbage": self.skipped_bytes}

    def _records(self) -> Iterator[TlogRecord]:
        with open(self.path, "rb") as f:
            window = _Window(f)
            last_usec: Optional[int] = None
            while True:
                window.fill(3 * (TIMESTAMP_LEN + MAX_FRAME_LEN))  # this record and two more
                if window.available == 0:
                    return
                data, pos = window.data, window.pos
                state = _record_at(data, pos, last_usec, jump_links=1)
                if state != "ok" and last_usec is None:
                    if state == "partial" and _plausible_start(data, pos):
                        self.truncated = 1  # the file ends inside its first record
                        return
                    skipped = self._resync(window, None, limit=MAX_LEADING_GARBAGE_BYTES)
                    if skipped is None:
                        raise self._format_error(data, pos)
                    window.pos += skipped  # a damaged first record: read from the first whole one
                    self.skipped_bytes += skipped
                    self.resyncs += 1
                    continue
                if state != "ok":
                    skipped = self._resync(window, last_usec)
                    if skipped is None:  # no record follows: the tail is a cut record
                        self.truncated = 1
                        return
                    window.pos += skipped
                    self.skipped_bytes += skipped
                    self.resyncs += 1
                    continue
                (time_usec,) = _TIMESTAMP.unpack_from(data, pos)
                start = pos + TIMESTAMP_LEN
                end = start + frame_length(data, start)
                if end == len(data) or _record_at(data, end, time_usec, jump_links=1) != "ok":
                    # No whole record where this one says it ends (the file's end, a cut
                    # record or garbage): if its length byte is corrupt, the next record
                    # starts inside it. Cut the packet there.
                    inner = self._resync(window, time_usec, first_skip=TIMESTAMP_LEN + 1)
                    data, pos = window.data, window.pos  # the window may have moved
                    start = pos + TIMESTAMP_LEN
                    end = start + frame_length(data, start)
                    if inner is not None and pos + inner < end:
                        end = pos + inner
                        self.cut_records += 1
                yield TlogRecord(time_usec, data[start:end])
                self.records += 1
                last_usec = time_usec
                window.pos = end

    def _resync(self, window: "_Window", last_usec: Optional[int], first_skip: int = 1,
                limit: Optional[int] = None) -> Optional[int]:
        """Find the next record that is followed by another record or by the end of file, or
        whose frame's CRC checks (with ``crc_extras``, for the messages they name).

        Scans from ``window.pos + first_skip`` (up to ``limit`` bytes on, when given). A
        record within three days of ``last_usec`` needs one record after it (which may be a
        clock jump that two more records confirm); one further away (a clock jump) needs two,
        each within three days of the one before. Returns the offset of that record from
        ``window.pos``, or None when no record follows.
        """
        skip = first_skip
        while limit is None or skip <= limit:
            window.fill(skip + 3 * (TIMESTAMP_LEN + MAX_FRAME_LEN))
            if skip >= window.available:
                return None
            data, at = window.data, window.pos + skip
            if _record_at(data, at, last_usec, jump_links=2) == "ok":
                (time_usec,) = _TIMESTAMP.unpack_from(data, at)
                after = at + TIMESTAMP_LEN + frame_length(data, at + TIMESTAMP_LEN)
                if after >= len(data) or _record_at(data, after, time_usec, jump_links=2) != \
                        "bad" or self._crc_checks(data, at + TIMESTAMP_LEN):
                    return skip
            skip += 1
        return None

    def _crc_checks(self, data: bytes, start: int) -> bool:
        """True when the whole frame at ``start`` names a message of ``crc_extras`` and its
        checksum matches (False without ``crc_extras``)."""
        extras = self._crc_extras
        length = frame_length(data, start)
        if extras is None or length <= 0 or start + length > len(data):
            return False
        v2 = data[start] == STX_V2
        header = 10 if v2 else 6
        msgid = int.from_bytes(data[start + 7:start + 10], "little") if v2 else data[start + 5]
        extra = extras.get(msgid)
        if extra is None:
            return False
        end = start + header + data[start + 1]
        crc = x25crc(data[start + 1:end] + bytes((extra,)))
        return crc == int.from_bytes(data[end:end + 2], "little")

    def _format_error(self, data: bytes, pos: int) -> TlogFormatError:
        return TlogFormatError(
            f"{self.path} is not a tlog: expected an 8-byte big-endian microsecond timestamp "
            f"then a MAVLink packet (0xFE or 0xFD), found {data[pos:pos + 12]!r}"
        )


class _Window:
    """A sliding window over a binary file, refilled in chunks."""

    def __init__(self, f: BinaryIO) -> None:
        self._file = f
        self.data = b""
        self.pos = 0
        self._eof = False

    @property
    def available(self) -> int:
        """Bytes from ``pos`` to the end of the window."""
        return len(self.data) - self.pos

    def fill(self, need: int) -> None:
        """Make ``need`` bytes available from ``pos`` unless the file ends first."""
        while not self._eof and self.available < need:
            chunk = self._file.read(_CHUNK_BYTES)
            if not chunk:
                self._eof = True
            self.data = self.data[self.pos :] + chunk
            self.pos = 0


def _record_at(data: bytes, pos: int, last_usec: Optional[int], jump_links: int = 0) -> str:
    """Classify the bytes at ``pos``: "ok" (a whole record), "partial" or "bad".

    A record is a timestamp close to the previous one (or, for the first, below
    :data:`MAX_TIMESTAMP_US`) followed by a readable MAVLink header. With ``jump_links`` > 0,
    a timestamp further from the previous one (a clock jump, either way) is "ok" too when
    the next ``jump_links`` records each keep within three days of the one before (or the
    data ends after a whole record).
    """
    if len(data) - pos < TIMESTAMP_LEN + 3:
        return "partial" if _plausible_start(data, pos) or last_usec is not None else "bad"
    (time_usec,) = _TIMESTAMP.unpack_from(data, pos)
    if last_usec is None:
        if time_usec >= MAX_TIMESTAMP_US:
            return "bad"
    elif abs(time_usec - last_usec) > MAX_TIMESTAMP_JUMP_US:
        if not jump_links or time_usec >= MAX_TIMESTAMP_US or _record_at(data, pos, None) != "ok":
            return "bad"
        return "ok" if _chain_holds(data, pos, jump_links) else "bad"
    length = frame_length(data, pos + TIMESTAMP_LEN)
    if length <= 0:  # no start byte, or unknown incompat flags: not a frame anyone could read
        return "bad"
    return "ok" if len(data) - pos >= TIMESTAMP_LEN + length else "partial"


def _chain_holds(data: bytes, pos: int, links: int) -> bool:
    """True when the ``links`` records after the whole record at ``pos`` each keep within
    three days of the one before; a record that ends the data ends the chain early."""
    for _ in range(links):
        (time_usec,) = _TIMESTAMP.unpack_from(data, pos)
        pos += TIMESTAMP_LEN + frame_length(data, pos + TIMESTAMP_LEN)
        if pos == len(data):
            return True
        if _record_at(data, pos, time_usec) != "ok":
            return False
    return True


def _plausible_start(data: bytes, pos: int) -> bool:
    """True when the (possibly cut) bytes at ``pos`` begin like a first record."""
    head = data[pos : pos + TIMESTAMP_LEN + 1]
    if not head or head[0] != 0:  # timestamps below 2**56 us have a zero top byte
        return False
    return len(head) <= TIMESTAMP_LEN or head[TIMESTAMP_LEN] in (STX_V1, STX_V2)


class LogTimeline:
    """A log's own time as a clock that never goes back and never runs ahead of the log.

    Logs are written by several vehicles (or links) at once, and a writer may flush one
    vehicle's records late: the log's stamps then step back a few seconds and climb again to
    where they were. :meth:`advance` maps each record's stamp to seconds since the first
    record: the time follows the highest stamp seen so far, so a late block is fed at the time
    it was written and no vehicle's time drifts from its stamps (adding every step forward
    after a step back would run the clock ahead by the size of the step back each time).

    A step forward of more than ``max_step_s`` past that highest stamp, or a step back by more
    than it, is a clock jump (a flipped timestamp byte, a clock set while recording, two logs
    joined): the time stands still over it and continues from the new stamp; :attr:`jumps`
    lists those steps. Smaller steps back are counted in :attr:`late_records`.

    Examples
    --------
    >>> t = LogTimeline()
    >>> [t.advance(s) for s in (100.0, 101.0, 90.0, 95.0, 101.5, 5000.0, 5001.0)]
    [0.0, 1.0, 1.0, 1.0, 1.5, 1.5, 2.5]
    >>> t.jumps, t.late_records
    ([4898.5], 2)
    """

    def __init__(self, max_step_s: float = MAX_LOG_STEP_S) -> None:
        self.max_step_s = max_step_s
        self.now_s: Optional[float] = None
        """Seconds since the first record (None before it)."""
        self.jumps: list[float] = []
        self.late_records = 0
        self._high_s = 0.0  # the highest stamp since the last jump

    def advance(self, stamp_s: float) -> float:
        """Take the next record's stamp (UNIX s); return the log time to feed it at."""
        if self.now_s is None:
            self.now_s, self._high_s = 0.0, stamp_s
            return self.now_s
        step_s = stamp_s - self._high_s
        if 0 <= step_s <= self.max_step_s:
            self.now_s += step_s
            self._high_s = stamp_s
        elif -self.max_step_s <= step_s < 0:
            self.late_records += 1  # written late: fed now, the time stands
        else:
            self.jumps.append(step_s)
            self._high_s = stamp_s
        return self.now_s


def read_tlog(path: Union[str, PathLike],
              crc_extras: Optional[Mapping[int, int]] = None) -> TlogReader:
    """Open a tlog for reading; iterate the result for :class:`TlogRecord` objects.

    Parameters
    ----------
    path : str or path-like
        The log file.
    crc_extras : mapping of msgid to CRC extra, optional
        The dialect's: after damage, a frame whose checksum matches is a record even when
        no record follows it (stray bytes after a torn write).

    Returns
    -------
    TlogReader
        An iterator of records whose ``truncated``, ``skipped_bytes`` and ``resyncs``
        attributes count what could not be read.

    Raises
    ------
    OSError
        If the file cannot be opened (raised on first iteration).
    TlogFormatError
        On first iteration, if no whole tlog record starts within the first
        :data:`MAX_LEADING_GARBAGE_BYTES` (a damaged first record is skipped and counted).

    Examples
    --------
    >>> import os, tempfile
    >>> path = os.path.join(tempfile.mkdtemp(), "cut.tlog")
    >>> packet = bytes.fromhex("fd01000000010100000003a1b2")
    >>> with TlogWriter(path) as log:
    ...     log.write(packet, time_usec=1_700_000_000_000_000)
    ...     log.write(packet, time_usec=1_700_000_000_001_000)
    >>> with open(path, "r+b") as f:
    ...     _ = f.truncate(os.path.getsize(path) - 5)   # the writer died mid-record
    >>> reader = read_tlog(path)
    >>> [record.time_usec for record in reader], reader.truncated
    ([1700000000000000], 1)
    """
    return TlogReader(path, crc_extras)
