"""The agent's MAVLink and route logic, sans-IO: datagrams and the time in, datagrams and
route changes out.

:class:`AgentCore` is one UAV's side of the service:

* **Routes.** Every ROUTE_NEXT_HOP from the service addressed to our sysid updates our
  table, one entry per destination. An older ``route_version`` than the entry's is dropped
  (the dialect's rule); ``next_hop`` 0 or the UNREACHABLE flag removes the route. Each change
  is returned as an :class:`Install` or a :class:`Remove` for the kernel layer. A
  ROUTE_NEXT_HOP whose extension splits the traffic over more than one next hop becomes an
  :class:`Install` with its :attr:`~Install.split` (the hops with a weight). After the
  service was silent for ``service_timeout_s`` the held versions are forgotten (a restarted
  service counts its versions again from 1); the routes stay until it speaks.
* **Telemetry.** HEARTBEAT, GLOBAL_POSITION_INT and QUEUE_STATUS go to the service as our
  sysid. With an autopilot, its GLOBAL_POSITION_INT and QUEUE_STATUS (those of our sysid) are
  relayed as they arrive; our own fixed position and our own measured queue are sent only
  while the autopilot has sent none of that kind for ``autopilot_timeout_s``.
* **Hop reports.** Probe samples (:mod:`mavroute.agent.probe`) become ROUTE_HOP_REPORT, at
  most ``report_hz`` a second (a token bucket of one second's worth); the rest are counted.
* **The service going away.** Nothing changes in the kernel; :meth:`AgentCore.tick` returns
  one note when the service falls silent and one when it speaks again.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

from ..ids import SERVICE_SYSID
from ..link.codec import Codec
from ..link.events import (
    FLAG_UNREACHABLE,
    WEIGHT_SCALE,
    Heartbeat,
    HopReport,
    PositionReport,
    QueueReport,
    RouteNextHop,
    route_version_older,
)

ONBOARD_COMPID = 191
"""MAV_COMP_ID_ONBOARD_COMPUTER: the agent is the UAV's companion computer."""
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_AUTOPILOT_INVALID = 8
MAX_DELAY_US = 0xFFFFFFFF


@dataclass(frozen=True)
class AgentConfig:
    """One agent's settings; see ``mavroute agent --help`` for each."""

    sysid: int
    compid: int = ONBOARD_COMPID
    service_sysid: int = SERVICE_SYSID
    telemetry_hz: float = 2.0
    heartbeat_hz: float = 1.0
    report_hz: float = 4.0
    service_timeout_s: float = 5.0
    autopilot_timeout_s: float = 5.0
    packet_bytes: int = 512
    position: tuple[int, int, int] | None = None
    """Fixed (lat_e7, lon_e7, alt_mm) to report when no autopilot sends one."""
    relative_alt_mm: int = 0
    signing_key: bytes | None = field(default=None, repr=False)
    """The 32-byte key to sign everything with (the service's ``--signing-key``, or this
    UAV's own file of ``--signing-keys``); with it, only signed ROUTE_NEXT_HOP count."""

    def __post_init__(self) -> None:
        if not 1 <= self.sysid <= 254 or self.sysid == self.service_sysid:
            raise ValueError(f"sysid {self.sysid} cannot be a UAV (1..254, not the service's "
                             f"{self.service_sysid})")
        for name in ("telemetry_hz", "heartbeat_hz", "report_hz", "service_timeout_s",
                     "autopilot_timeout_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")


@dataclass(frozen=True, slots=True)
class Install:
    """Route packets for UAV ``destination`` through neighbour ``next_hop``."""

    destination: int
    next_hop: int
    split: tuple[tuple[int, int], ...] = ()
    """Several next hops: every (next hop, weight in 255ths) with a weight, ``next_hop``
    first; () for one next hop."""

    @property
    def hops(self) -> dict[int, int]:
        """{next hop: weight} of every next hop used (255 for a single one)."""
        return dict(self.split) if self.split else {self.next_hop: WEIGHT_SCALE}


@dataclass(frozen=True, slots=True)
class Remove:
    """No route for UAV ``destination`` any more."""

    destination: int


RouteChange = Install | Remove


@dataclass(slots=True)
class Entry:
    next_hop: int
    route_version: int
    flags: int
    split: tuple[tuple[int, int], ...] = ()
    """As :attr:`Install.split`."""

    @property
    def hops(self) -> dict[int, int]:
        return dict(self.split) if self.split else {self.next_hop: WEIGHT_SCALE}


@dataclass
class Tick:
    """What :meth:`AgentCore.tick` returns: datagrams for the service, and notes to log."""

    datagrams: list[bytes] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


class AgentCore:
    """One UAV's agent without I/O: the driver owns the sockets, the clock and the kernel.

    Examples
    --------
    >>> from mavroute.link.events import RouteUpdate
    >>> service = Codec(245, 191)
    >>> agent = AgentCore(AgentConfig(sysid=3, position=(473977419, 85455938, 618000)))
    >>> push = lambda hop, version: service.encode(RouteUpdate(3, 0, 9, hop, 2, 900, version))
    >>> agent.receive_service(push(4, 7), now=1.0)
    [Install(destination=9, next_hop=4, split=())]
    >>> agent.receive_service(push(5, 6), now=1.1)   # older version: dropped
    []
    >>> agent.receive_service(push(0, 8), now=1.2)   # next hop 0: no route
    [Remove(destination=9)]
    """

    def __init__(self, config: AgentConfig, codec: Codec | None = None) -> None:
        self.config = config
        self.codec = codec if codec is not None else Codec(
            config.sysid, config.compid, signing_key=config.signing_key)
        self.routes: dict[int, Entry] = {}
        """The routes we hold (as installed in the kernel), by destination."""
        self.versions: dict[int, int] = {}
        """The newest route_version heard per destination, a removed route's included."""
        self.counts: Counter[str] = Counter()
        """Everything the agent dropped or did, by name (see docs/TESTBED.md)."""
        self._service_heard_s: float | None = None
        self._service_silent = False
        self._started_s: float | None = None
        self._next_telemetry_s = float("-inf")
        self._next_heartbeat_s = float("-inf")
        self._autopilot_position_s = float("-inf")
        self._autopilot_queue_s = float("-inf")
        self._tokens = config.report_hz
        self._tokens_at: float | None = None
        self._boot_s: float | None = None

    # --- the service ---------------------------------------------------------------------

    def receive_service(self, datagram: bytes, now: float) -> list[RouteChange]:
        """Read one datagram from the service; the route changes it makes, in order."""
        changes: list[RouteChange] = []
        for event in self.codec.receive(datagram, "service"):
            if event.sysid != self.config.service_sysid:
                self.counts["foreign_sender"] += 1
                continue
            self._heard(now)
            if not isinstance(event, RouteNextHop):
                continue
            if event.target_system != self.config.sysid:
                self.counts["not_for_us"] += 1
                continue
            if self.codec.signing and not event.signed:  # anyone may send unsigned ones
                self.counts["unsigned_route"] += 1
                continue
            change = self._apply(event)
            if change is not None:
                changes.append(change)
        return changes

    def _apply(self, msg: RouteNextHop) -> RouteChange | None:
        me, dest, hop = self.config.sysid, msg.destination, msg.next_hop
        if not 1 <= dest <= 254 or dest == me or hop == me or hop > 254 or \
                any(h in (me, 0) or h > 254 for h in msg.alternates) or \
                len(set(msg.hops)) < len(msg.hops):
            self.counts["impossible_route"] += 1
            return None
        newest = self.versions.get(dest)
        if newest is not None and route_version_older(msg.route_version, newest):
            self.counts["older_version"] += 1
            return None
        self.counts["route_next_hop"] += 1
        self.versions[dest] = msg.route_version   # kept after a removal too
        old = self.routes.get(dest)
        if hop == 0 or msg.flags & FLAG_UNREACHABLE:
            if old is None:
                return None
            del self.routes[dest]
            return Remove(dest)
        used = tuple((h, w) for h, w in zip(msg.hops, msg.split) if w > 0)
        split = used if len(used) > 1 else ()
        hop = used[0][0] if used else hop
        self.routes[dest] = Entry(hop, msg.route_version, msg.flags, split)
        if old is not None and old.next_hop == hop and old.split == split:
            return None
        return Install(dest, hop, split)

    def _heard(self, now: float) -> None:
        if self._service_silent:
            self.versions.clear()
        self._service_heard_s = now

    def forget(self, destination: int) -> None:
        """The kernel refused our route to ``destination``: drop it, so that the next push
        for it (whatever its next hop) is an :class:`Install` again."""
        self.routes.pop(destination, None)

    def next_hops(self) -> set[int]:
        """The neighbours our routes use (the ones to probe)."""
        return {h for entry in self.routes.values() for h in entry.hops}

    # --- the autopilot -------------------------------------------------------------------

    def receive_autopilot(self, datagram: bytes, peer: object, now: float) -> list[bytes]:
        """Read one datagram from the autopilot; the relayed packets for the service.

        Only GLOBAL_POSITION_INT and QUEUE_STATUS of our own sysid are relayed (as our
        component); the autopilot's other messages are not the service's business.
        """
        out = []
        for event in self.codec.receive(datagram, peer):
            if not isinstance(event, (PositionReport, QueueReport)):
                continue
            if event.sysid != self.config.sysid:
                self.counts["autopilot_foreign_sysid"] += 1
                continue
            if isinstance(event, PositionReport):
                if not event.has_fix:
                    self.counts["autopilot_no_fix"] += 1
                    continue
                self._autopilot_position_s = now
            else:
                self._autopilot_queue_s = now
            self.counts["relayed"] += 1
            out.append(self.codec.encode(_as_ours(event, self.config.compid)))
        return out

    # --- the clock -----------------------------------------------------------------------

    def tick(self, now: float, queue_packets: int | None = None) -> Tick:
        """Telemetry due now, and a note when the service fell silent or spoke again.

        ``queue_packets`` is our queue as the driver measured it (None: not known, no
        QUEUE_STATUS of our own).
        """
        config, out = self.config, Tick()
        if self._started_s is None:
            self._started_s = self._boot_s = now
        if now >= self._next_heartbeat_s:
            self._next_heartbeat_s = now + 1.0 / config.heartbeat_hz
            out.datagrams.append(self.codec.encode(Heartbeat(
                config.sysid, config.compid, MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID)))
        if now >= self._next_telemetry_s:
            self._next_telemetry_s = now + 1.0 / config.telemetry_hz
            boot_ms = round((now - self._boot_s) * 1000) & 0xFFFFFFFF
            if config.position is not None and \
                    now - self._autopilot_position_s >= config.autopilot_timeout_s:
                lat, lon, alt = config.position
                out.datagrams.append(self.codec.encode(PositionReport(
                    config.sysid, config.compid, boot_ms, lat, lon, alt,
                    relative_alt_mm=config.relative_alt_mm)))
            if queue_packets is not None and \
                    now - self._autopilot_queue_s >= config.autopilot_timeout_s:
                out.datagrams.append(self.codec.encode(QueueReport(
                    config.sysid, config.compid, min(max(int(queue_packets), 0), 0xFFFF),
                    config.packet_bytes)))
        last = self._service_heard_s if self._service_heard_s is not None else self._started_s
        silent = now - last >= config.service_timeout_s
        if silent and not self._service_silent:
            self.counts["service_silences"] += 1
            out.notes.append(f"no word from the service for {now - last:.1f} s: keeping "
                             f"{len(self.routes)} routes until it speaks again")
        elif not silent and self._service_silent:
            out.notes.append(f"the service speaks again; holding {len(self.routes)} routes")
        self._service_silent = silent
        return out

    def telemetry_due(self, now: float) -> bool:
        """True when :meth:`tick` at ``now`` sends telemetry (measure the queue for it)."""
        return now >= self._next_telemetry_s

    @property
    def service_silent(self) -> bool:
        return self._service_silent

    # --- hop reports ---------------------------------------------------------------------

    def hop_report(self, next_hop: int, delay_s: float, lost: bool, now: float,
                   time_usec: int) -> bytes | None:
        """ROUTE_HOP_REPORT of one probe sample, or None (rate bound, or the hop is unused).

        The report names the lowest destination whose route uses ``next_hop``.
        """
        destinations = [d for d, e in self.routes.items() if next_hop in e.hops]
        if not destinations:
            self.counts["sample_unused_hop"] += 1
            return None
        if self._tokens_at is not None:
            self._tokens = min(self.config.report_hz,
                               self._tokens + (now - self._tokens_at) * self.config.report_hz)
        self._tokens_at = now
        if self._tokens < 1.0:
            self.counts["hop_unreported"] += 1
            return None
        self._tokens -= 1.0
        self.counts["hop_report"] += 1
        delay_us = 0 if lost else min(max(round(delay_s * 1e6), 0), MAX_DELAY_US)
        return self.codec.encode(HopReport(self.config.sysid, self.config.compid, time_usec,
                                           delay_us, min(destinations), next_hop, int(lost)))


class QueueMeter:
    """Our queue eta as a time average: the backlog sampled every ``period_s``, reported as
    the mean of the samples since the last report, rounded.

    One instantaneous sample under light load is 0 or 1 packet by chance, and 1 doubles a
    hop's (eta + 1) l_p / R: in the testbed, routes flapped between two equal relays every
    few seconds on such samples.

    >>> meter = QueueMeter(period_s=0.1)
    >>> for t, backlog in ((0.0, 0), (0.05, 9), (0.1, 1), (0.2, 0), (0.3, 0)):
    ...     if meter.due(t):
    ...         meter.add(backlog, t)
    >>> meter.take(), meter.take()
    (0, None)
    """

    def __init__(self, period_s: float = 0.1) -> None:
        if not period_s > 0:
            raise ValueError(f"period_s must be > 0, got {period_s}")
        self.period_s = period_s
        self._next_s = float("-inf")
        self._sum = 0
        self._n = 0

    def due(self, now: float) -> bool:
        """True when a sample is due at ``now``."""
        return now >= self._next_s

    def add(self, packets: int, now: float) -> None:
        self._next_s = now + self.period_s
        self._sum += max(int(packets), 0)
        self._n += 1

    def take(self) -> int | None:
        """The mean backlog since the last take (None: no sample), and start again."""
        if self._n == 0:
            return None
        mean = int(self._sum / self._n + 0.5)
        self._sum = self._n = 0
        return mean


def _as_ours(event, compid: int):
    """The same report from our component (a codec encodes only for its own sysid/compid)."""
    from dataclasses import replace

    return replace(event, compid=compid)
