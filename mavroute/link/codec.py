"""Sans-IO MAVLink codec: datagram bytes <-> typed events, with signing and drop counters.

Like h11, the :class:`Codec` never touches a socket or an event loop. The caller feeds it
datagrams with :meth:`Codec.receive` and gets :mod:`~mavroute.link.events` back; it hands
outgoing events to :meth:`Codec.encode` and gets packet bytes back.

How a datagram is read
----------------------
* Framing is ours. Each candidate frame is located from its header (MAVLink 1 ``0xFE`` or
  MAVLink 2 ``0xFD``, length, incompat flags), its CRC is checked with the message's CRC
  extra, and only then is the payload handed to the mavgen-generated pymavlink decoder
  (:mod:`mavroute.link.dialect`). pymavlink's own ``parse_buffer`` is not used for framing:
  after a frame with a corrupt length byte it skips the claimed length and so loses the
  packet behind it, and a fragment left in its buffer swallows the first packet of the next
  datagram. Here a corrupt frame is resynchronised byte by byte, so every intact packet of
  a datagram is processed.
* A frame cut off at the end of a datagram is kept per peer address. If the peer's next
  datagram continues it, the two are joined; if that datagram starts with a complete frame
  instead, the fragment is counted ``truncated``. :meth:`Codec.flush` counts what is left.
  At most ``max_peers`` peers are tracked; the least recently heard one is evicted.
* The common case, an unsigned MAVLink 2 GLOBAL_POSITION_INT, is unpacked with one
  ``struct`` call (the fast path); everything else goes through pymavlink's decoder.

Signing (MAVLink 2, https://mavlink.io/en/guide/message_signing.html)
------------------------------------------------------------------------
With a key, outgoing packets are signed by pymavlink's signing machinery (``MAVLinkSigning``:
link id, 48-bit timestamp in 10 us units since 2015-01-01, 48-bit SHA-256 signature).
Incoming signatures are verified here, before the stream timestamp is recorded, so a forged
packet cannot move a stream's clock (pymavlink records the timestamp first). The table of
last timestamps per ``(sysid, compid, link_id)`` stream is one per codec, shared by all peers,
and holds at most ``max_streams`` streams (the least recently updated is forgotten; a
forgotten stream is new again, so the one-minute age limit still refuses its old packets).
:meth:`Codec.signing_state` and :meth:`Codec.restore_signing_state` carry the table and our
own timestamp across a restart, so a restart does not reopen a replay window.
ROUTE_ATTACK_NOTICE and ROUTE_FLOW must then be correctly signed; otherwise a
:class:`~mavroute.link.events.Refused` is returned so the service can answer REJECTED.

Drop reasons (keys of :attr:`Codec.drops`): see :data:`DROP_REASONS`.
"""

from __future__ import annotations

import binascii
import hashlib
import hmac
import logging
import struct
import time
from collections import Counter, OrderedDict
from os import PathLike
from pathlib import Path
from typing import Callable, Optional, Union

from . import dialect as _dialect
from ..logutil import LogLimiter
from .events import (
    MSG_GLOBAL_POSITION_INT,
    MSG_HEARTBEAT,
    MSG_QUEUE_STATUS,
    MSG_ROUTE_ATTACK_ACK,
    MSG_ROUTE_ATTACK_NOTICE,
    MSG_ROUTE_FLOW,
    MSG_ROUTE_NEXT_HOP,
    AttackAck,
    AttackNotice,
    FlowRequest,
    Heartbeat,
    IncomingEvent,
    OutgoingEvent,
    PositionReport,
    QueueReport,
    Refused,
    RouteNextHop,
    RouteUpdate,
)

logger = logging.getLogger(__name__)

#: Every reason the codec counts in :attr:`Codec.drops`.
DROP_REASONS = (
    "bad_crc",  # a frame whose checksum does not match (after CRC extra)
    "truncated",  # a frame cut short (end of datagram, fragment never completed)
    "unknown_message",  # a message id this dialect does not define
    "unhandled_message",  # defined by the dialect (e.g. AUTOPILOT_VERSION) but not an event
    "bad_signature",  # signed, but not with our key
    "unsigned",  # unsigned where a signature is required
    "replayed",  # signature timestamp not newer than its stream's last (or too old)
    "impossible_value",  # a field outside its physical or id range
    "not_mavlink",  # bytes that do not form a MAVLink frame
    "handler_error",  # an internal error while handling a datagram (a bug; logged)
)

STX_V1 = 0xFE
STX_V2 = 0xFD
IFLAG_SIGNED = 0x01
SIGNATURE_LEN = 13
HEADER_LEN_V1 = 6
HEADER_LEN_V2 = 10

#: MAVLink signing timestamps count 10 us units from 2015-01-01T00:00:00Z.
SIGNING_EPOCH_UNIX_S = 1420070400
SIGNING_TICKS_PER_S = 100_000

#: Messages that must be correctly signed when the codec has a key.
SECURED_MSGIDS = frozenset({MSG_ROUTE_ATTACK_NOTICE, MSG_ROUTE_FLOW})
#: Signing streams remembered by default (pymavlink's table has no bound).
MAX_STREAMS = 4096

# Physical plausibility of a position fix.
LAT_LIMIT_E7 = 900_000_000
LON_LIMIT_E7 = 1_800_000_000
ALT_MIN_MM = -1_000_000  # -1 km MSL
ALT_MAX_MM = 50_000_000  # +50 km MSL

_CRC_EXTRA: dict[int, int] = {msgid: cls.crc_extra for msgid, cls in _dialect.mavlink_map.items()}
_GPI_PAYLOAD = struct.Struct("<IiiiihhhH")  # GLOBAL_POSITION_INT in wire order, 28 bytes
_GPI_MSGID_BYTES = MSG_GLOBAL_POSITION_INT.to_bytes(3, "little")
_GPI_CRC_EXTRA_BYTE = bytes((_CRC_EXTRA[MSG_GLOBAL_POSITION_INT],))
_TYPE_RANGES = {
    "uint8_t": (0, 0xFF),
    "int8_t": (-0x80, 0x7F),
    "uint16_t": (0, 0xFFFF),
    "int16_t": (-0x8000, 0x7FFF),
    "uint32_t": (0, 0xFFFF_FFFF),
    "int32_t": (-0x8000_0000, 0x7FFF_FFFF),
    "uint64_t": (0, 0xFFFF_FFFF_FFFF_FFFF),
    "int64_t": (-0x8000_0000_0000_0000, 0x7FFF_FFFF_FFFF_FFFF),
}


def _make_x25crc() -> Callable[[bytes], int]:
    """Return a function computing the MAVLink checksum (CRC-16/MCRF4XX, the "X.25" CRC).

    pymavlink's generated module exposes ``fastcrc``'s C implementation as ``mcrf4xx``
    when fastcrc is installed (a pymavlink dependency). Without it, the reflected CRC is
    computed with :func:`binascii.crc_hqx` on bit-reversed bytes, which is also C code.
    """
    mcrf4xx = getattr(_dialect, "mcrf4xx", None)
    if mcrf4xx is not None:
        return lambda data: mcrf4xx(data, 0xFFFF)
    return _x25crc_stdlib


_BIT_REVERSED = bytes(int(f"{i:08b}"[::-1], 2) for i in range(256))


def _x25crc_stdlib(data: bytes) -> int:
    """CRC-16/MCRF4XX from the stdlib: the reflected CCITT CRC, init 0xFFFF, no final xor."""
    crc = binascii.crc_hqx(data.translate(_BIT_REVERSED), 0xFFFF)
    return (_BIT_REVERSED[crc & 0xFF] << 8) | _BIT_REVERSED[crc >> 8]


x25crc = _make_x25crc()


def load_signing_key(path: Union[str, PathLike]) -> bytes:
    """Read a MAVLink 2 signing key from a file.

    A file of exactly 32 bytes is the raw key. Any other content is a passphrase: one
    trailing newline is stripped and the rest is hashed with SHA-256, as MAVProxy's
    ``signing setup PASSPHRASE`` does.

    Parameters
    ----------
    path : str or path-like
        The key file.

    Returns
    -------
    bytes
        The 32-byte secret key.

    Raises
    ------
    ValueError
        If the file cannot be read or holds no passphrase; the message names the file.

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
    if len(data) == 32:
        return data
    if data.endswith(b"\n"):
        data = data[:-1]
    if not data:
        raise ValueError(f"signing key file {key_path} is empty: give a 32-byte key or a passphrase")
    return hashlib.sha256(data).digest()


def _next_stx(data: bytes, start: int) -> int:
    """Index of the next MAVLink start byte at or after ``start``, or ``len(data)``."""
    v2 = data.find(b"\xfd", start)
    v1 = data.find(b"\xfe", start)
    if v2 < 0:
        return v1 if v1 >= 0 else len(data)
    return v2 if v1 < 0 or v2 < v1 else v1


def _frame_length(data: bytes, i: int) -> int:
    """Length of the frame whose start byte is at ``data[i]`` from its header.

    Returns 0 when the header is not yet complete, -1 when it is invalid (MAVLink 2
    incompat flags other than "signed").
    """
    avail = len(data) - i
    if data[i] == STX_V2:
        if avail < 3:
            return 0
        iflags = data[i + 2]
        if iflags & ~IFLAG_SIGNED:
            return -1
        return HEADER_LEN_V2 + 2 + data[i + 1] + (SIGNATURE_LEN if iflags else 0)
    if avail < 2:
        return 0
    return HEADER_LEN_V1 + 2 + data[i + 1]


def _frame_msgid(data: bytes, i: int) -> int:
    """Message id of the (complete-header) frame at ``data[i]``."""
    if data[i] == STX_V2:
        return data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16)
    return data[i + 5]


def _crc_ok(data: bytes, i: int, flen: int, crc_extra: int) -> bool:
    """True when the frame ``data[i:i+flen]`` carries the right checksum for ``crc_extra``."""
    header_len = HEADER_LEN_V2 if data[i] == STX_V2 else HEADER_LEN_V1
    crc_end = i + header_len + data[i + 1]
    expected = x25crc(data[i + 1 : crc_end] + bytes((crc_extra,)))
    return data[crc_end] | (data[crc_end + 1] << 8) == expected


_new = object.__new__
(_set_sysid, _set_compid, _set_time_boot_ms, _set_lat_e7, _set_lon_e7, _set_alt_mm, _set_relative_alt_mm,
 _set_vx_cms, _set_vy_cms, _set_vz_cms, _set_hdg_cdeg) = (
    getattr(PositionReport, name).__set__ for name in PositionReport.__slots__
)  # fmt: skip


def _position_event(sysid: int, compid: int, fields: tuple) -> Optional[PositionReport]:
    """PositionReport from GLOBAL_POSITION_INT fields in wire order; None if impossible.

    Impossible: a sender that cannot be a UAV (sysid outside 1..254), latitude beyond
    +-90 deg, longitude beyond +-180 deg, altitude outside -1 km..+50 km MSL.

    The event is built through its slot descriptors, which is twice as fast as the frozen
    dataclass ``__init__`` (one object.__setattr__ per field); a test checks the two agree.
    """
    time_boot_ms, lat_e7, lon_e7, alt_mm, relative_alt_mm, vx_cms, vy_cms, vz_cms, hdg_cdeg = fields
    if (
        not 1 <= sysid <= 254
        or not -LAT_LIMIT_E7 <= lat_e7 <= LAT_LIMIT_E7
        or not -LON_LIMIT_E7 <= lon_e7 <= LON_LIMIT_E7
        or not ALT_MIN_MM <= alt_mm <= ALT_MAX_MM
    ):
        return None
    event = _new(PositionReport)
    _set_sysid(event, sysid)
    _set_compid(event, compid)
    _set_time_boot_ms(event, time_boot_ms)
    _set_lat_e7(event, lat_e7)
    _set_lon_e7(event, lon_e7)
    _set_alt_mm(event, alt_mm)
    _set_relative_alt_mm(event, relative_alt_mm)
    _set_vx_cms(event, vx_cms)
    _set_vy_cms(event, vy_cms)
    _set_vz_cms(event, vz_cms)
    _set_hdg_cdeg(event, hdg_cdeg)
    return event


def _next_known_frame(data: bytes, start: int, stop: int) -> int:
    """Index in [start, stop) of the first complete frame of a known message with a good
    CRC, or -1."""
    j = _next_stx(data, start)
    while j < stop:
        flen = _frame_length(data, j)
        if flen > 0 and j + flen <= len(data):
            crc_extra = _CRC_EXTRA.get(_frame_msgid(data, j))
            if crc_extra is not None and _crc_ok(data, j, flen, crc_extra):
                return j
        j = _next_stx(data, j + 1)
    return -1


class _Peer:
    """Reassembly state for one peer address: the fragment of a frame cut at datagram end."""

    __slots__ = ("pending",)

    def __init__(self) -> None:
        self.pending = b""


class Codec:
    """MAVLink 2 codec for one local system: datagrams in, events out, and back.

    Parameters
    ----------
    sysid : int
        Our MAVLink system id (1..255), the source of everything we encode.
    compid : int
        Our component id (0..255).
    signing_key : bytes or None
        32-byte MAVLink 2 signing key (see :func:`load_signing_key`). With a key, outgoing
        packets are signed and incoming notices and flows must be signed.
    accept_unsigned_telemetry : bool
        With a key: accept unsigned HEARTBEAT, GLOBAL_POSITION_INT, QUEUE_STATUS (and, at a
        UAV, ROUTE_NEXT_HOP and ROUTE_ATTACK_ACK). When False they are dropped as
        ``unsigned``. Signed telemetry is always verified. Ignored without a key.
    max_peers : int
        Most peer addresses whose reassembly state is kept; the least recently heard is
        evicted (its fragment, if any, counted ``truncated``).
    link_id : int
        Our signing link id (0..255).
    clock : callable
        Returns UNIX time in seconds; used for signing timestamps. Inject one for tests
        and for replaying logs in log time.
    max_stream_age_s : float or None
        A signed packet that opens a new stream is refused as ``replayed`` when its
        timestamp is older than this, as the MAVLink spec advises (one minute). None
        accepts any first timestamp.
    max_streams : int
        Most signing streams ``(sysid, compid, link_id)`` whose last timestamp is kept.

    Attributes
    ----------
    drops : collections.Counter
        Dropped frames by reason (see :data:`DROP_REASONS`).
    decoded : collections.Counter
        Accepted messages by MAVLink message name. Every complete frame is counted once,
        either here or in ``drops`` (a refused notice is a drop, though it yields a
        :class:`Refused` event).
    encoded : collections.Counter
        Encoded messages by MAVLink message name.

    Raises
    ------
    ValueError
        For an id out of range, a key that is not 32 bytes, ``max_peers < 1`` or
        ``max_streams < 1``.

    Examples
    --------
    >>> uav = Codec(sysid=3, compid=1)
    >>> service = Codec(sysid=245, compid=191)
    >>> packet = uav.encode(QueueReport(3, 1, queued_packets=4, packet_bytes=512))
    >>> service.receive(packet, ("127.0.0.1", 14551))
    [QueueReport(sysid=3, compid=1, queued_packets=4, packet_bytes=512)]
    """

    def __init__(
        self,
        sysid: int,
        compid: int,
        signing_key: Optional[bytes] = None,
        accept_unsigned_telemetry: bool = True,
        max_peers: int = 1024,
        *,
        link_id: int = 0,
        clock: Callable[[], float] = time.time,
        max_stream_age_s: Optional[float] = 60.0,
        max_streams: int = MAX_STREAMS,
    ) -> None:
        if not 1 <= sysid <= 255:
            raise ValueError(f"sysid must be in 1..255, got {sysid}")
        if not 0 <= compid <= 255:
            raise ValueError(f"compid must be in 0..255, got {compid}")
        if not 0 <= link_id <= 255:
            raise ValueError(f"link_id must be in 0..255, got {link_id}")
        if max_peers < 1:
            raise ValueError(f"max_peers must be at least 1, got {max_peers}")
        if max_streams < 1:
            raise ValueError(f"max_streams must be at least 1, got {max_streams}")
        if signing_key is not None and len(signing_key) != 32:
            raise ValueError(f"signing_key must be 32 bytes, got {len(signing_key)}")
        self.sysid = sysid
        self.compid = compid
        self.accept_unsigned_telemetry = accept_unsigned_telemetry
        self.max_peers = max_peers
        self.max_streams = max_streams
        self.drops: Counter[str] = Counter()
        self.decoded: Counter[str] = Counter()
        self.encoded: Counter[str] = Counter()
        self._key = bytes(signing_key) if signing_key is not None else None
        self._clock = clock
        self._max_stream_age_ticks = (
            None if max_stream_age_s is None else int(max_stream_age_s * SIGNING_TICKS_PER_S)
        )
        self._peers: OrderedDict[object, _Peer] = OrderedDict()
        self._stream_timestamps: OrderedDict[tuple[int, int, int], int] = OrderedDict()
        self._errors = LogLimiter(logger)
        # One pymavlink object packs (seq, signing state); one without a key decodes payloads.
        self._packer = _dialect.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self._decoder = _dialect.MAVLink(None)
        if self._key is not None:
            signing = self._packer.signing
            signing.secret_key = self._key
            signing.link_id = link_id
            signing.sign_outgoing = True
            signing.timestamp = self._now_ticks()
        self._converters = {
            MSG_HEARTBEAT: self._heartbeat,
            MSG_GLOBAL_POSITION_INT: self._position,
            MSG_QUEUE_STATUS: self._queue,
            MSG_ROUTE_ATTACK_NOTICE: self._notice,
            MSG_ROUTE_FLOW: self._flow,
            MSG_ROUTE_NEXT_HOP: self._next_hop,
            MSG_ROUTE_ATTACK_ACK: self._ack,
        }

    # ------------------------------------------------------------------ properties

    @property
    def signing(self) -> bool:
        """True when the codec has a signing key."""
        return self._key is not None

    @property
    def peer_count(self) -> int:
        """Number of peer addresses currently tracked (at most ``max_peers``)."""
        return len(self._peers)

    @property
    def stream_count(self) -> int:
        """Number of signing streams whose last timestamp is kept (at most ``max_streams``)."""
        return len(self._stream_timestamps)

    def signing_state(self) -> dict:
        """Our signing timestamp and every stream's last one, as plain JSON-able data.

        Returns ``{"timestamp": int, "streams": [[sysid, compid, link_id, timestamp], ...]}``
        (least recently updated stream first); empty streams without a key.
        """
        streams = [[*stream, ts] for stream, ts in self._stream_timestamps.items()]
        return {"timestamp": self._packer.signing.timestamp if self._key else 0, "streams": streams}

    def restore_signing_state(self, state: dict) -> None:
        """Load :meth:`signing_state` output saved before a restart.

        A stream keeps the newer of its saved and current timestamps; our own timestamp never
        goes back. Malformed entries raise ValueError before anything is loaded (the caller
        treats the state as corrupt).
        """
        entries = [tuple(int(v) for v in entry) for entry in state.get("streams", ())]
        if any(len(entry) != 4 for entry in entries):
            raise ValueError("signing state: a stream is not [sysid, compid, link_id, timestamp]")
        timestamp_now = int(state.get("timestamp", 0))
        for sysid, compid, link_id, timestamp in entries:
            stream = (sysid, compid, link_id)
            self._stream_timestamps[stream] = max(timestamp, self._stream_timestamps.get(stream, 0))
            self._stream_timestamps.move_to_end(stream)
        while len(self._stream_timestamps) > self.max_streams:
            self._stream_timestamps.popitem(last=False)
        if self._key is not None:
            signing = self._packer.signing
            signing.timestamp = max(signing.timestamp, timestamp_now)

    # ------------------------------------------------------------------ receiving

    def receive(self, datagram: bytes, peer: object) -> list[IncomingEvent]:
        """Decode one datagram from ``peer`` into events.

        Never raises: every frame is either returned as an event or counted in
        :attr:`drops` (a :class:`Refused` is both). Intact frames after a corrupt one in
        the same datagram are still decoded.

        Parameters
        ----------
        datagram : bytes
            Raw bytes as received: zero or more MAVLink 1/2 packets, possibly cut.
        peer : hashable
            The sender's address, e.g. ``("127.0.0.1", 14551)``; keys the reassembly state.

        Returns
        -------
        list
            Incoming events, in packet order.
        """
        events: list[IncomingEvent] = []
        try:
            data = bytes(datagram)
            state = self._peers.get(peer)
            if state is None:
                state = self._add_peer(peer)
            else:
                self._peers.move_to_end(peer)
            if state.pending:
                data = self._join_fragment(state, data)
            state.pending = self._parse(data, events)
        except Exception:  # noqa: BLE001 - a datagram must never crash the caller
            self.drops["handler_error"] += 1
            self._errors.log(logging.ERROR, "datagram", self._clock(),
                             "internal error handling a datagram from %s", peer, exc_info=True)
        return events

    def flush(self, peer: object = None) -> None:
        """Count the fragments still waiting for a continuation as ``truncated``.

        Parameters
        ----------
        peer : hashable or None
            Only this peer's fragment; all peers' when None. Call at the end of a log or
            before discarding the codec.
        """
        states = self._peers.values() if peer is None else [self._peers.get(peer, _Peer())]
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
        if data and data[0] in (STX_V1, STX_V2) and self._valid_frame_at(data, 0):
            self._drop("truncated", "fragment not continued")
            return data
        return fragment + data

    def _valid_frame_at(self, data: bytes, i: int) -> bool:
        """True when a complete frame with a good CRC (or a plausible unknown one) starts at i."""
        flen = _frame_length(data, i)
        if flen <= 0 or i + flen > len(data):
            return False
        crc_extra = _CRC_EXTRA.get(_frame_msgid(data, i))
        if crc_extra is None:
            end = i + flen
            return end == len(data) or data[end] in (STX_V1, STX_V2)
        return _crc_ok(data, i, flen, crc_extra)

    def _parse(self, data: bytes, events: list) -> bytes:
        """Decode every frame of ``data`` into ``events``; return a trailing fragment.

        Counting: the bytes between two good frames that fail to parse count as one drop,
        under the reason of the first failure (a corrupt packet often shows fake frame
        headers inside it). ``inside_until`` ends the claimed extent of the last failed
        frame: a header found before it is not trusted for an unchecked length.
        """
        n = len(data)
        i = 0
        failing = False  # in a run of failures already counted
        inside_until = 0
        while i < n:
            stx = data[i]
            # Fast path: a complete unsigned MAVLink 2 GLOBAL_POSITION_INT.
            if (
                stx == STX_V2
                and n - i >= HEADER_LEN_V2 + 2
                and data[i + 2] == 0
                and data[i + 7 : i + 10] == _GPI_MSGID_BYTES
                and i + HEADER_LEN_V2 + 2 + data[i + 1] <= n
            ):
                end = i + HEADER_LEN_V2 + 2 + data[i + 1]
                crc_end = end - 2
                if data[crc_end] | (data[crc_end + 1] << 8) != x25crc(data[i + 1 : crc_end] + _GPI_CRC_EXTRA_BYTE):
                    if not failing:
                        self._drop("bad_crc", "msgid 33", data[i + 5])
                        failing = True
                    inside_until = max(inside_until, end)
                    i = _next_stx(data, i + 1)
                    continue
                failing = False
                if self._key is not None and not self.accept_unsigned_telemetry:
                    self._drop("unsigned", "msgid 33", data[i + 5])
                else:
                    payload = data[i + 10 : crc_end]
                    if len(payload) != 28:
                        payload = (payload + bytes(28))[:28]
                    event = _position_event(data[i + 5], data[i + 6], _GPI_PAYLOAD.unpack(payload))
                    if event is None:
                        self._drop("impossible_value", "msgid 33", data[i + 5])
                    else:
                        events.append(event)
                        self.decoded["GLOBAL_POSITION_INT"] += 1
                i = end
                continue
            # Anything else: find the frame, check it, then decode it with pymavlink.
            if stx != STX_V2 and stx != STX_V1:
                j = _next_stx(data, i + 1)
                if not failing:
                    self._drop("not_mavlink", f"{j - i} bytes")
                    failing = True
                i = j
                continue
            flen = _frame_length(data, i)
            if flen < 0:
                if not failing:
                    self._drop("not_mavlink", "invalid incompat flags")
                    failing = True
                i = _next_stx(data, i + 1)
                continue
            end = i + flen
            if flen == 0 or end > n:
                j = self._next_valid_frame(data, i + 1)
                if j >= n:  # a fragment at the tail: keep it unless it lies in a failed frame
                    return data[i:] if i >= inside_until else b""
                if not failing:
                    self._drop("truncated", "frame cut by the next one")
                    failing = True
                i = j
                continue
            msgid = _frame_msgid(data, i)
            crc_extra = _CRC_EXTRA.get(msgid)
            if crc_extra is None:
                # We cannot check an unknown message's CRC. Trust its length only outside a
                # failed frame, at a frame boundary, and when no frame we can check starts
                # inside it (else it is a fake header in garbage or in a payload).
                inner = _next_known_frame(data, i + 1, end)
                if i >= inside_until and inner < 0 and (end == n or data[end] in (STX_V1, STX_V2)):
                    failing = False
                    self._drop("unknown_message", f"msgid {msgid}")
                    i = end
                else:
                    if not failing:
                        self._drop("not_mavlink", f"unknown msgid {msgid} without a frame boundary")
                        failing = True
                    i = inner if inner >= 0 else _next_stx(data, i + 1)
                continue
            if not _crc_ok(data, i, flen, crc_extra):
                if not failing:
                    self._drop("bad_crc", f"msgid {msgid}", data[i + (5 if stx == STX_V2 else 3)])
                    failing = True
                inside_until = max(inside_until, end)
                i = _next_stx(data, i + 1)
                continue
            failing = False
            try:
                self._handle_frame(data[i:end], msgid, events)
            except Exception:  # noqa: BLE001 - one bad frame must not lose the others
                self.drops["handler_error"] += 1
                self._errors.log(logging.ERROR, msgid, self._clock(),
                                 "internal error handling msgid %d from sysid %d", msgid,
                                 data[i + (5 if stx == STX_V2 else 3)], exc_info=True)
            i = end
        return b""

    def _next_valid_frame(self, data: bytes, start: int) -> int:
        """Index of the first valid complete frame at or after ``start``, or ``len(data)``."""
        n = len(data)
        j = _next_stx(data, start)
        while j < n and not self._valid_frame_at(data, j):
            j = _next_stx(data, j + 1)
        return j

    def _handle_frame(self, frame: bytes, msgid: int, events: list) -> None:
        """Apply the signing policy to one CRC-valid frame and convert it to an event."""
        if frame[0] == STX_V2:
            sysid, compid = frame[5], frame[6]
            is_signed = bool(frame[2] & IFLAG_SIGNED)
        else:
            sysid, compid = frame[3], frame[4]
            is_signed = False
        converter = self._converters.get(msgid)
        if converter is None:
            self._drop("unhandled_message", f"msgid {msgid}", sysid)
            return
        verified = False
        if self._key is not None:
            refusal = self._verify(frame, sysid, compid) if is_signed else "unsigned"
            verified = refusal is None
            if refusal is not None:
                if msgid in SECURED_MSGIDS:
                    events.append(self._refused(frame, msgid, sysid, compid, refusal))
                    self._drop(refusal, f"msgid {msgid}", sysid)
                    return
                if refusal != "unsigned" or not self.accept_unsigned_telemetry:
                    self._drop(refusal, f"msgid {msgid}", sysid)
                    return
        message = self._decoder.decode(bytearray(frame))
        event = converter(message, sysid, compid, verified)
        if event is None:
            self._drop("impossible_value", f"msgid {msgid}", sysid)
            return
        events.append(event)
        self.decoded[message.msgname] += 1

    def _refused(self, frame: bytes, msgid: int, sysid: int, compid: int, reason: str) -> Refused:
        """Build the Refused event, echoing a notice's seq and attacked_system."""
        if msgid != MSG_ROUTE_ATTACK_NOTICE:
            return Refused(sysid, compid, msgid, reason)
        notice = self._decoder.decode(bytearray(frame))
        return Refused(sysid, compid, msgid, reason, seq=notice.seq, attacked_system=notice.attacked_system)

    def _verify(self, frame: bytes, sysid: int, compid: int) -> Optional[str]:
        """Check a signed frame; return None when accepted, else the drop reason.

        The signature is checked first and the stream timestamp is recorded only for a
        good signature, so forged packets cannot lock a stream out.
        """
        link_id = frame[-13]
        timestamp = int.from_bytes(frame[-12:-6], "little")
        expected = hashlib.sha256(self._key + frame[:-6]).digest()[:6]
        if not hmac.compare_digest(expected, frame[-6:]):
            return "bad_signature"
        stream = (sysid, compid, link_id)
        last = self._stream_timestamps.get(stream)
        if last is None:
            max_age = self._max_stream_age_ticks
            if max_age is not None and timestamp + max_age < self._now_ticks():
                return "replayed"
        elif timestamp <= last:
            return "replayed"
        streams = self._stream_timestamps
        streams[stream] = timestamp
        streams.move_to_end(stream)
        if len(streams) > self.max_streams:
            streams.popitem(last=False)
        signing = self._packer.signing
        if timestamp > signing.timestamp:  # the spec: our clock never lags a good peer's
            signing.timestamp = timestamp
        return None

    def _now_ticks(self) -> int:
        """The clock as a MAVLink signing timestamp (10 us units since 2015-01-01)."""
        return int((self._clock() - SIGNING_EPOCH_UNIX_S) * SIGNING_TICKS_PER_S)

    def _drop(self, reason: str, detail: str, sysid: Optional[int] = None) -> None:
        """Count a drop, and log it at debug level naming the message id and sysid."""
        self.drops[reason] += 1
        if logger.isEnabledFor(logging.DEBUG):
            who = "" if sysid is None else f" from sysid {sysid}"
            logger.debug("dropped (%s): %s%s", reason, detail, who)

    # ------------------------------------------------------------------ payload -> event
    # Each converter returns None for an impossible value (counted by the caller).

    @staticmethod
    def _heartbeat(m, sysid: int, compid: int, verified: bool) -> Optional[Heartbeat]:
        if sysid == 0:
            return None
        return Heartbeat(sysid, compid, m.type, m.autopilot, m.base_mode, m.custom_mode, m.system_status, m.mavlink_version)

    def _position(self, m, sysid: int, compid: int, verified: bool) -> Optional[PositionReport]:
        fields = (m.time_boot_ms, m.lat, m.lon, m.alt, m.relative_alt, m.vx, m.vy, m.vz, m.hdg)
        return _position_event(sysid, compid, fields)

    @staticmethod
    def _queue(m, sysid: int, compid: int, verified: bool) -> Optional[QueueReport]:
        if not 1 <= sysid <= 254:
            return None
        return QueueReport(sysid, compid, m.queued_packets, m.packet_bytes)

    @staticmethod
    def _notice(m, sysid: int, compid: int, verified: bool) -> Optional[AttackNotice]:
        if sysid == 0 or not 1 <= m.attacked_system <= 254 or m.state not in (0, 1):
            return None
        return AttackNotice(sysid, compid, m.time_usec, m.seq, m.attacked_system, m.state, verified)

    @staticmethod
    def _flow(m, sysid: int, compid: int, verified: bool) -> Optional[FlowRequest]:
        if sysid == 0 or not 1 <= m.source <= 254 or not 1 <= m.destination <= 254 or m.action not in (0, 1):
            return None
        return FlowRequest(sysid, compid, m.source, m.destination, m.action, verified)

    @staticmethod
    def _next_hop(m, sysid: int, compid: int, verified: bool) -> Optional[RouteNextHop]:
        if sysid == 0 or not 1 <= m.target_system <= 254 or not 1 <= m.destination <= 254 or m.next_hop == 255:
            return None
        return RouteNextHop(
            sysid, compid, m.time_usec, m.route_version, m.est_delay_us, m.target_system,
            m.target_component, m.destination, m.next_hop, m.hops_to_go, m.flags, verified,
        )  # fmt: skip

    @staticmethod
    def _ack(m, sysid: int, compid: int, verified: bool) -> Optional[AttackAck]:
        if sysid == 0:
            return None
        return AttackAck(0, m.seq, m.attacked_system, m.result, sysid=sysid, compid=compid, signed=verified)

    # ------------------------------------------------------------------ encoding

    def encode(self, event: OutgoingEvent) -> bytes:
        """Encode an outgoing event as one MAVLink 2 packet from our sysid/compid.

        The sequence number increments per packet; with a key the packet is signed.

        Parameters
        ----------
        event : RouteUpdate, AttackAck, Heartbeat, PositionReport, QueueReport, AttackNotice or FlowRequest
            For the report-like events (which carry ``sysid``/``compid``), those must be
            ours: a codec speaks for one system.

        Returns
        -------
        bytes
            The packet, ready for one datagram (or to concatenate with others).

        Raises
        ------
        TypeError
            For an object that is not an encodable event.
        ValueError
            For a field that does not fit its wire type, or a report whose sysid/compid is
            not ours; the message names the message, its id and the field.
        """
        build = _ENCODERS.get(type(event))
        if build is None:
            raise TypeError(f"cannot encode {type(event).__name__}: not an outgoing mavroute event")
        message = build(event)
        who = self._who(event)
        sender = (getattr(event, "sysid", None), getattr(event, "compid", None))
        if not isinstance(event, AttackAck) and sender != (None, None) and sender != (self.sysid, self.compid):
            raise ValueError(
                f"cannot encode {message.msgname} ({message.id}) from sysid {sender[0]} compid {sender[1]}: "
                f"this codec is sysid {self.sysid} compid {self.compid}"
            )
        _check_field_ranges(message, who)
        if self._key is not None:
            signing = self._packer.signing
            signing.timestamp = max(signing.timestamp, self._now_ticks())
        packet = message.pack(self._packer)
        self._packer.seq = (self._packer.seq + 1) & 0xFF
        self.encoded[message.msgname] += 1
        return packet

    def _who(self, event: OutgoingEvent) -> str:
        """How an encode error names the packet's parties."""
        target = getattr(event, "target_system", None)
        return f"for target_system {target}" if target is not None else f"from sysid {self.sysid}"


def _check_field_ranges(message, who: str) -> None:
    """Raise ValueError naming the message, id and field when a value does not fit its type."""
    for name, ftype in zip(message.fieldnames, message.fieldtypes):
        value = getattr(message, name)
        low, high = _TYPE_RANGES[ftype]
        if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
            raise ValueError(
                f"cannot encode {message.msgname} (msgid {message.id}) {who}: "
                f"{name}={value!r} is not a {ftype} ({low}..{high})"
            )


_ENCODERS: dict[type, Callable[..., object]] = {
    RouteUpdate: lambda e: _dialect.MAVLink_route_next_hop_message(
        e.time_usec, e.route_version, e.est_delay_us, e.target_system, e.target_component,
        e.destination, e.next_hop, e.hops_to_go, e.flags,
    ),  # fmt: skip
    AttackAck: lambda e: _dialect.MAVLink_route_attack_ack_message(e.seq, e.attacked_system, e.result),
    Heartbeat: lambda e: _dialect.MAVLink_heartbeat_message(
        e.type, e.autopilot, e.base_mode, e.custom_mode, e.system_status, e.mavlink_version
    ),
    PositionReport: lambda e: _dialect.MAVLink_global_position_int_message(
        e.time_boot_ms, e.lat_e7, e.lon_e7, e.alt_mm, e.relative_alt_mm, e.vx_cms, e.vy_cms, e.vz_cms, e.hdg_cdeg
    ),
    QueueReport: lambda e: _dialect.MAVLink_queue_status_message(e.queued_packets, e.packet_bytes),
    AttackNotice: lambda e: _dialect.MAVLink_route_attack_notice_message(e.time_usec, e.seq, e.attacked_system, e.state),
    FlowRequest: lambda e: _dialect.MAVLink_route_flow_message(e.source, e.destination, e.action),
}
