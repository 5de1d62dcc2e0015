"""The message table: one row per MAVLink message the codec turns into an event and back.

Private to :mod:`mavroute.link`; :class:`~mavroute.link.codec.Codec` reads :data:`ROWS`.

A row says everything the codec needs about one message: its id and MAVLink name, the event
class it decodes to, the event class it encodes from, whether it must be signed when the
codec has a key, and the plausibility rules (the sender's sysid range, each field's range,
and a rule across fields if any). Decoding unpacks the payload with the message's ``struct``
(from the mavgen module, in wire order, a trimmed MAVLink 2 payload zero-extended) and
checks the rules; a frame that breaks one is an ``impossible_value`` drop.

Adding a message: write it in ``mavroute.xml`` (and regenerate ``dialect.py`` with
``tools/gen_dialect.py``), add its event class to :mod:`mavroute.link.events`, add one row here.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Optional

from . import _common
from . import dialect as _dialect
from ..ids import MAX_UAV_SYSID
from .events import (
    AttackAck,
    AttackNotice,
    FlowRequest,
    GpsReport,
    Heartbeat,
    HopReport,
    PositionReport,
    QueueReport,
    Refused,
    RouteNextHop,
    RouteUpdate,
    MAX_ALTERNATES,
    WEIGHT_SCALE,
)

#: Any sender; sysid 0 is a broadcast address, never a sender.
ANY_SENDER = (1, 255)
#: A sender that must be a UAV.
UAV_SENDER = (1, MAX_UAV_SYSID)
#: A field that names a UAV.
UAV_ID = (1, MAX_UAV_SYSID)
#: A 0/1 field (a state, an action, a flag).
BIT = (0, 1)

#: The largest believable GPS_RAW_INT.h_acc (1 km); UINT32_MAX (unknown) is taken too.
MAX_H_ACC_MM = 1_000_000
# Physical plausibility of a position fix.
LAT_LIMIT_E7 = 900_000_000
LON_LIMIT_E7 = 1_800_000_000
ALT_MIN_MM = -1_000_000  # -1 km MSL
ALT_MAX_MM = 50_000_000  # +50 km MSL

#: Decodes a payload from ``sysid``/``compid`` (``verified``: the signature checked with our
#: key) into its event, or None when a value is impossible.
Decoder = Callable[[bytes, int, int, bool], Optional[object]]


@dataclass(frozen=True)
class Row:
    """One message of the table.

    Attributes
    ----------
    message : type
        The mavgen message class (``dialect.MAVLink_..._message``): msgid, name, struct, fields.
    event : type
        The event :meth:`Codec.receive` returns for it.
    make : callable
        ``make(sysid, compid, fields, verified)`` builds the event from the fields in the
        XML's order (the rules have passed).
    encode : callable
        ``encode(event)`` gives the fields in the XML's order for the mavgen constructor.
    outgoing : tuple of type
        The event classes :meth:`Codec.encode` turns into this message (default: ``event``).
    secured : bool
        With a key, the message must be correctly signed; otherwise the codec returns a
        :class:`~mavroute.link.events.Refused` so that the service can answer it.
    uav_signs : str or None
        With per-UAV keys, a secured message signed with a UAV's own key is taken only when
        this field names the signer (ROUTE_FLOW's ``source``: a UAV may start and stop its own
        flows); None: only the ground key may sign it (a notice).
    always_signed : bool
        With a key, the message must be signed even where unsigned telemetry is accepted
        (else dropped as ``unsigned``): ROUTE_HOP_REPORT, which only mavroute's own agent
        and simulator send, so they can always sign it, while a stock autopilot's
        telemetry may not be signed.
    sender : (int, int)
        Inclusive range of the sender's sysid.
    ranges : dict
        Field name -> inclusive (low, high).
    rule : callable or None
        ``rule(fields) -> bool``: a plausibility rule across fields.
    fast_decode : callable or None
        A hand-written decoder that replaces the generic one (it must apply the same rules).
    """

    message: type
    event: type
    make: Callable[..., object]
    encode: Callable[[object], tuple]
    outgoing: tuple = ()
    secured: bool = False
    always_signed: bool = False
    uav_signs: Optional[str] = None
    sender: tuple[int, int] = ANY_SENDER
    ranges: dict = field(default_factory=dict)
    rule: Optional[Callable[[list], bool]] = None
    fast_decode: Optional[Callable[["Row"], Decoder]] = None

    def __post_init__(self) -> None:
        if any(self.message.array_lengths):
            raise ValueError(f"{self.name}: array fields need their own decoder")
        unknown = set(self.ranges) - set(self.message.fieldnames)
        if unknown:
            raise ValueError(f"{self.name}: ranges name no field of the message: {sorted(unknown)}")
        if not self.outgoing:
            object.__setattr__(self, "outgoing", (self.event,))

    @property
    def msgid(self) -> int:
        return self.message.id

    @property
    def name(self) -> str:
        return self.message.msgname

    def fields(self, payload: bytes) -> list:
        """The payload's field values in the XML's order, unchecked."""
        unpacker = self.message.unpacker
        size = unpacker.size
        if len(payload) != size:
            payload = (payload + bytes(size))[:size]
        values = unpacker.unpack(payload)
        index = self.message.ordered_fieldnames.index
        return [values[index(name)] for name in self.message.fieldnames]

    def decoder(self) -> Decoder:
        """The row's decoder: :attr:`fast_decode` if given, else the generic one."""
        if self.fast_decode is not None:
            return self.fast_decode(self)
        return _generic_decoder(self)


def _generic_decoder(row: Row) -> Decoder:
    """Unpack with the message's struct, reorder to the XML's order, check the rules, make."""
    unpacker = row.message.unpacker
    unpack, size = unpacker.unpack, unpacker.size
    wire_order = row.message.ordered_fieldnames
    order = [wire_order.index(name) for name in row.message.fieldnames]
    names = row.message.fieldnames
    checks = [(names.index(name), low, high) for name, (low, high) in row.ranges.items()]
    sender_low, sender_high = row.sender
    make, rule = row.make, row.rule

    def decode(payload: bytes, sysid: int, compid: int, verified: bool):
        if not sender_low <= sysid <= sender_high:
            return None
        if len(payload) != size:
            payload = (payload + bytes(size))[:size]
        values = unpack(payload)
        fields = [values[k] for k in order]
        for k, low, high in checks:
            if not low <= fields[k] <= high:
                return None
        if rule is not None and not rule(fields):
            return None
        return make(sysid, compid, fields, verified)

    return decode


_new = object.__new__


def _position_decoder(row: Row) -> Decoder:
    """GLOBAL_POSITION_INT, the common case: one ``struct`` call, no intermediate list.

    The event is built through its slot descriptors, which is twice as fast as the frozen
    dataclass ``__init__`` (one object.__setattr__ per field); a test checks that the two
    agree. The rules are the row's.
    """
    unpacker = row.message.unpacker
    unpack, size = unpacker.unpack, unpacker.size
    assert row.message.ordered_fieldnames == row.message.fieldnames  # wire order == XML order
    sender_low, sender_high = row.sender
    lat_low, lat_high = row.ranges["lat"]
    lon_low, lon_high = row.ranges["lon"]
    alt_low, alt_high = row.ranges["alt"]
    (set_sysid, set_compid, set_time_boot_ms, set_lat_e7, set_lon_e7, set_alt_mm, set_relative_alt_mm,
     set_vx_cms, set_vy_cms, set_vz_cms, set_hdg_cdeg) = (
        getattr(PositionReport, name).__set__ for name in PositionReport.__slots__
    )  # fmt: skip

    def decode(payload: bytes, sysid: int, compid: int, verified: bool) -> Optional[PositionReport]:
        if len(payload) != size:
            payload = (payload + bytes(size))[:size]
        time_boot_ms, lat_e7, lon_e7, alt_mm, relative_alt_mm, vx_cms, vy_cms, vz_cms, hdg_cdeg = unpack(payload)
        if (
            not sender_low <= sysid <= sender_high
            or not lat_low <= lat_e7 <= lat_high
            or not lon_low <= lon_e7 <= lon_high
            or not alt_low <= alt_mm <= alt_high
        ):
            return None
        event = _new(PositionReport)
        set_sysid(event, sysid)
        set_compid(event, compid)
        set_time_boot_ms(event, time_boot_ms)
        set_lat_e7(event, lat_e7)
        set_lon_e7(event, lon_e7)
        set_alt_mm(event, alt_mm)
        set_relative_alt_mm(event, relative_alt_mm)
        set_vx_cms(event, vx_cms)
        set_vy_cms(event, vy_cms)
        set_vz_cms(event, vz_cms)
        set_hdg_cdeg(event, hdg_cdeg)
        return event

    return decode


def _notice_decoder(row: Row) -> Decoder:
    """ROUTE_ATTACK_NOTICE: the generic rules, but an impossible value (attacked_system 0 or
    255, a state other than 0 or 1) gives a :class:`Refused` with reason ``"impossible"``
    instead of nothing, so that the service can answer it (its sender would retry forever);
    the codec still counts it as ``impossible_value``. A sender sysid out of range is dropped."""
    generic = _generic_decoder(row)
    sender_low, sender_high = row.sender

    def decode(payload: bytes, sysid: int, compid: int, verified: bool):
        event = generic(payload, sysid, compid, verified)
        if event is not None or not sender_low <= sysid <= sender_high:
            return event
        return refused(row, sysid, compid, payload, "impossible")

    return decode


def _accuracy_is_believable(fields: list) -> bool:
    """GPS_RAW_INT: h_acc (field 11) at most :data:`MAX_H_ACC_MM`, or 0 / UINT32_MAX
    (absent, unknown)."""
    h_acc_mm = fields[11]
    return h_acc_mm <= MAX_H_ACC_MM or h_acc_mm == 0xFFFF_FFFF


def _delay_is_zero_when_lost(fields: list) -> bool:
    """ROUTE_HOP_REPORT: a lost packet has no delay (fields: time_usec, delay_us, destination,
    next_hop, lost)."""
    _, delay_us, _, _, lost = fields
    return not lost or delay_us == 0


def _next_hops_are_a_split(fields: list) -> bool:
    """ROUTE_NEXT_HOP's extension (fields 9-13: next_hop_weight, next_hop_2, its weight,
    next_hop_3, its weight): the next hops are distinct, not the target, no hop without
    next_hop, no next_hop_3 without next_hop_2, a hop of 0 has weight 0, and the weights sum
    to 0 (none sent) or 255."""
    target, next_hop = fields[3], fields[6]
    w1, h2, w2, h3, w3 = fields[9:14]
    hops = [h for h in (next_hop, h2, h3) if h]
    return bool((next_hop or not (h2 or h3 or w1)) and (h2 or not h3)
            and (h2 or not w2) and (h3 or not w3)
            and len(set(hops)) == len(hops) and target not in hops
            and w1 + w2 + w3 in (0, WEIGHT_SCALE))


def _next_hop_event(sysid: int, compid: int, fields: list, verified: bool) -> RouteNextHop:
    w1, h2, w2, h3, w3 = fields[9:14]
    alternates = tuple(h for h in (h2, h3) if h)
    weights = (w1, w2, w3)[:1 + len(alternates)] if w1 + w2 + w3 else ()
    return RouteNextHop(sysid, compid, *fields[:9], verified, alternates, weights)


def _next_hop_fields(e: RouteUpdate) -> tuple:
    """ROUTE_NEXT_HOP's fields of a RouteUpdate; the extension is all 0 without weights."""
    alternates, weights = tuple(e.alternates), tuple(e.weights)
    if len(alternates) > MAX_ALTERNATES:
        raise ValueError(f"ROUTE_NEXT_HOP carries at most {MAX_ALTERNATES} alternates, got "
                         f"{alternates} for target_system {e.target_system}")
    if weights and (len(weights) != 1 + len(alternates) or sum(weights) != WEIGHT_SCALE):
        raise ValueError(f"ROUTE_NEXT_HOP weights {weights} for target_system "
                         f"{e.target_system} are not one per next hop summing to {WEIGHT_SCALE}")
    hops = list(alternates) + [0] * (MAX_ALTERNATES - len(alternates))
    w = list(weights) + [0] * (1 + MAX_ALTERNATES - len(weights))
    return (e.time_usec, e.route_version, e.est_delay_us, e.target_system, e.target_component,
            e.destination, e.next_hop, e.hops_to_go, e.flags, w[0], hops[0], w[1], hops[1], w[2])


#: The table. The order is documentation only.
ROWS: tuple[Row, ...] = (
    Row(_dialect.MAVLink_heartbeat_message, Heartbeat,
        make=lambda s, c, f, v: Heartbeat(s, c, *f),
        encode=lambda e: (e.type, e.autopilot, e.base_mode, e.custom_mode, e.system_status, e.mavlink_version)),
    Row(_dialect.MAVLink_global_position_int_message, PositionReport,
        make=lambda s, c, f, v: PositionReport(s, c, *f),
        encode=lambda e: (e.time_boot_ms, e.lat_e7, e.lon_e7, e.alt_mm, e.relative_alt_mm,
                          e.vx_cms, e.vy_cms, e.vz_cms, e.hdg_cdeg),
        sender=UAV_SENDER,
        ranges={"lat": (-LAT_LIMIT_E7, LAT_LIMIT_E7), "lon": (-LON_LIMIT_E7, LON_LIMIT_E7),
                "alt": (ALT_MIN_MM, ALT_MAX_MM)},
        fast_decode=_position_decoder),
    Row(_common.MAVLink_gps_raw_int_message, GpsReport,
        make=lambda s, c, f, v: GpsReport(s, c, *f),
        encode=lambda e: (e.time_usec, e.fix_type, e.lat_e7, e.lon_e7, e.alt_mm, e.eph, e.epv,
                          e.vel_cms, e.cog_cdeg, e.satellites_visible, e.alt_ellipsoid_mm,
                          e.h_acc_mm, e.v_acc_mm, e.vel_acc_mms, e.hdg_acc_dege5, e.yaw_cdeg),
        sender=UAV_SENDER,
        ranges={"lat": (-LAT_LIMIT_E7, LAT_LIMIT_E7), "lon": (-LON_LIMIT_E7, LON_LIMIT_E7)},
        rule=_accuracy_is_believable),
    Row(_dialect.MAVLink_queue_status_message, QueueReport,
        make=lambda s, c, f, v: QueueReport(s, c, *f),
        encode=lambda e: (e.queued_packets, e.packet_bytes, e.queued_work_us),
        sender=UAV_SENDER),
    Row(_dialect.MAVLink_route_hop_report_message, HopReport,
        make=lambda s, c, f, v: HopReport(s, c, *f),
        encode=lambda e: (e.time_usec, e.delay_us, e.destination, e.next_hop, e.lost),
        always_signed=True,
        sender=UAV_SENDER,
        ranges={"destination": UAV_ID, "next_hop": UAV_ID, "lost": BIT},
        rule=_delay_is_zero_when_lost),
    Row(_dialect.MAVLink_route_attack_notice_message, AttackNotice,
        make=lambda s, c, f, v: AttackNotice(s, c, *f, v),
        encode=lambda e: (e.time_usec, e.seq, e.attacked_system, e.state),
        secured=True,
        ranges={"attacked_system": UAV_ID, "state": BIT},
        fast_decode=_notice_decoder),
    Row(_dialect.MAVLink_route_flow_message, FlowRequest,
        make=lambda s, c, f, v: FlowRequest(s, c, *f, v),
        encode=lambda e: (e.source, e.destination, e.action),
        secured=True, uav_signs="source",
        ranges={"source": UAV_ID, "destination": UAV_ID, "action": BIT}),
    Row(_dialect.MAVLink_route_next_hop_message, RouteNextHop,
        make=_next_hop_event,
        encode=_next_hop_fields,
        outgoing=(RouteUpdate,),
        ranges={"target_system": UAV_ID, "destination": UAV_ID, "next_hop": (0, MAX_UAV_SYSID),
                "next_hop_2": (0, MAX_UAV_SYSID), "next_hop_3": (0, MAX_UAV_SYSID)},
        rule=_next_hops_are_a_split),
    Row(_dialect.MAVLink_route_attack_ack_message, AttackAck,
        make=lambda s, c, f, v: AttackAck(0, *f, sysid=s, compid=c, signed=v),
        encode=lambda e: (e.seq, e.attacked_system, e.result)),
)  # fmt: skip

#: msgid -> row.
BY_MSGID: dict[int, Row] = {row.msgid: row for row in ROWS}
#: Outgoing event class -> row.
BY_OUTGOING: dict[type, Row] = {cls: row for row in ROWS for cls in row.outgoing}
#: msgid -> class of every message the codec knows: the dialect's and the common.xml ones it
#: reads besides (:mod:`mavroute.link._common`).
KNOWN: dict[int, type] = {**_dialect.mavlink_map, **_common.MESSAGES}
#: msgid -> CRC extra of every message the codec knows (handled or not).
CRC_EXTRAS: dict[int, int] = {msgid: cls.crc_extra for msgid, cls in KNOWN.items()}

_TYPE_BYTES = {"char": 1, "int8_t": 1, "uint8_t": 1, "int16_t": 2, "uint16_t": 2, "int32_t": 4,
               "uint32_t": 4, "float": 4, "int64_t": 8, "uint64_t": 8, "double": 8}


def _crc_extra_of(name: str, fields: list) -> int:
    """mavgen's CRC extra of a message named ``name`` whose CRC covers ``fields`` (type, name,
    array length), in wire order."""
    text = bytearray(f"{name} ".encode())
    for ftype, fname, array_length in fields:
        text += f"{ftype} {fname} ".encode()
        if array_length:
            text.append(array_length)
    crc = _dialect.x25crc(bytes(text)).crc
    return (crc & 0xFF) ^ (crc >> 8)


def base_length(message: type) -> int:
    """Payload bytes of a message's base fields: every field but its extensions.

    The generated class does not mark its extensions, but its CRC extra covers exactly the
    base fields, which come first in wire order: the base is the prefix of the wire-ordered
    fields whose CRC extra is the message's.

    Examples
    --------
    >>> base_length(_dialect.MAVLink_autopilot_version_message)  # without uid2 (18 bytes)
    60
    >>> base_length(_dialect.MAVLink_heartbeat_message)
    9
    """
    types = dict(zip(message.fieldnames, message.fieldtypes))
    wire = [(types[name], name, message.array_lengths[k])
            for k, name in enumerate(message.ordered_fieldnames)]
    size = sum(_TYPE_BYTES[t] * max(1, n) for t, _, n in wire)
    for count in range(len(wire), -1, -1):
        if _crc_extra_of(message.msgname, wire[:count]) == message.crc_extra:
            return size
        if count:
            size -= _TYPE_BYTES[wire[count - 1][0]] * max(1, wire[count - 1][2])
    raise ValueError(f"{message.msgname}: no prefix of its fields gives its CRC extra")


#: msgid -> (base length, full length) of every message a MAVLink 1 frame can carry (msgid <
#: 256). MAVLink 1 has no payload trimming: a sender writes the base fields (the C library)
#: or every field (pymavlink), so a v1 frame of another length is not that message.
V1_LENGTHS: dict[int, tuple[int, int]] = {
    msgid: (base_length(cls), cls.unpacker.size)
    for msgid, cls in KNOWN.items() if msgid < 256}


def uav_may_sign(row: Row, payload: bytes, sysid: int) -> bool:
    """True when a UAV's own key may sign this secured message from ``sysid`` (see
    :attr:`Row.uav_signs`)."""
    if row.uav_signs is None:
        return False
    return dict(zip(row.message.fieldnames, row.fields(payload)))[row.uav_signs] == sysid


def refused(row: Row, sysid: int, compid: int, payload: bytes, reason: str) -> Refused:
    """The :class:`Refused` event for a secured message refused by signing.

    A refused notice echoes its ``seq``, ``attacked_system`` and ``state`` so the ack can.
    """
    if "seq" not in row.message.fieldnames or "attacked_system" not in row.message.fieldnames:
        return Refused(sysid, compid, row.msgid, reason)
    values = dict(zip(row.message.fieldnames, row.fields(payload)))
    return Refused(sysid, compid, row.msgid, reason, seq=values["seq"],
                   attacked_system=values["attacked_system"], state=values.get("state"))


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


def message_of(row: Row, event: object, who: str):
    """The mavgen message for an outgoing event, every field checked against its wire type.

    Raises
    ------
    ValueError
        Naming the message, its id, ``who`` and the field, for a value that does not fit.
    """
    message = row.message(*row.encode(event))
    for name, ftype in zip(message.fieldnames, message.fieldtypes):
        value = getattr(message, name)
        low, high = _TYPE_RANGES[ftype]
        if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
            raise ValueError(
                f"cannot encode {message.msgname} (msgid {message.id}) {who}: "
                f"{name}={value!r} is not a {ftype} ({low}..{high})"
            )
    return message
