"""Typed events at the MAVLink boundary: plain frozen dataclasses, no pymavlink objects.

The codec (:mod:`mavroute.link.codec`) turns datagrams into the *incoming* events below and
turns *outgoing* events into datagrams. Everything above the link layer (swarm state, the
router, the learners) sees only these classes.

Incoming (decoded by the service):
    :class:`Heartbeat`, :class:`PositionReport`, :class:`GpsReport`, :class:`QueueReport`,
    :class:`HopReport`, :class:`AttackNotice`, :class:`FlowRequest`, and :class:`Refused` for a
    notice or flow refused by signing.
Incoming at the UAV / simulator side:
    :class:`RouteNextHop`, :class:`AttackAck`.
Outgoing (encoded by the codec):
    :class:`RouteUpdate` (ROUTE_NEXT_HOP), :class:`AttackAck`, and for simulators and tests
    :class:`Heartbeat`, :class:`PositionReport`, :class:`GpsReport`, :class:`QueueReport`,
    :class:`HopReport`, :class:`AttackNotice`, :class:`FlowRequest`.

Every class carries its MAVLink message id as the class attribute ``msgid`` (``event.msgid``
or ``type(event).msgid``). :class:`Refused` is the exception: its ``msgid`` is a field, the
id of the refused message, so read ``event.msgid`` there.

``sysid``/``compid`` on an incoming event are the sender's, from the MAVLink header. Every
id is a MAVLink sysid. Units are in the field names (``alt_mm``, ``vx_cms``, ``delay_us``).
The integer constants equal the enums of ``mavroute.xml`` (a test checks that).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Optional, Union

# ROUTE_NEXT_HOP.flags bits (enum MAVROUTE_ROUTE_FLAGS).
FLAG_RECOVERED = 1  #: the route changed because of an attack
FLAG_UNREACHABLE = 2  #: no route; next_hop is 0


MAX_ALTERNATES = 2
"""ROUTE_NEXT_HOP carries next_hop and at most two more (next_hop_2, next_hop_3)."""
WEIGHT_SCALE = 255
"""ROUTE_NEXT_HOP's weights are 255ths of the destination's traffic."""


def split_weights(hops: tuple[int, ...], weights: tuple[int, ...]) -> tuple[int, ...]:
    """The weight of each of ``hops`` (the primary first): ``weights`` when given, else all
    on the primary (a ROUTE_NEXT_HOP without the extension, or with every weight 0).

    >>> split_weights((4, 7), ()), split_weights((4, 7), (55, 200)), split_weights((), ())
    ((255, 0), (55, 200), ())
    """
    if not hops:
        return ()
    if len(weights) == len(hops) and any(weights):
        return tuple(weights)
    return (WEIGHT_SCALE,) + (0,) * (len(hops) - 1)


def route_version_older(version: int, than: int) -> bool:
    """ROUTE_NEXT_HOP's wrap rule: ``version`` is older than ``than`` when it lies behind it
    on the 32-bit circle (RFC 1982 serial numbers): ``0 < (than - version) mod 2^32 < 2^31``.
    A receiver drops an update older than the one it holds; an equal one is accepted. The
    service steps versions by less than 2^31, so a version after 2^32 - 1 (which is 1) is
    newer, not older.

    >>> route_version_older(5, 6), route_version_older(6, 6), route_version_older(0xFFFFFFFF, 1)
    (True, False, True)
    >>> route_version_older(1, 0xFFFFFFFF)
    False
    """
    behind = (than - version) & 0xFFFF_FFFF
    return 0 < behind < 0x8000_0000

# ROUTE_ATTACK_ACK.result (enum MAVROUTE_ACK_RESULT).
ACCEPTED = 0
DUPLICATE = 1
REJECTED = 2  #: unsigned or bad signature while signing is required
UNKNOWN_SYSTEM = 3

NOTICE_RESULTS = ("accepted", "duplicate", "rejected", "unknown", "replayed", "superseded",
                  "impossible")
"""What became of a ROUTE_ATTACK_NOTICE, in the order every report lists them: the router's
counter ``notices_<result>``, the ``result`` label of ``/metrics``, the status line and
``mavroute status``. The first four are the ACK's results; ``replayed`` was dropped
unanswered (an old signature timestamp), ``superseded`` was answered DUPLICATE but not
applied (older than the newest notice about its UAV), and ``impossible`` (a value out of
range) is counted under the result it was answered with too."""

# ROUTE_ATTACK_NOTICE.state (enum MAVROUTE_ATTACK_STATE).
STATE_RESTORED = 0
STATE_ATTACKED = 1

# ROUTE_FLOW.action (enum MAVROUTE_FLOW_ACTION).
ACTION_REMOVE = 0
ACTION_ADD = 1

# Message ids (standard.xml and mavroute.xml).
MSG_HEARTBEAT = 0
MSG_GPS_RAW_INT = 24
MSG_GLOBAL_POSITION_INT = 33
MSG_ROUTE_NEXT_HOP = 61500
MSG_ROUTE_ATTACK_NOTICE = 61501
MSG_ROUTE_ATTACK_ACK = 61502
MSG_ROUTE_FLOW = 61503
MSG_QUEUE_STATUS = 61504
MSG_ROUTE_HOP_REPORT = 61505


@dataclass(frozen=True, slots=True)
class Heartbeat:
    """HEARTBEAT (0): a system is alive. Fields as in minimal.xml."""

    msgid: ClassVar[int] = MSG_HEARTBEAT

    sysid: int
    compid: int
    type: int
    autopilot: int
    base_mode: int = 0
    custom_mode: int = 0
    system_status: int = 0
    mavlink_version: int = 3


@dataclass(frozen=True, slots=True)
class PositionReport:
    """GLOBAL_POSITION_INT (33): a fused position fix.

    ``alt_mm`` is MSL and is what the service uses for z. A fix with
    ``lat_e7 == lon_e7 == 0`` means "no fix yet" (see :attr:`has_fix`).
    """

    msgid: ClassVar[int] = MSG_GLOBAL_POSITION_INT

    sysid: int
    compid: int
    time_boot_ms: int
    lat_e7: int
    lon_e7: int
    alt_mm: int
    relative_alt_mm: int = 0
    vx_cms: int = 0
    vy_cms: int = 0
    vz_cms: int = 0
    hdg_cdeg: int = 65535  # UINT16_MAX: heading unknown

    @property
    def has_fix(self) -> bool:
        """False for the lat = lon = 0 placeholder that autopilots send before a GPS fix."""
        return self.lat_e7 != 0 or self.lon_e7 != 0


UINT16_UNKNOWN = 0xFFFF
UINT32_UNKNOWN = 0xFFFF_FFFF
GPS_FIX_TYPE_2D_FIX = 2
"""GPS_FIX_TYPE_2D_FIX of common.xml: below it (no GPS, no fix) a receiver knows no position."""


@dataclass(frozen=True, slots=True)
class GpsReport:
    """GPS_RAW_INT (24): the receiver's raw fix; the service reads its accuracy only.

    ``h_acc_mm`` (a MAVLink 2 extension: 0 when the sender's message ends before it) is the
    horizontal position uncertainty; ``eph`` is the HDOP x 100 in today's common.xml and was
    the horizontal error in cm in older versions, which is how it is read here when h_acc is
    absent (see :attr:`sigma_m`). UINT16_MAX / UINT32_MAX: unknown.
    """

    msgid: ClassVar[int] = MSG_GPS_RAW_INT

    sysid: int
    compid: int
    time_usec: int
    fix_type: int
    lat_e7: int
    lon_e7: int
    alt_mm: int
    eph: int = UINT16_UNKNOWN
    epv: int = UINT16_UNKNOWN
    vel_cms: int = UINT16_UNKNOWN
    cog_cdeg: int = UINT16_UNKNOWN
    satellites_visible: int = 0xFF
    alt_ellipsoid_mm: int = 0
    h_acc_mm: int = 0
    v_acc_mm: int = 0
    vel_acc_mms: int = 0
    hdg_acc_dege5: int = 0
    yaw_cdeg: int = 0

    @property
    def sigma_m(self) -> Optional[float]:
        """The receiver's horizontal 1-sigma error in metres: h_acc when given, else eph read
        as cm; None when neither is known (0 or UINT*_MAX) or the receiver has no fix.

        >>> GpsReport(1, 1, 0, 3, 0, 0, 0, eph=120, h_acc_mm=850).sigma_m
        0.85
        >>> GpsReport(1, 1, 0, 3, 0, 0, 0, eph=120).sigma_m
        1.2
        >>> GpsReport(1, 1, 0, 3, 0, 0, 0, h_acc_mm=UINT32_UNKNOWN).sigma_m is None
        True
        """
        if self.fix_type < GPS_FIX_TYPE_2D_FIX:
            return None
        if 0 < self.h_acc_mm < UINT32_UNKNOWN:
            return self.h_acc_mm / 1000.0
        if 0 < self.eph < UINT16_UNKNOWN:
            return self.eph / 100.0
        return None


@dataclass(frozen=True, slots=True)
class QueueReport:
    """QUEUE_STATUS (61504): the sender's queue length eta and packet length l_p, and, in the
    MAVLink 2 extension, the airtime of its queue (``queued_work_us``; 0 with a queue: not
    given)."""

    msgid: ClassVar[int] = MSG_QUEUE_STATUS

    sysid: int
    compid: int
    queued_packets: int
    packet_bytes: int
    queued_work_us: int = 0


@dataclass(frozen=True, slots=True)
class HopReport:
    """ROUTE_HOP_REPORT (61505): a measured per-hop delay T_ij of a packet the sender forwarded.

    The sender (UAV i, ``sysid``) forwarded a packet towards ``destination`` through
    ``next_hop`` (UAV j). ``delay_us`` is the measured T_ij, from the packet's enqueue at i to
    its receipt at j; ``lost`` is 1 when the packet was lost on that hop (``delay_us`` is then 0).
    """

    msgid: ClassVar[int] = MSG_ROUTE_HOP_REPORT

    sysid: int
    compid: int
    time_usec: int
    delay_us: int
    destination: int
    next_hop: int
    lost: int = 0


@dataclass(frozen=True, slots=True)
class AttackNotice:
    """ROUTE_ATTACK_NOTICE (61501): ``attacked_system`` was attacked (state 1) or restored (0).

    ``signed`` is True only when the codec verified the MAVLink 2 signature with its key.
    """

    msgid: ClassVar[int] = MSG_ROUTE_ATTACK_NOTICE

    sysid: int
    compid: int
    time_usec: int
    seq: int
    attacked_system: int
    state: int
    signed: bool = False


@dataclass(frozen=True, slots=True)
class FlowRequest:
    """ROUTE_FLOW (61503): add (action 1) or remove (0) the flow source -> destination."""

    msgid: ClassVar[int] = MSG_ROUTE_FLOW

    sysid: int
    compid: int
    source: int
    destination: int
    action: int
    signed: bool = False


@dataclass(frozen=True, slots=True)
class RouteNextHop:
    """ROUTE_NEXT_HOP (61500) as received by a UAV: the sender's route for ``target_system``."""

    msgid: ClassVar[int] = MSG_ROUTE_NEXT_HOP

    sysid: int
    compid: int
    time_usec: int
    route_version: int
    est_delay_us: int
    target_system: int
    target_component: int
    destination: int
    next_hop: int
    hops_to_go: int
    flags: int
    signed: bool = False
    alternates: tuple[int, ...] = ()
    """The extension's further next hops (next_hop_2, next_hop_3 that are not 0)."""
    weights: tuple[int, ...] = ()
    """The split weights of ``(next_hop, *alternates)`` in 255ths; () when the sender sent none
    (all 0 on the wire: every packet goes to ``next_hop``)."""

    @property
    def hops(self) -> tuple[int, ...]:
        """Every next hop, the primary first (none for no route)."""
        return () if self.next_hop == 0 else (self.next_hop, *self.alternates)

    @property
    def split(self) -> tuple[int, ...]:
        """The weight of each of :attr:`hops`, summing to 255 (all on the primary without
        weights)."""
        return split_weights(self.hops, self.weights)


@dataclass(frozen=True, slots=True)
class AttackAck:
    """ROUTE_ATTACK_ACK (61502): the outcome of a notice.

    Outgoing, ``target_system`` names the notice sender the service replies to; it is
    addressing only, not a wire field (the message has seq, attacked_system, result).
    Incoming, ``sysid``/``compid`` are the sender and ``target_system`` is 0 (not on the wire);
    ``signed`` is True only when the codec verified the signature with its key.
    """

    msgid: ClassVar[int] = MSG_ROUTE_ATTACK_ACK

    target_system: int
    seq: int
    attacked_system: int
    result: int
    sysid: int = 0
    compid: int = 0
    signed: bool = False


@dataclass(frozen=True, slots=True)
class RouteUpdate:
    """Outgoing ROUTE_NEXT_HOP (61500): tell ``target_system`` its next hop to ``destination``."""

    msgid: ClassVar[int] = MSG_ROUTE_NEXT_HOP

    target_system: int
    target_component: int
    destination: int
    next_hop: int
    hops_to_go: int
    est_delay_us: int
    route_version: int
    flags: int = 0
    time_usec: int = 0
    alternates: tuple[int, ...] = ()
    """Further next hops (at most :data:`MAX_ALTERNATES`), each strictly closer to the
    destination in the service's cost; the ROUTE_NEXT_HOP extension carries them."""
    weights: tuple[int, ...] = ()
    """Split weights of ``(next_hop, *alternates)``, integers summing to 255; () sends none
    (single path: the wire's extension is all 0, and the packet is today's byte for byte)."""


@dataclass(frozen=True, slots=True)
class Refused:
    """A ROUTE_ATTACK_NOTICE or ROUTE_FLOW refused by signing, so the service can ACK it, or a
    ROUTE_ATTACK_NOTICE with an impossible value.

    ``reason`` is ``"unsigned"``, ``"bad_signature"`` or ``"replayed"`` (the same names as
    the codec's drop counters), or ``"impossible"`` (a notice value out of range, counted as
    ``impossible_value``). ``seq``, ``attacked_system`` and ``state`` are read from the refused
    notice's payload (None for a flow) so the ack can echo them and a replayed copy can be
    matched with the notice it copies.
    """

    sysid: int
    compid: int
    msgid: int
    reason: str
    seq: Optional[int] = None
    attacked_system: Optional[int] = None
    state: Optional[int] = None


#: Everything :meth:`Codec.receive` can return.
IncomingEvent = Union[
    Heartbeat, PositionReport, GpsReport, QueueReport, HopReport, AttackNotice, FlowRequest, RouteNextHop,
    AttackAck, Refused
]
#: Everything :meth:`Codec.encode` accepts.
OutgoingEvent = Union[
    RouteUpdate, AttackAck, Heartbeat, PositionReport, GpsReport, QueueReport, HopReport, AttackNotice,
    FlowRequest
]
