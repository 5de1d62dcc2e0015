"""Print the messages of a telemetry log (.tlog) as pymavlink's ``mavlogdump.py`` does.

``mavroute log FILE.tlog`` reads the log with :func:`mavroute.link.tlog.read_tlog` (which
counts truncated records and skips stray bytes) and decodes each packet by name:

* the messages of the mavroute dialect (``ROUTE_NEXT_HOP``, ``ROUTE_ATTACK_NOTICE``, ...)
  with our generated module, :mod:`mavroute.link.dialect`;
* every other message with pymavlink's ``ardupilotmega`` dialect (which includes
  common.xml), so a real ArduPilot log prints ``ATTITUDE``, ``SYS_STATUS``, ... by name.
  No global dialect is set: both generated modules are used side by side.

A message neither dialect knows prints as ``UNKNOWN_<msgid>``; a packet that does not decode
(bad checksum, wrong length) is skipped and counted (see :meth:`LogDump.warnings`). Signatures
are not checked: a log is read, not trusted.

Output, one message a line:

* text, mavlogdump's standard format: ``2026-12-15 13:02:11.25: ROUTE_FLOW {source : 7,
  destination : 4, action : 1}`` (local time, hundredths of a second);
* JSON, mavlogdump's ``--format json``: ``{"meta": {"type": "ROUTE_FLOW", "timestamp":
  1797253331.25}, "data": {"source": 7, "destination": 4, "action": 1}}``.
"""

from __future__ import annotations

import array
import difflib
import json
import time
from collections import Counter
from dataclasses import dataclass
from functools import lru_cache
from os import PathLike
from typing import Iterator, Optional, Union


@dataclass(frozen=True)
class LogEntry:
    """One decoded message of a log: when it was logged (UNIX us) and the pymavlink message."""

    time_usec: int
    message: object

    @property
    def type(self) -> str:
        """The message's name (``ROUTE_NEXT_HOP``, ``HEARTBEAT``, ``UNKNOWN_61600``)."""
        return self.message.get_type()


@lru_cache(maxsize=1)
def _dialects():
    """(ours, theirs, our own msgids): the two generated modules and the ids only ours defines."""
    from pymavlink.dialects.v20 import ardupilotmega, standard

    from .link import dialect as ours

    own = frozenset(ours.mavlink_map) - frozenset(standard.mavlink_map)
    return ours, ardupilotmega, own


def own_types() -> tuple[str, ...]:
    """Names of the messages the mavroute dialect itself defines, by msgid.

    Examples
    --------
    >>> own_types()[:2]
    ('ROUTE_NEXT_HOP', 'ROUTE_ATTACK_NOTICE')
    """
    ours, _, own = _dialects()
    return tuple(ours.mavlink_map[msgid].msgname for msgid in sorted(own))


@lru_cache(maxsize=1)
def known_types() -> frozenset[str]:
    """Every message name this module decodes: ours and pymavlink's ardupilotmega ones."""
    ours, theirs, _ = _dialects()
    return frozenset(cls.msgname for dialect in (ours, theirs) for cls in dialect.mavlink_map.values())


def parse_types(text: str) -> frozenset[str]:
    """Parse ``--types NAME,NAME`` (any case) into upper-case message names.

    Raises
    ------
    ValueError
        For an empty list or an unknown name; the message lists the mavroute messages, says
        which other names are known, and suggests close matches.

    Examples
    --------
    >>> sorted(parse_types("route_next_hop, HEARTBEAT"))
    ['HEARTBEAT', 'ROUTE_NEXT_HOP']
    """
    names = [part.strip().upper() for part in text.split(",") if part.strip()]
    if not names:
        raise ValueError("give at least one message name")
    known = known_types()
    unknown = [name for name in names if name not in known]
    if unknown:
        close = sorted({m for name in unknown for m in difflib.get_close_matches(name, known, n=3)})
        hint = f" (did you mean {', '.join(close)}?)" if close else ""
        raise ValueError(
            f"unknown message name(s) {', '.join(unknown)}{hint}; known: the mavroute messages "
            f"{', '.join(own_types())} and the {len(known) - len(own_types())} messages of "
            f"pymavlink's ardupilotmega dialect (common.xml and more, e.g. HEARTBEAT, "
            f"GLOBAL_POSITION_INT, ATTITUDE)")
    return frozenset(names)


def packet_msgid(packet: bytes) -> Optional[int]:
    """The message id in a MAVLink 1 or 2 header, or None when the packet is too short.

    Examples
    --------
    >>> packet_msgid(bytes.fromhex("fd0300000005f13cf00000"))
    61500
    """
    if len(packet) >= 10 and packet[0] == 0xFD:
        return int.from_bytes(packet[7:10], "little")
    if len(packet) >= 6 and packet[0] == 0xFE:
        return packet[5]
    return None


class LogDump:
    """The decoded messages of a tlog, as an iterator of :class:`LogEntry`.

    Parameters
    ----------
    path : str or path-like
        The telemetry log.
    types : set of str or None
        Only messages with these names (upper case; see :func:`parse_types`); all when None.

    Attributes
    ----------
    messages : int
        Messages yielded so far.
    undecoded : collections.Counter
        Packets skipped because they did not decode, by pymavlink's reason (first words).

    Raises
    ------
    mavroute.link.tlog.TlogFormatError
        While iterating, when the file is not a tlog.
    OSError
        While iterating, when the file cannot be read; the message names it.
    """

    def __init__(self, path: Union[str, PathLike], types: Optional[frozenset[str]] = None) -> None:
        from .link.tlog import read_tlog

        self.path = path
        self.types = types
        self.messages = 0
        self.undecoded: Counter[str] = Counter()
        ours, theirs, self._own = _dialects()
        extras = {msgid: cls.crc_extra for dialect in (theirs, ours)
                  for msgid, cls in dialect.mavlink_map.items()}
        self._reader = read_tlog(path, crc_extras=extras)  # a CRC-valid frame after damage
        self._ours, self._theirs = ours.MAVLink(None), theirs.MAVLink(None)
        self._error = ours.MAVError, theirs.MAVError
        self._names_by_id = {msgid: cls.msgname
                             for dialect, ids in ((theirs, None), (ours, self._own))
                             for msgid, cls in dialect.mavlink_map.items()
                             if ids is None or msgid in ids}

    def __iter__(self) -> Iterator[LogEntry]:
        try:
            for record in self._reader:
                entry = self._decode(record)
                if entry is not None:
                    self.messages += 1
                    yield entry
        except OSError as exc:
            raise OSError(exc.errno, f"cannot read {self.path}: {exc.strerror or exc}") from exc

    def _decode(self, record) -> Optional[LogEntry]:
        msgid = packet_msgid(record.packet)
        if self.types is not None:  # filter before decoding: cheap on big logs
            name = self._names_by_id.get(msgid, f"UNKNOWN_{msgid}")
            if name not in self.types:
                return None
        decoder = self._ours if msgid in self._own else self._theirs
        try:
            message = decoder.decode(bytearray(record.packet))
        except self._error as exc:
            self.undecoded[_reason(str(exc))] += 1
            return None
        except Exception as exc:  # noqa: BLE001 - a damaged packet must not end the dump
            self.undecoded[type(exc).__name__] += 1
            return None
        message._timestamp = record.time_usec / 1e6
        return LogEntry(record.time_usec, message)

    def warnings(self) -> list[str]:
        """What could not be read, in words (empty for a clean log)."""
        out = []
        reader = self._reader
        if reader.records == 0 and reader.truncated == 0:
            out.append(f"{self.path} holds no records")
        if reader.truncated:
            out.append("the last record is cut short (skipped)")
        if reader.skipped_bytes:
            out.append(f"{reader.skipped_bytes} stray bytes skipped in {reader.resyncs} place(s)")
        for reason, n in self.undecoded.items():
            out.append(f"{n} packet(s) skipped: {reason}")
        return out


def _reason(error: str) -> str:
    """pymavlink's error text without its per-packet numbers ("invalid MAVLink CRC")."""
    for stem in ("invalid MAVLink CRC", "invalid MAVLink message length", "Bad message",
                 "Unable to unpack", "invalid MAVLink prefix"):
        if error.startswith(stem):
            return stem
    return error


def format_line(entry: LogEntry) -> str:
    """mavlogdump's standard line: local time with hundredths, then the message.

    Examples
    --------
    >>> from mavroute.link import dialect
    >>> m = dialect.MAVLink_route_flow_message(7, 4, 1)
    >>> format_line(LogEntry(1_700_000_000_250_000, m)).split(": ", 1)[1]
    'ROUTE_FLOW {source : 7, destination : 4, action : 1}'
    """
    timestamp = entry.time_usec / 1e6
    return "%s.%02u: %s" % (time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(timestamp)),
                            int(timestamp * 100.0) % 100, entry.message)


def to_json(entry: LogEntry) -> dict:
    """mavlogdump's ``--format json`` object: ``{"meta": {type, timestamp}, "data": fields}``.

    Examples
    --------
    >>> from mavroute.link import dialect
    >>> m = dialect.MAVLink_route_flow_message(7, 4, 1)
    >>> to_json(LogEntry(1_700_000_000_250_000, m))
    {'meta': {'type': 'ROUTE_FLOW', 'timestamp': 1700000000.25}, 'data': {'source': 7, 'destination': 4, 'action': 1}}
    """
    data = entry.message.to_dict()
    data.pop("mavpackettype", None)
    if isinstance(data.get("data"), (bytes, bytearray)):  # an UNKNOWN_ message's raw packet
        data["data"] = list(data["data"])
    for key, value in data.items():
        if isinstance(value, (bytes, bytearray)):
            data[key] = value.decode("utf-8", errors="backslashreplace")
        elif isinstance(value, array.array):
            data[key] = list(value)
    return {"meta": {"type": entry.type, "timestamp": entry.time_usec / 1e6}, "data": data}


def format_json_line(entry: LogEntry) -> str:
    """:func:`to_json` as one line of JSON."""
    return json.dumps(to_json(entry))
