"""Sans-IO MAVLink codec: datagram bytes <-> typed events, with signing and drop counters.

Like h11, the :class:`Codec` never touches a socket or an event loop. The caller feeds it
datagrams with :meth:`Codec.receive` and gets :mod:`~mavroute.link.events` back; it hands
outgoing events to :meth:`Codec.encode` and gets packet bytes back.

This module is the hub; the work is done by three private modules:

* :mod:`~mavroute.link._framing`: find frames (MAVLink 1 ``0xFE``, MAVLink 2 ``0xFD``), check
  their CRC with the message's CRC extra, resynchronise after a corrupt frame (so every intact
  packet of a datagram is found), join a frame cut across two datagrams of one peer; in time
  linear in the datagram's length.
* :mod:`~mavroute.link._signing`: the key file, MAVLink 2 signature checks, the bounded table
  of signing streams and our own timestamp (https://mavlink.io/en/guide/message_signing.html).
* :mod:`~mavroute.link._messages`: the table with one row per message (event class, decoder,
  encoder, whether it must be signed, plausibility rules).

With a key, ROUTE_ATTACK_NOTICE and ROUTE_FLOW must be correctly signed; otherwise a
:class:`~mavroute.link.events.Refused` is returned so the service can answer REJECTED.
ROUTE_HOP_REPORT must be signed too (an unsigned one is dropped); other telemetry may be
unsigned unless ``accept_unsigned_telemetry`` is False.
:meth:`Codec.signing_state` and :meth:`Codec.restore_signing_state` carry the stream table and
our own timestamp across a restart, so a restart does not reopen a replay window.

Drop reasons (keys of :attr:`Codec.drops`): see :data:`DROP_REASONS`.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from typing import Callable, Optional

from . import dialect as _dialect
from ..logutil import LogLimiter
from ._framing import Framer, x25crc
from ._messages import (BY_MSGID, BY_OUTGOING, CRC_EXTRAS, V1_LENGTHS, message_of, refused,
                        uav_may_sign)
from ._signing import (
    MAX_FUTURE_S,
    MAX_STREAMS,
    MAX_TIMESTAMP,
    SIGNING_EPOCH_UNIX_S,
    SIGNING_TICKS_PER_S,
    Signing,
    SigningKeys,
    load_signing_key,
    load_signing_keys,
)
from .events import AttackAck, IncomingEvent, OutgoingEvent, Refused

__all__ = [
    "DROP_REASONS", "MAX_FUTURE_S", "MAX_STREAMS", "MAX_TIMESTAMP", "SIGNING_EPOCH_UNIX_S",
    "SIGNING_TICKS_PER_S", "SECURED_MSGIDS",
    "Codec", "SigningKeys", "is_secured_datagram", "load_signing_key", "load_signing_keys",
    "x25crc",
]  # fmt: skip

logger = logging.getLogger(__name__)

#: Every reason the codec counts in :attr:`Codec.drops`.
DROP_REASONS = (
    "bad_crc",  # a frame whose checksum does not match (after CRC extra)
    "bad_length",  # a MAVLink 1 frame whose length its message cannot have (no CRC computed)
    "truncated",  # a frame cut short (end of datagram, fragment never completed)
    "unknown_message",  # a message id this dialect does not define
    "unhandled_message",  # defined by the dialect (e.g. AUTOPILOT_VERSION) but not an event
    "bad_signature",  # signed, but not with our key
    "unsigned",  # unsigned where a signature is required
    "replayed",  # signature timestamp not newer than its stream's last (or too old)
    "signature_future",  # signature timestamp too far ahead of our clock (max_future_s)
    "signature_ahead",  # further ahead of our clock than its stream's saved lead (not saved yet)
    "uav_key",  # a notice, or a flow not from its signer, signed with a UAV's own key
    "impossible_value",  # a field outside its physical or id range
    "not_mavlink",  # bytes that do not form a MAVLink frame
    "handler_error",  # an internal error while handling a datagram (a bug; logged)
)

#: Messages that must be correctly signed when the codec has a key.
SECURED_MSGIDS = frozenset(row.msgid for row in BY_MSGID.values() if row.secured)


def is_secured_datagram(datagram: bytes) -> bool:
    """True when a datagram starts with a MAVLink 2 frame of a secured message (a notice, a
    flow), read from the header alone: the transport's cheap pre-classification, so those
    are handled ahead of telemetry. Nothing is verified here; the codec still checks all.

    Examples
    --------
    >>> from mavroute.link.events import AttackNotice, QueueReport
    >>> gcs = Codec(250, 190)
    >>> is_secured_datagram(gcs.encode(AttackNotice(250, 190, 0, 1, 3, 1)))
    True
    >>> is_secured_datagram(gcs.encode(QueueReport(250, 190, 3, 512))), is_secured_datagram(b"")
    (False, False)
    """
    return (len(datagram) >= 10 and datagram[0] == 0xFD
            and (datagram[7] | datagram[8] << 8 | datagram[9] << 16) in SECURED_MSGIDS)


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
        ``unsigned``. ROUTE_HOP_REPORT must be signed whenever there is a key. Signed
        telemetry is always verified. Ignored without a key.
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
    max_future_s : float
        A signed packet whose timestamp is further than this ahead of ``clock`` is refused
        as ``signature_future``; our own signing timestamp never runs further ahead either,
        and it saturates at 2**48 - 1 instead of wrapping.
    signing_keys : mapping or None
        Per-UAV keys, sysid -> 32-byte key (:func:`load_signing_keys`; needs ``signing_key``,
        which stays every other sysid's key: the ground side's). A sysid here must sign
        everything it sends with its own key (unsigned telemetry from it is dropped, and
        another key is a ``bad_signature``); its key may sign a ROUTE_FLOW whose source it is,
        never a notice (refused as ``uav_key``); what we send it is signed with its key.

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
    >>> from mavroute.link.events import QueueReport
    >>> uav = Codec(sysid=3, compid=1)
    >>> service = Codec(sysid=245, compid=191)
    >>> packet = uav.encode(QueueReport(3, 1, queued_packets=4, packet_bytes=512))
    >>> service.receive(packet, ("127.0.0.1", 14551))
    [QueueReport(sysid=3, compid=1, queued_packets=4, packet_bytes=512, queued_work_us=0)]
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
        max_future_s: float = MAX_FUTURE_S,
        signing_keys=None,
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
        if signing_keys and signing_key is None:
            raise ValueError("signing_keys needs signing_key (the key of every other sysid)")
        for keyed, key in (signing_keys or {}).items():
            if not 1 <= keyed <= 255 or len(key) != 32:
                raise ValueError(f"signing_keys: sysid {keyed} must be in 1..255 with a "
                                 f"32-byte key")
        self.sysid = sysid
        self.compid = compid
        self.accept_unsigned_telemetry = accept_unsigned_telemetry
        self.drops: Counter[str] = Counter()
        self.encoded: Counter[str] = Counter()
        self._clock = clock
        self._errors = LogLimiter(logger)
        self._framer = Framer(CRC_EXTRAS, max_peers, self._drop, V1_LENGTHS)
        # One pymavlink object packs outgoing messages (seq, signing); it never parses.
        self._packer = _dialect.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self._signing = Signing(None if signing_key is None else bytes(signing_key), self._packer.signing,
                                link_id, clock, max_stream_age_s, max_streams, max_future_s,
                                signing_keys)
        # msgid -> the row's decoder (one dict lookup per frame).
        self._converters = {msgid: row.decoder() for msgid, row in BY_MSGID.items()}
        self._names = {msgid: row.name for msgid, row in BY_MSGID.items()}
        self._decoded = dict.fromkeys(BY_MSGID, 0)  # msgid -> count: a plain dict is the cheapest

    # ------------------------------------------------------------------ properties

    @property
    def max_peers(self) -> int:
        """Most peer addresses whose reassembly state is kept (settable)."""
        return self._framer.max_peers

    @max_peers.setter
    def max_peers(self, count: int) -> None:
        self._framer.max_peers = count

    @property
    def max_streams(self) -> int:
        """Most signing streams whose last timestamp is kept (settable)."""
        return self._signing.max_streams

    @max_streams.setter
    def max_streams(self, count: int) -> None:
        self._signing.max_streams = count

    @property
    def decoded(self) -> Counter:
        """Accepted messages by MAVLink message name (a new Counter on each read)."""
        names = self._names
        return Counter({names[msgid]: count for msgid, count in self._decoded.items() if count})

    @property
    def signing(self) -> bool:
        """True when the codec has a signing key."""
        return self._signing.key is not None

    @property
    def peer_count(self) -> int:
        """Number of peer addresses currently tracked (at most ``max_peers``)."""
        return self._framer.peer_count

    @property
    def stream_count(self) -> int:
        """Number of signing streams whose last timestamp is kept (at most ``max_streams``)."""
        return self._signing.stream_count

    def signing_state(self) -> dict:
        """Our signing timestamp and every stream's last one, as plain JSON-able data.

        Returns ``{"timestamp": int, "streams": [[sysid, compid, link_id, timestamp], ...]}``
        (least recently updated stream first); empty streams without a key.
        """
        return self._signing.state()

    @property
    def durable_signing_leads(self) -> bool:
        """With a state directory: a signed packet further ahead of our clock than its
        stream's saved lead is refused (``signature_ahead``) until the lead it needs is saved
        (:meth:`signing_saved`), so that no packet accepted before a crash passes after the
        restart (see :mod:`mavroute.link._signing`)."""
        return self._signing.durable_leads

    @durable_signing_leads.setter
    def durable_signing_leads(self, value: bool) -> None:
        self._signing.durable_leads = bool(value)

    @property
    def signing_lead_version(self) -> int:
        """Grows when a stream needs a larger lead saved: a state change to save."""
        return self._signing.lead_version

    def signing_saved(self, state: dict) -> None:
        """:meth:`signing_state` output is on disk: the leads it holds apply from now."""
        self._signing.saved(state)

    def restore_signing_state(self, state: dict) -> None:
        """Load :meth:`signing_state` output saved before a restart.

        Every value is range-checked first (48-bit timestamps, ids and link ids 0..255, at
        most ``MAX_RESTORED_STREAMS`` streams): a bad one raises ValueError naming the field
        before anything is loaded (the caller treats the state as corrupt). Then the clock
        now, the restart time, is a floor: every stream's last timestamp is raised to it and
        a stream first heard later must be newer, so no packet signed before the restart
        (a capture taken before a crash, after the last save) is accepted after it. A sender
        whose clock lags ours by d seconds is refused for the first d seconds. A saved
        stream timestamp more than ``max_future_s`` ahead is set to the restart time, our own
        is lowered to that bound. A stream
        keeps the newer of its saved and current timestamps; our own timestamp never goes
        back.
        """
        self._signing.restore(state)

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
            frames = self._framer.frames(datagram, peer)
        except Exception:  # noqa: BLE001 - a datagram must never crash the caller
            self.drops["handler_error"] += 1
            self._errors.log(logging.ERROR, "datagram", self._clock(),
                             "internal error handling a datagram from %s", peer, exc_info=True)
            return events
        converters, signing, decoded = self._converters, self._signing, self._decoded
        for frame in frames:
            msgid, sysid, compid, payload, signed = frame
            try:
                decode = converters.get(msgid)
                if decode is None:
                    self._drop("unhandled_message", f"msgid {msgid}", sysid)
                    continue
                verified = False
                if signing.key is not None:
                    verified = self._signature_policy(frame, events)
                    if verified is None:
                        continue
                event = decode(payload, sysid, compid, verified)
                if event is None or event.__class__ is Refused:  # Refused: an impossible notice
                    self._drop("impossible_value", f"msgid {msgid}", sysid)
                    if event is not None:
                        events.append(event)
                    continue
                events.append(event)
                decoded[msgid] += 1
            except Exception:  # noqa: BLE001 - one bad frame must not lose the others
                self.drops["handler_error"] += 1
                self._errors.log(logging.ERROR, msgid, self._clock(),
                                 "internal error handling msgid %d from sysid %d", msgid, sysid, exc_info=True)
        return events

    def flush(self, peer: object = None) -> None:
        """Count the fragments still waiting for a continuation as ``truncated``.

        Parameters
        ----------
        peer : hashable or None
            Only this peer's fragment; all peers' when None. Call at the end of a log or
            before discarding the codec.
        """
        self._framer.flush(peer)

    def _signature_policy(self, frame, events: list) -> Optional[bool]:
        """With a key: True for a verified frame, False for unsigned telemetry we accept, None
        for a refused frame (counted; a secured one also yields a :class:`Refused`)."""
        msgid, sysid, compid, payload, signed = frame
        signing = self._signing
        refusal = "unsigned" if signed is None else signing.verify(signed, sysid, compid)
        row = BY_MSGID[msgid]
        own_key = sysid in signing.keys
        if refusal is None:
            if not (row.secured and own_key) or uav_may_sign(row, payload, sysid):
                return True
            refusal = "uav_key"
        if row.secured:
            events.append(refused(row, sysid, compid, payload, refusal))
        elif refusal == "unsigned" and self.accept_unsigned_telemetry and not row.always_signed \
                and not own_key:
            return False
        self._drop(refusal, f"msgid {msgid}", sysid)
        return None

    def _drop(self, reason: str, detail: str, sysid: Optional[int] = None) -> None:
        """Count a drop, and log it at debug level naming the message id and sysid."""
        self.drops[reason] += 1
        if logger.isEnabledFor(logging.DEBUG):
            who = "" if sysid is None else f" from sysid {sysid}"
            logger.debug("dropped (%s): %s%s", reason, detail, who)

    # ------------------------------------------------------------------ encoding

    def encode(self, event: OutgoingEvent, for_sysid: Optional[int] = None) -> bytes:
        """Encode an outgoing event as one MAVLink 2 packet from our sysid/compid.

        The sequence number increments per packet; with a key the packet is signed, with
        ``signing_keys`` by the key of ``for_sysid`` (None: the event's ``target_system``),
        or ``signing_key`` for a sysid without one of its own.

        Parameters
        ----------
        event : RouteUpdate, AttackAck, Heartbeat, PositionReport, QueueReport, HopReport, AttackNotice or FlowRequest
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
        row = BY_OUTGOING.get(type(event))
        if row is None:
            raise TypeError(f"cannot encode {type(event).__name__}: not an outgoing mavroute event")
        sender = (getattr(event, "sysid", None), getattr(event, "compid", None))
        if not isinstance(event, AttackAck) and sender != (None, None) and sender != (self.sysid, self.compid):
            raise ValueError(
                f"cannot encode {row.name} ({row.msgid}) from sysid {sender[0]} compid {sender[1]}: "
                f"this codec is sysid {self.sysid} compid {self.compid}"
            )
        target = getattr(event, "target_system", None)
        who = f"for target_system {target}" if target is not None else f"from sysid {self.sysid}"
        message = message_of(row, event, who)
        if self._signing.key is not None:
            self._signing.stamp_outgoing(target if for_sysid is None else for_sysid)
        packet = message.pack(self._packer)
        self._packer.seq = (self._packer.seq + 1) & 0xFF
        self.encoded[row.name] += 1
        return packet
