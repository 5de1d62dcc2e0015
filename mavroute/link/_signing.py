"""MAVLink 2 signing: the key file, the table of signing streams, verify and our timestamp.

Private to :mod:`mavroute.link`; :class:`~mavroute.link.codec.Codec` is the public face and
:func:`load_signing_key` is exported by it.

Signing (https://mavlink.io/en/guide/message_signing.html): a signed frame ends with a link
id, a 48-bit timestamp in 10 us units since 2015-01-01 and the first 48 bits of
SHA-256(key + frame up to the signature). Outgoing packets are signed by pymavlink's
``MAVLinkSigning`` (its ``timestamp`` is our clock). Incoming signatures are verified here,
before the stream timestamp is recorded, so a forged packet cannot move a stream's clock
(pymavlink records the timestamp first). The table of last timestamps per
``(sysid, compid, link_id)`` stream holds at most ``max_streams`` streams (the least recently
updated is forgotten; a forgotten stream is new again, so the age limit still refuses its
old packets).

Clock rules:

* A timestamp more than ``max_future_s`` (:data:`MAX_FUTURE_S`) ahead of our clock is refused
  as ``signature_future`` and never recorded, so a key holder whose clock runs ahead can
  neither lock its stream out nor drag our own timestamp: our timestamp follows a good peer's
  only up to the same bound.
* Our timestamp never wraps: it saturates at 2**48 - 1 (logged once).
* After a restore (a restart with ``--state-dir``), every stream's last timestamp is at least
  the restart time plus the stream's *lead*, and a stream first seen after the restart must
  be newer than the restart time plus :data:`LEAD_MARGIN_S`. A sender may stamp up to
  ``max_future_s`` ahead of our clock, so the restart time alone would let a capture from a
  fast-clocked sender pass for that long. So with ``durable_leads`` (a state directory), a
  packet that runs further ahead of our clock than its stream's saved lead (at first
  :data:`LEAD_MARGIN_S`) is refused as ``signature_ahead`` and the lead it needs (plus
  :data:`LEAD_SLACK_S`) becomes part of the state to save (:attr:`Signing.lead_version`
  grows); once that state is on disk (:meth:`Signing.saved`) the stream's packets are
  accepted. Every packet accepted before a crash was therefore stamped at most its saved
  lead after the crash, and is refused as ``replayed`` after the restart. The costs: a
  sender whose clock lags ours by d seconds is refused for the first d seconds after a
  restart, one whose clock runs ahead loses its packets until its lead is saved (once), and
  after a restart every sender is refused for :data:`LEAD_MARGIN_S`, one that runs ahead
  for up to :data:`LEAD_SLACK_S` more.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import re
import stat
from collections import OrderedDict
from collections.abc import Mapping
from os import PathLike
from pathlib import Path
from typing import Callable, Optional, Union

from ..ids import MAX_UAV_SYSID

#: MAVLink signing timestamps count 10 us units from 2015-01-01T00:00:00Z.
SIGNING_EPOCH_UNIX_S = 1420070400
SIGNING_TICKS_PER_S = 100_000
#: Signing streams remembered by default (pymavlink's table has no bound).
MAX_STREAMS = 4096
#: Largest signing timestamp (48 bits); ours saturates here instead of wrapping to 0.
MAX_TIMESTAMP = (1 << 48) - 1
#: A signed timestamp more than this far ahead of our clock is refused (``signature_future``).
MAX_FUTURE_S = 60.0
#: Most streams a saved signing state may hold (a sanity bound on the file, not the table).
MAX_RESTORED_STREAMS = 1 << 20
#: How far ahead of our clock any sender may stamp without a saved lead (with a state
#: directory): NTP-synchronised clocks are within milliseconds.
LEAD_MARGIN_S = 0.1
#: A lead saved for a stream covers what its packet needed plus this (clock jitter and drift
#: do not ask for a save on every packet).
LEAD_SLACK_S = 1.0

logger = logging.getLogger("mavroute.link.codec")


class SigningKey(bytes):
    """A 32-byte signing key (it is ``bytes``) that says which kind of file it was read from,
    never the key: :attr:`source`. The service logs it once logging is set up (a key is read
    when the command line is parsed, before that)."""

    source: str = "given as bytes"

    def __new__(cls, key: bytes, source: str) -> "SigningKey":
        self = super().__new__(cls, key)
        self.source = source
        return self


def load_signing_key(path: Union[str, PathLike]) -> bytes:
    """Read a MAVLink 2 signing key from a file.

    The rule (shared with MAVProxy and QGroundControl, which hash every passphrase):

    * a file of exactly 32 bytes with at least one byte outside printable ASCII is the raw
      key (a single trailing newline after 31 printable characters counts as text);
    * text (UTF-8 whose only control characters are tabs and line ends; one trailing newline
      stripped) is a passphrase,
      hashed with SHA-256 whatever its length, a 32-character passphrase too;
    * a binary file of any other length is refused, with the reason.

    Which kind was read is logged at INFO (never the key), and kept in the result's
    :attr:`SigningKey.source` for a caller whose logging starts later.

    Parameters
    ----------
    path : str or path-like
        The key file.

    Returns
    -------
    SigningKey
        The 32-byte secret key (a ``bytes``).

    Raises
    ------
    ValueError
        If the file cannot be read, holds no passphrase, or is binary but not 32 bytes; the
        message names the file and the reason.

    Examples
    --------
    >>> import tempfile, os
    >>> with tempfile.NamedTemporaryFile("w", delete=False) as f:
    ...     _ = f.write("swarm secret\\n")
    >>> load_signing_key(f.name) == hashlib.sha256(b"swarm secret").digest()
    True
    >>> os.unlink(f.name)
    """
    key_path = Path(path)
    try:
        data = key_path.read_bytes()
    except OSError as exc:
        raise ValueError(f"signing key file {key_path}: cannot read it ({exc.strerror or exc})") from exc
    text = data[:-1] if data.endswith(b"\n") else data
    if len(data) == 32 and not all(0x20 <= byte <= 0x7E for byte in text):
        source = f"signing key file {key_path}: a 32-byte raw key"
        logger.info("%s", source)
        return SigningKey(data, source)
    passphrase = _passphrase(text)
    if passphrase is None:
        raise ValueError(
            f"signing key file {key_path} is binary ({len(data)} bytes, not text) but not 32 bytes: "
            "give a 32-byte raw key or a text passphrase"
        )
    if not passphrase:
        raise ValueError(f"signing key file {key_path} is empty: give a 32-byte key or a passphrase")
    source = (f"signing key file {key_path}: a passphrase of {len(passphrase)} characters, "
              f"hashed with SHA-256 (as MAVProxy and QGroundControl do)")
    logger.info("%s", source)
    return SigningKey(hashlib.sha256(passphrase.encode("utf-8")).digest(), source)


def _passphrase(data: bytes) -> Optional[str]:
    """The passphrase in ``data`` (its newline already stripped), or None when it is binary."""
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        return None
    return text if text.replace("\t", " ").replace("\r", " ").replace("\n", " ").isprintable() else None


KEY_FILE = re.compile(r"([1-9][0-9]{0,2})\.key")
"""A UAV's file in a ``--signing-keys`` directory: ``N.key``, N its sysid in decimal."""


class SigningKeys(Mapping):
    """Per-UAV signing keys read from a directory: sysid -> :class:`SigningKey`.

    :attr:`source` says what was read (never a key) and :attr:`warnings` what is unsafe
    about it (files other users may read), for the service to log once logging is set up.
    """

    def __init__(self, keys: dict[int, bytes], directory: Union[str, PathLike] = "",
                 warnings: tuple[str, ...] = ()) -> None:
        self._keys = dict(sorted(keys.items()))
        self.directory = Path(directory)
        self.source = (f"signing keys {self.directory}: {len(self._keys)} UAV keys "
                       f"({_ranges(self._keys)})")
        self.warnings = tuple(warnings)

    def __getitem__(self, sysid: int) -> bytes:
        return self._keys[sysid]

    def __iter__(self):
        return iter(self._keys)

    def __len__(self) -> int:
        return len(self._keys)

    def __hash__(self) -> int:
        return hash(frozenset(self._keys.items()))

    def __repr__(self) -> str:  # never the keys
        return f"SigningKeys({str(self.directory)!r}, sysids {_ranges(self._keys)})"


def load_signing_keys(path: Union[str, PathLike]) -> SigningKeys:
    """Read a directory of per-UAV signing keys: ``N.key`` is UAV N's key (N = 1..254).

    Each file is read as :func:`load_signing_key` reads one (32 raw bytes or a passphrase).
    The directory must hold nothing else, so that a misnamed key (``3.key~``, ``03.key``,
    ``uav3.key``) is an error rather than a UAV without a key; and no two files may hold
    the same key (holding one would let you speak for the other). A file or the directory
    that other users may read is named in :attr:`SigningKeys.warnings`.

    Raises
    ------
    ValueError
        Naming the directory or the file and the reason: not a directory, unreadable, empty,
        an entry that is not ``N.key`` with N in 1..254 or not a file, a bad key file, or
        two files with the same key.
    """
    directory = Path(path)
    if not directory.is_dir():
        why = "no such directory" if not directory.exists() else "not a directory"
        raise ValueError(f"signing keys {directory}: {why} (give a directory of N.key files, "
                         f"one per UAV sysid N)")
    try:
        names = sorted(entry.name for entry in directory.iterdir())
    except OSError as exc:
        raise ValueError(f"signing keys {directory}: cannot list it "
                         f"({exc.strerror or exc})") from exc
    keys: dict[int, bytes] = {}
    owner: dict[bytes, str] = {}
    loose = []
    for name in names:
        entry = directory / name
        match = KEY_FILE.fullmatch(name)
        if match is None or not 1 <= int(match[1]) <= MAX_UAV_SYSID:
            raise ValueError(f"signing keys {directory}: {name!r} is not a UAV key file (each "
                             f"file is N.key, N a UAV sysid 1..{MAX_UAV_SYSID}; the detector's "
                             f"and operator's key goes apart, in --signing-key)")
        if not entry.is_file():
            raise ValueError(f"signing keys {entry}: not a regular file")
        key = load_signing_key(entry)
        if bytes(key) in owner:
            raise ValueError(f"signing keys {directory}: {owner[bytes(key)]} and {name} hold "
                             f"the same key: each UAV needs its own")
        owner[bytes(key)] = name
        keys[int(match[1])] = key
        if _readable_by_others(entry):
            loose.append(name)
    if not keys:
        raise ValueError(f"signing keys {directory}: holds no key file (N.key, one per UAV "
                         f"sysid N; `mavroute keys` makes them)")
    warnings = []
    if loose or _readable_by_others(directory):
        what = f"{len(loose)} key files" if loose else "the directory"
        warnings.append(f"signing keys {directory}: {what} may be read by other users "
                        f"(chmod 700 the directory, 600 its files)")
    return SigningKeys(keys, directory, tuple(warnings))


def _readable_by_others(path: Path) -> bool:
    """True when the group or others may read ``path`` (or list it, for a directory)."""
    try:
        return bool(path.stat().st_mode & (stat.S_IRGRP | stat.S_IROTH))
    except OSError:
        return False


def _ranges(sysids) -> str:
    """``1-3,7``: sorted sysids as ranges."""
    out: list[str] = []
    ids = sorted(sysids)
    start = previous = None
    for sysid in ids + [None]:
        if sysid is not None and previous is not None and sysid == previous + 1:
            previous = sysid
            continue
        if start is not None:
            out.append(str(start) if start == previous else f"{start}-{previous}")
        start = previous = sysid
    return ",".join(out)


class Signing:
    """The signing state of one codec: key, stream table, and our own timestamp.

    Parameters
    ----------
    key : bytes or None
        The 32-byte key; None for a codec that neither signs nor verifies (the stream table
        is still kept, so a saved state survives a run without a key).
    outgoing : pymavlink ``MAVLinkSigning``
        The packer's signing object: its ``timestamp`` is our clock, and with a key it signs.
    link_id : int
        Our signing link id (0..255).
    clock : callable
        UNIX time in seconds.
    max_stream_age_s : float or None
        A new stream's first timestamp older than this is refused as ``replayed``.
    max_streams : int
        Most streams whose last timestamp is kept.
    max_future_s : float
        A timestamp further than this ahead of the clock is refused as ``signature_future``;
        our own timestamp never runs further ahead of the clock than this either.
    keys : mapping or None
        Per-sysid keys (:class:`SigningKeys`): a packet from a sysid here is checked with its
        key, never ``key``, and what we send to it is signed with it. ``key`` is every other
        sysid's. A stream (sysid, compid, link_id) is so checked with one key only: a
        holder of another key can neither sign into it nor move its timestamp.
    """

    def __init__(self, key: Optional[bytes], outgoing, link_id: int, clock: Callable[[], float],
                 max_stream_age_s: Optional[float], max_streams: int,
                 max_future_s: float = MAX_FUTURE_S, keys: Optional[Mapping] = None) -> None:
        self.key = key
        self.keys: dict[int, bytes] = {sysid: bytes(k) for sysid, k in (keys or {}).items()}
        self.max_streams = max_streams
        self._outgoing = outgoing
        self._clock = clock
        self._max_age_ticks = None if max_stream_age_s is None else int(max_stream_age_s * SIGNING_TICKS_PER_S)
        self._max_future_ticks = int(max_future_s * SIGNING_TICKS_PER_S)
        self._floor = 0  # after a restore: a new stream must be newer than restart + margin
        self._saturated = False
        self._streams: OrderedDict[tuple[int, int, int], int] = OrderedDict()
        self.durable_leads = False
        """Require a stream's lead to be saved before its packets are accepted (set with a
        state directory, see the module's clock rules)."""
        self._margin_ticks = int(LEAD_MARGIN_S * SIGNING_TICKS_PER_S)
        self._leads: dict[tuple[int, int, int], int] = {}  # stream -> saved lead (ticks)
        self._wanted: dict[tuple[int, int, int], int] = {}  # stream -> lead not saved yet
        self.lead_version = 0
        """Grows when a stream needs a larger lead saved (a state change to save)."""
        if key is not None:
            outgoing.secret_key = key
            outgoing.link_id = link_id
            outgoing.sign_outgoing = True
            outgoing.timestamp = min(self.now_ticks(), MAX_TIMESTAMP)

    @property
    def stream_count(self) -> int:
        """Number of streams whose last timestamp is kept."""
        return len(self._streams)

    def now_ticks(self) -> int:
        """The clock as a MAVLink signing timestamp (10 us units since 2015-01-01)."""
        return int((self._clock() - SIGNING_EPOCH_UNIX_S) * SIGNING_TICKS_PER_S)

    def verify(self, frame: bytes, sysid: int, compid: int) -> Optional[str]:
        """Check a signed frame; return None when accepted, else the drop reason.

        The signature is checked first and the stream timestamp is recorded only for a
        good signature that is not too far in the future, so neither forged packets nor a
        key holder with a fast clock can lock a stream out.

        Returns
        -------
        None or str
            None, ``"bad_signature"``, ``"signature_future"`` (more than ``max_future_s``
            ahead of our clock), ``"replayed"`` (not newer than the stream's last
            timestamp, a new stream older than the age limit, or not newer than the restart
            time after a restore) or ``"signature_ahead"`` (with ``durable_leads``: further
            ahead of our clock than its stream's saved lead; accepted once it is saved).
        """
        link_id = frame[-13]
        timestamp = int.from_bytes(frame[-12:-6], "little")
        key = self.keys.get(sysid, self.key) if self.keys else self.key
        expected = hashlib.sha256(key + frame[:-6]).digest()[:6]
        if not hmac.compare_digest(expected, frame[-6:]):
            return "bad_signature"
        now = self.now_ticks()
        if timestamp > now + self._max_future_ticks:
            return "signature_future"
        stream = (sysid, compid, link_id)
        streams = self._streams
        last = streams.get(stream)
        if last is None:
            max_age = self._max_age_ticks
            if timestamp <= self._floor or (max_age is not None and timestamp + max_age < now):
                return "replayed"
        elif timestamp <= last:
            return "replayed"
        if self.durable_leads and timestamp - now > self._leads.get(stream, self._margin_ticks):
            wanted = min(timestamp - now + int(LEAD_SLACK_S * SIGNING_TICKS_PER_S),
                         self._max_future_ticks)
            if wanted > self._wanted.get(stream, 0) and (
                    stream in self._wanted or len(self._wanted) < self.max_streams):
                self._wanted[stream] = wanted
                self.lead_version += 1
            return "signature_ahead"
        streams[stream] = timestamp
        streams.move_to_end(stream)
        if len(streams) > self.max_streams:
            gone, _ = streams.popitem(last=False)
            self._leads.pop(gone, None)
        if timestamp > self._outgoing.timestamp:  # the spec: our clock never lags a good peer's
            self._outgoing.timestamp = timestamp  # (bounded: timestamp is at most now + max_future)
        return None

    def stamp_outgoing(self, sysid: Optional[int] = None) -> None:
        """Before packing a signed packet for ``sysid`` (None: anyone): sign with its key of
        ``keys`` (else ``key``); our timestamp is at least the clock's, at most 2**48 - 1 (it
        saturates there, logged once, instead of wrapping to 0). One timestamp serves every
        key, so it never goes back for any receiver."""
        outgoing = self._outgoing
        if self.keys:
            outgoing.secret_key = self.keys.get(sysid, self.key)
        timestamp = max(outgoing.timestamp, self.now_ticks())
        if timestamp > MAX_TIMESTAMP:
            timestamp = MAX_TIMESTAMP
            if not self._saturated:
                self._saturated = True
                logger.error("our signing timestamp reached 2**48 - 1 (the clock is past year 2104 "
                             "or was pushed there): it stays there instead of wrapping to 0, so "
                             "receivers refuse our packets as replayed; check the clock")
        outgoing.timestamp = timestamp

    def state(self) -> dict:
        """Our timestamp and every stream's last one, as plain JSON-able data.

        Returns ``{"timestamp": int, "streams": [[sysid, compid, link_id, timestamp], ...],
        "leads": [[sysid, compid, link_id, lead], ...]}`` (least recently updated stream
        first; a lead in timestamp units, those saved and those wanted); timestamp 0 without
        a key.
        """
        streams = [[*stream, ts] for stream, ts in self._streams.items()]
        leads = {**self._leads}
        for stream, lead in self._wanted.items():
            leads[stream] = max(lead, leads.get(stream, 0))
        return {"timestamp": self._outgoing.timestamp if self.key else 0, "streams": streams,
                "leads": [[*stream, lead] for stream, lead in sorted(leads.items())]}

    def saved(self, state: dict) -> None:
        """:meth:`state` output is on disk: its leads hold from now (see the clock rules)."""
        for sysid, compid, link_id, lead in state.get("leads", []):
            stream = (sysid, compid, link_id)
            self._leads[stream] = max(lead, self._leads.get(stream, 0))
            if self._wanted.get(stream, 0) <= lead:
                self._wanted.pop(stream, None)

    def restore(self, state: dict) -> None:
        """Load :meth:`state` output saved before a restart.

        Every value is checked before anything changes. Then the restart time (our clock
        now) plus a stream's saved lead becomes its floor: its last timestamp is raised to
        it, and a stream first seen later must be newer than the restart time plus
        :data:`LEAD_MARGIN_S`, so nothing accepted before the restart is accepted after it. A saved timestamp further ahead of the clock than
        ``max_future_s`` cannot be genuine (logged): a stream's is set to the restart time,
        ours is lowered to that bound. A stream keeps the newer of its
        saved and current timestamps; our own timestamp never goes back.

        Raises
        ------
        ValueError
            Naming the bad field, for a malformed state, before anything is loaded.
        """
        entries, timestamp_saved, leads = _checked_state(state)
        now = self.now_ticks()
        ceiling = min(now + self._max_future_ticks, MAX_TIMESTAMP)
        future = sum(1 for *_, ts in entries if ts > ceiling) + (timestamp_saved > ceiling)
        if future:
            logger.warning("signing state: %d saved timestamp(s) more than %g s ahead of the clock: "
                           "a stream's is set to the restart time, ours to the bound", future,
                           self._max_future_ticks / SIGNING_TICKS_PER_S)
        for sysid, compid, link_id, lead in leads:
            stream = (sysid, compid, link_id)
            self._leads[stream] = max(min(lead, self._max_future_ticks),
                                      self._leads.get(stream, 0))
        floor = max(0, min(now, MAX_TIMESTAMP))
        self._floor = max(self._floor, min(floor + self._margin_ticks, MAX_TIMESTAMP))
        streams = self._streams
        for sysid, compid, link_id, timestamp in entries:
            stream = (sysid, compid, link_id)
            if timestamp > ceiling:  # never a genuine clock: forget it (the floor below holds)
                timestamp = 0
            streams[stream] = max(timestamp, streams.get(stream, 0))
            streams.move_to_end(stream)
        for stream in self._leads:  # a lead saved for a stream not saved yet holds too
            streams.setdefault(stream, 0)
        for stream, timestamp in streams.items():
            lead = max(self._leads.get(stream, 0), self._margin_ticks)
            streams[stream] = max(timestamp, min(floor + lead, MAX_TIMESTAMP))
        while len(streams) > self.max_streams:
            gone, _ = streams.popitem(last=False)
            self._leads.pop(gone, None)
        if self.key is not None:
            self._outgoing.timestamp = max(self._outgoing.timestamp, min(timestamp_saved, ceiling))


def _checked_state(state: object) -> tuple[list[tuple[int, int, int, int]], int,
                                           list[tuple[int, int, int, int]]]:
    """The streams, our timestamp and the leads of a saved signing state, every value
    range-checked.

    Raises
    ------
    ValueError
        Naming the field: not a dict, ``streams`` not a list or longer than
        :data:`MAX_RESTORED_STREAMS`, an entry not four integers, a sysid, compid or link id
        outside 0..255, a timestamp or lead outside 0..2**48 - 1 (``leads`` is checked as
        ``streams`` is; a state saved before leads existed has none).
    """
    if not isinstance(state, dict):
        raise ValueError(f"signing state: not an object but {type(state).__name__}")
    timestamp = state.get("timestamp", 0)
    if not _is_int(timestamp) or not 0 <= timestamp <= MAX_TIMESTAMP:
        raise ValueError(f"signing state: timestamp {timestamp!r} is not an integer in 0..2**48-1")
    return _checked_streams(state, "streams"), timestamp, _checked_streams(state, "leads")


def _checked_streams(state: dict, key: str) -> list[tuple[int, int, int, int]]:
    """``state[key]``: a list of [sysid, compid, link_id, 48-bit value], each checked."""
    raw = state.get(key, [])
    if not isinstance(raw, list):
        raise ValueError(f"signing state: {key} is not a list but {type(raw).__name__}")
    if len(raw) > MAX_RESTORED_STREAMS:
        raise ValueError(f"signing state: {len(raw)} {key}, more than {MAX_RESTORED_STREAMS}")
    last = "timestamp" if key == "streams" else "lead"
    entries = []
    for index, entry in enumerate(raw):
        if not isinstance(entry, (list, tuple)) or len(entry) != 4:
            raise ValueError(f"signing state: {key}[{index}] is not [sysid, compid, link_id, "
                             f"{last}]")
        for name, value, high in zip(("sysid", "compid", "link_id", last), entry,
                                     (255, 255, 255, MAX_TIMESTAMP)):
            if not _is_int(value) or not 0 <= value <= high:
                raise ValueError(f"signing state: {key}[{index}] {name} {value!r} is not an "
                                 f"integer in 0..{'2**48-1' if high == MAX_TIMESTAMP else high}")
        entries.append(tuple(entry))
    return entries


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)
