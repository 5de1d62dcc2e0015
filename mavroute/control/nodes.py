"""What the service knows about each UAV: a sans-IO node table.

For each UAV sysid the table holds its last fix (GLOBAL_POSITION_INT, turned into local ENU
metres around the origin, z from ``alt`` MSL), its queue eta (QUEUE_STATUS, or a default), when
it was last heard and the address it is heard from (as mavlink-router's server mode learns
addresses), and its receiver's accuracy (GPS_RAW_INT), which sets each link's hysteresis with
``link_hysteresis_m`` "auto" (:func:`~mavroute.topology.accuracy_hysteresis_m`). It also holds the attacked set. From that it gives the router the link geometry of
the live UAVs (:meth:`NodeTable.geometry`: one distance matrix per change of the fixes or of the
live set, on the live UAVs only, cached) and the inputs of the delay matrix that the recompute
job builds in its worker thread (:meth:`NodeTable.delay_inputs`).

Hostile input it refuses, counting each in :attr:`NodeTable.drops` (reasons :data:`DROP_REASONS`):

- a fix that jumps faster than ``max_speed_mps`` from the last accepted fix (``too_fast``);
- traffic for a UAV sysid from a second address while the first is fresh (heard within the
  node timeout): the first address is kept until it times out, the conflict is logged and
  counted (``address_conflict``) and the second address is kept in
  :attr:`NodeTable.address_conflicts` for the status line;
- traffic other than a position fix from a UAV that has left the graph (``left_graph``): it
  rejoins only with a fresh fix, so a spoofed HEARTBEAT cannot bring it back;
- a position fix from a sysid outside the configured swarm (``uavs``, ``serve --uavs``):
  ``not_configured``; such a sysid never becomes a UAV.

Admission (the trust model's first rule). A UAV in the graph is *admitted* once it has been
in the graph for ``probation_s`` with at least :data:`PROBATION_FIXES` position fixes and some
other telemetry (a HEARTBEAT or a QUEUE_STATUS) in that stay. Only admitted UAVs have links
(:meth:`NodeTable.geometry`): a UAV on probation is routed neither through, to nor from, and
its ROUTE_HOP_REPORTs are refused. Every new stay in the graph (a first fix, a rejoin after a
timeout) starts a new probation. ``probation_s = 0`` admits a UAV with its first fix.

Memory is bounded by the sysid space: every table is indexed by sysid (at most 256 entries).

Like :mod:`mavroute.link.codec` this never reads a clock or touches a socket: every method that
needs the time takes ``now`` (seconds, on any clock, the same clock for every call).

The topology uses a fixed index space, one slot per MAVLink sysid: index ``i`` is sysid
``i + 1`` (1..254). A sysid with no fix, a silent one (a fault) and the service's own sysid are
present but have no links; an attacked one is in ``Topology.attacked``. The indices therefore
never move, which is what lets the learners warm-start from earlier Q-tables.
"""

from __future__ import annotations

import logging
import math
from collections import Counter, deque
from collections.abc import Hashable, Iterable
from dataclasses import dataclass

import numpy as np

from ..geo import LocalFrame
from ..ids import MAX_UAV_SYSID, SERVICE_SYSID, SLOT_IDS, is_uav_sysid, slot
from ..logutil import LogLimiter
from ..topology import (
    HYSTERESIS_AUTO,
    NetworkParams,
    Topology,
    accuracy_hysteresis_m,
    clear_attacked,
    delay_matrix_s,
    distance_matrix_m,
    geometric_links,
    hysteretic_links,
    queue_work_s,
    sender_packet_bytes,
)

logger = logging.getLogger(__name__)

DEFAULT_QUEUE_PACKETS = 3
DEFAULT_NODE_TIMEOUT_S = 5.0
DEFAULT_MAX_SPEED_MPS = 100.0
"""Fastest believable UAV (360 km/h); a fix implying more is dropped as ``too_fast``."""
SPEED_JITTER_S = 0.5
"""Time added to the gap between two fixes before the speed check: datagrams queued or
reordered on the way can arrive closer together than they were sent."""
FIX_NOISE_M = 10.0
"""Distance a fix may wander with no time between them (GNSS noise)."""
PROBATION_FIXES = 2
"""Position fixes a UAV must send during its probation (besides other telemetry)."""
DEFAULT_PROBATION_S = 0.0
"""The node table's default probation (the library's; ``serve`` sets its own)."""
QUEUE_PEAK_HOLD_S = 10.0
"""A reported queue counts towards :meth:`NodeTable.queue_peak` for this long after a lower
one replaced it."""
QUEUE_TROUGH_HOLD_S = 2.0
"""A reported queue counts towards :meth:`NodeTable.queue_trough` for this long after a higher
one replaced it: the packet a hop report measures joined the queue up to its delay and the
report's lag before the report, when the queue may have been shorter."""
QUEUE_WINDOW_CHANGES = 32
"""Queue changes kept per UAV for :meth:`NodeTable.queue_trough` (a flood keeps the newest)."""
QUEUE_EVIDENCE_S = 4.0
"""Time constant of :meth:`NodeTable.queue_evidence`: the QUEUE_STATUS of about the last
this many seconds count as the evidence the cross-check of hop reports weighs
(:mod:`mavroute.control.measured`)."""
DROP_REASONS = ("too_fast", "address_conflict", "left_graph", "not_configured")
"""Reasons the node table drops an event (keys of :attr:`NodeTable.drops`)."""
_METRES_PER_DEG = 2 * math.pi * 6_378_137.0 / 360  # WGS84 equator: 111 319.49 m


@dataclass(frozen=True, slots=True)
class NodeView:
    """A read-only view of one node, for logs, tests and the replay summary."""

    sysid: int
    position_m: tuple[float, float, float] | None
    """Local ENU metres of the last fix; None before the first fix."""
    queue_packets: float
    last_seen_s: float
    address: Hashable | None
    live: bool
    """In the graph: it has a fix and was heard within the node timeout."""
    attacked: bool
    admitted: bool = True
    """Past its probation (see the module docstring): it may relay and report hops."""
    gps_sigma_m: float | None = None
    """Its receiver's horizontal 1-sigma error (GPS_RAW_INT); None: never reported."""
    packet_bytes: int = NetworkParams().packet_bytes
    """l_p of its packets, the unit of ``queue_packets`` (its QUEUE_STATUS's, or the model's)."""


@dataclass(frozen=True, slots=True, eq=False)
class LinkGeometry:
    """The O_min/O_max links among the live UAVs at one moment, before any attack.

    Index ``k`` of ``distance_m`` and ``links`` is slot ``slots[k]``; the arrays are read-only.
    """

    slots: np.ndarray
    """(k,) slot indices of the live UAVs, ascending."""
    positions_m: np.ndarray
    """(k, 3) local ENU metres."""
    distance_m: np.ndarray
    """(k, k) d_ij in metres."""
    links: np.ndarray
    """(k, k) bool: :func:`~mavroute.topology.geometric_links` of ``distance_m`` (with the
    hysteresis of :func:`~mavroute.topology.hysteretic_links` over the previous links)."""

    @classmethod
    def of(cls, slots: np.ndarray, positions_m: np.ndarray, params: NetworkParams,
           previous: "LinkGeometry | None" = None, sigma_m: np.ndarray | None = None
           ) -> "LinkGeometry":
        """Compute the distances and the link rule once for ``positions_m``; with a
        ``previous`` geometry, the rule has its hysteresis
        (:func:`~mavroute.topology.hysteretic_links`): ``params.link_hysteresis_m``, or with
        "auto" each pair's from its ends' 1-sigma errors ``sigma_m`` ((k,) metres, 0 where
        none is known; None: none is)."""
        distance = distance_matrix_m(positions_m)
        h = params.link_hysteresis_m
        if h == HYSTERESIS_AUTO:
            h = 0.0 if sigma_m is None or not np.any(sigma_m > 0) else \
                accuracy_hysteresis_m(params, sigma_m)
        if previous is None or not np.any(np.asarray(h) > 0):
            links = geometric_links(distance, params.o_min_m, params.o_max_m)
        else:
            was = np.zeros(MAX_UAV_SYSID, dtype=bool)
            was[previous.slots] = True
            known = np.logical_and.outer(was[slots], was[slots])
            held = previous.slot_links()[np.ix_(slots, slots)]
            links = hysteretic_links(distance, held, known, params.o_min_m, params.o_max_m, h)
        for array in (slots, positions_m, distance, links):
            array.flags.writeable = False
        return cls(slots, positions_m, distance, links)

    def slot_links(self, size: int = MAX_UAV_SYSID) -> np.ndarray:
        """The links as a (size, size) matrix over every slot (none outside the live UAVs)."""
        full = np.zeros((size, size), dtype=bool)
        full[np.ix_(self.slots, self.slots)] = self.links
        return full


@dataclass(frozen=True, slots=True, eq=False)
class DelayInputs:
    """What the delay matrix of eq. (5) needs, copied out of the node table (thread-safe).

    ``geometry`` is the node table's cached one, or None when the fixes changed since: then
    :meth:`link_geometry` computes it from ``positions_m`` where the job runs, off the event
    loop, and the node table may adopt it (:meth:`NodeTable.adopt_geometry`).
    """

    slots: np.ndarray
    """(k,) slot indices of the live UAVs, ascending."""
    positions_m: np.ndarray
    """(k, 3) their local ENU metres (a copy)."""
    queue_packets: np.ndarray
    """(k,) eta of each live UAV, in the order of ``slots``: packets of its ``packet_bytes``."""
    packet_bytes: np.ndarray
    """(k,) l_p of each live UAV (:meth:`NodeTable.packet_bytes`): its queue's packets and the
    one whose own transmission the own_transmission cost model prices."""
    params: NetworkParams
    attacked_slots: tuple[int, ...]
    key: tuple[int, int]
    """(geometry version, queue version): equal keys give equal intact delay matrices."""
    geometry: LinkGeometry | None = None
    previous: LinkGeometry | None = None
    """The node table's last geometry, when ``geometry`` is None: the links' history."""
    sigma_m: np.ndarray | None = None
    """(k,) each live UAV's reported 1-sigma GPS error (0: none), when ``geometry`` is None
    (the "auto" hysteresis)."""
    queue_work_s: np.ndarray | None = None
    """(k,) each live UAV's queue as airtime (QUEUE_STATUS ``queued_work_us``; nan: not
    given): with the own_transmission cost model, the queue term of its hops."""

    def link_geometry(self) -> LinkGeometry:
        """The geometry of these positions (computed once, here, when not given)."""
        if self.geometry is None:
            object.__setattr__(self, "geometry", LinkGeometry.of(
                self.slots, self.positions_m, self.params, self.previous, self.sigma_m))
        return self.geometry

    def intact_delay_s(self, size: int = MAX_UAV_SYSID) -> np.ndarray:
        """T_ij of eq. (5) over every slot before the attacks (``inf`` where no link).

        The delays are computed among the live UAVs only and placed in a (size, size)
        matrix; cut the attacked UAVs with :func:`~mavroute.topology.clear_attacked`.
        """
        g = self.link_geometry()
        full = np.full((size, size), np.inf)
        full[np.ix_(g.slots, g.slots)] = delay_matrix_s(g.distance_m, g.links,
                                                        self.queue_packets, self.params,
                                                        self.packet_bytes, self.queue_work_s)
        return full


class NodeTable:
    """What the service knows about each UAV: fixes, queues, addresses, the attacked set.

    It was ``mavroute.swarm.Swarm``.

    Parameters
    ----------
    params : NetworkParams
        The link rule (O_min, O_max) and radio parameters.
    origin : LocalFrame or None
        The ENU origin. None takes the first fix received.
    default_queue_packets : float
        eta of a UAV from which no QUEUE_STATUS has arrived (default 3).
    node_timeout_s : float
        A UAV silent for longer than this leaves the graph. That is a fault, not an attack.
    own_sysid : int
        The service's sysid; traffic from it never makes a UAV.
    max_speed_mps : float or None
        A fix farther from the UAV's last accepted fix than ``max_speed_mps`` times the time
        between them (plus :data:`SPEED_JITTER_S` and :data:`FIX_NOISE_M`) is dropped as
        ``too_fast``. The next fixes are compared with the last accepted one, so a UAV that
        really moved is believed again once enough time has passed. None turns the check off.
    uavs : set of int or None
        The configured swarm: fixes from other sysids are dropped (``not_configured``).
        None accepts any UAV sysid.
    probation_s : float
        How long a UAV must send fixes and telemetry before it is admitted (0: at once).

    Attributes
    ----------
    drops : collections.Counter
        Events dropped by reason (:data:`DROP_REASONS`).
    address_conflicts : dict
        sysid -> the last second address its traffic came from while the first was fresh.

    Examples
    --------
    >>> from mavroute.link.events import PositionReport
    >>> s = NodeTable(NetworkParams(o_min_m=1, o_max_m=1000))
    >>> s.observe_position(PositionReport(1, 1, 0, 473977420, 85455940, 500_000), "a", now=0.0)
    >>> s.observe_position(PositionReport(2, 1, 0, 473986420, 85455940, 500_000), "b", now=0.0)
    >>> s.live_sysids(now=1.0)
    [1, 2]
    >>> round(s.node(2).position_m[1])   # 0.0009 deg of latitude north of the origin
    100
    >>> bool(s.topology(now=1.0).links[slot(1), slot(2)])
    True
    >>> s.live_sysids(now=10.0)          # both silent for longer than the 5 s timeout
    []
    """

    def __init__(self, params: NetworkParams = NetworkParams(), origin: LocalFrame | None = None,
                 default_queue_packets: float = DEFAULT_QUEUE_PACKETS,
                 node_timeout_s: float = DEFAULT_NODE_TIMEOUT_S, own_sysid: int = SERVICE_SYSID,
                 max_speed_mps: float | None = DEFAULT_MAX_SPEED_MPS,
                 uavs: Iterable[int] | None = None, probation_s: float = DEFAULT_PROBATION_S):
        if not node_timeout_s > 0:
            raise ValueError(f"node_timeout_s must be > 0, got {node_timeout_s}")
        if max_speed_mps is not None and not max_speed_mps > 0:
            raise ValueError(f"max_speed_mps must be > 0, got {max_speed_mps}")
        if default_queue_packets < 0:
            raise ValueError(f"default_queue_packets must be >= 0, got {default_queue_packets}")
        if not 0 <= probation_s < math.inf:
            raise ValueError(f"probation_s must be >= 0 and finite, got {probation_s}")
        self.uavs = None if uavs is None else frozenset(int(s) for s in uavs)
        if self.uavs is not None:
            bad = sorted(s for s in self.uavs if not is_uav_sysid(s, own_sysid))
            if bad:
                raise ValueError(f"uavs: {bad[0]} is not a UAV sysid (1..{MAX_UAV_SYSID}, "
                                 f"not the service's {own_sysid})")
        self.probation_s = float(probation_s)
        self.params = params
        self.origin = origin
        self.default_queue_packets = float(default_queue_packets)
        self.node_timeout_s = float(node_timeout_s)
        self.own_sysid = own_sysid
        self.max_speed_mps = max_speed_mps
        self.drops: Counter[str] = Counter()
        self.address_conflicts: dict[int, Hashable] = {}
        self._warnings = LogLimiter(logger, interval_s=5.0)
        size = MAX_UAV_SYSID + 1  # plain lists indexed by sysid: the per-packet path stays cheap
        self._seen = [False] * size
        self._last_seen_s = [-math.inf] * size
        self._fix: list[tuple[int, int, int] | None] = [None] * size
        self._fix_s = [-math.inf] * size  # when the last accepted fix arrived
        self._queue = [self.default_queue_packets] * size
        self._sigma_m = [0.0] * size  # reported GPS 1-sigma (GPS_RAW_INT); 0: none
        self._packet_bytes = [params.packet_bytes] * size  # l_p of each UAV's queue
        self._work_s = [math.nan] * size  # its queue's airtime (QUEUE_STATUS); nan: not given
        self._queue_reported = [False] * size
        self._queue_evidence = [(0.0, -math.inf)] * size  # (decayed QUEUE_STATUS count, when)
        self._queue_peak = [(0.0, -math.inf)] * size  # (a higher queue replaced, when)
        self._queue_window = [deque(maxlen=QUEUE_WINDOW_CHANGES) for _ in range(size)]
        """Per UAV, its reported queue's changes (when, eta) of the last QUEUE_TROUGH_HOLD_S."""
        self._stay_s = [math.inf] * size  # when the current stay in the graph began
        self._stay_fixes = [0] * size  # fixes in the current stay
        self._stay_telemetry = [False] * size  # a HEARTBEAT or QUEUE_STATUS in the stay
        self._admitted: set[int] = set()
        self._admit_s = math.inf  # no UAV on probation can be admitted before this
        self._enu_m = np.zeros((MAX_UAV_SYSID, 3))
        self._stale_enu: set[int] = set()
        self._live: set[int] = set()
        self._expiry_s = math.inf  # no live UAV's silence ends before this (a lower bound)
        self._expired_unreported: list[int] = []  # left the graph in a view, not yet returned
        self.attacked: set[int] = set()
        self.addresses: dict[int, Hashable] = {}
        """Address of each sysid: a UAV's first address until it times out; the last one
        heard for other senders."""
        # Bumped on every change of: the fixes or the live set; the queues; the attacked set.
        self._geometry_version = 0
        self._queue_version = 0
        self._attack_version = 0
        self._geometry: tuple[int, LinkGeometry] | None = None
        self._links: tuple[tuple[int, int], np.ndarray] | None = None
        self._topology: tuple[int, Topology] | None = None

    # --- ingestion (one call per event; keep these cheap) ---------------------------------

    def observe(self, sysid: int, address: Hashable, now: float, fix: bool = False) -> bool:
        """Record traffic from ``sysid`` at ``address``; True when it counts for a UAV.

        Any message is a sign of life of a UAV in the graph. A UAV that has left the graph
        (silent for longer than the node timeout) comes back only with a fresh position fix
        (``fix``: the caller is :meth:`observe_position`): other traffic from it is dropped
        (``left_graph``), so a spoofed HEARTBEAT cannot revive a crashed UAV or take its
        address. False for a sysid that cannot be a UAV, and for a UAV heard from a second
        address while its first one is fresh (an ``address_conflict``: counted, logged,
        ignored). The first-address rule holds from a UAV's first fix on: a sysid that never
        sent one (a notifier, a ground station) is answered at the address it was last heard
        from, with no conflict.
        """
        if not 1 <= sysid <= MAX_UAV_SYSID or sysid == self.own_sysid or \
                (self.uavs is not None and sysid not in self.uavs):
            self.addresses[sysid] = address
            return False
        if self._fix[sysid] is not None:  # a routed UAV
            silent_s = now - self._last_seen_s[sysid]
            gone = sysid not in self._live or silent_s > self.node_timeout_s
            if gone and not fix:
                self._left_graph(sysid, address, silent_s, now)
                return False
            known = self.addresses.get(sysid)
            if known is not None and known != address:
                if silent_s <= self.node_timeout_s:
                    self._conflict(sysid, known, address, now)
                    return False
                logger.info("uav %d now heard from %s (its address %s was silent for %.1f s)",
                            sysid, address, known, silent_s)
        self.addresses[sysid] = address
        self._seen[sysid] = True
        self._last_seen_s[sysid] = now
        return True

    def observe_telemetry(self, sysid: int, address: Hashable, now: float) -> bool:
        """HEARTBEAT (or other telemetry): :meth:`observe`, and it counts for the probation."""
        if not self.observe(sysid, address, now):
            return False
        self._stay_telemetry[sysid] = True
        return True

    def configured(self, sysid: int) -> bool:
        """True when ``sysid`` may be a UAV of this swarm (``uavs``, or any UAV sysid)."""
        return is_uav_sysid(sysid, self.own_sysid) and (self.uavs is None or sysid in self.uavs)

    def _join(self, sysid: int, now: float) -> None:
        """``sysid`` (with a fix) enters the graph: its probation begins (or it is admitted
        at once with ``probation_s`` 0)."""
        self._live.add(sysid)
        self._expiry_s = min(self._expiry_s, now + self.node_timeout_s)
        self._stay_s[sysid] = now
        self._stay_fixes[sysid] = 0
        if self.probation_s == 0:
            self._admitted.add(sysid)
        else:
            self._admit_s = min(self._admit_s, now + self.probation_s)
        self._geometry_version += 1

    def admitted(self, sysid: int) -> bool:
        """True when ``sysid`` is in the graph and past its probation."""
        return sysid in self._admitted

    def _admit_due(self, now: float) -> None:
        """Admit the UAVs whose probation ended at ``now`` with enough fixes and telemetry."""
        if now < self._admit_s:
            return
        nxt = math.inf
        for sysid in self._live - self._admitted:
            ends_s = self._stay_s[sysid] + self.probation_s
            if now < ends_s:
                nxt = min(nxt, ends_s)
            elif self._stay_fixes[sysid] >= PROBATION_FIXES and self._stay_telemetry[sysid]:
                self._admitted.add(sysid)
                self._geometry_version += 1
                logger.info("uav %d admitted: %d fixes and telemetry in its %.1f s probation",
                            sysid, self._stay_fixes[sysid], now - self._stay_s[sysid])
            else:  # still short of fixes or telemetry: checked again on its next message
                nxt = min(nxt, now + min(self.probation_s, 0.5))
        self._admit_s = nxt

    def _left_graph(self, sysid: int, address: Hashable, silent_s: float, now: float) -> None:
        """Count and report traffic other than a fix from a UAV that has left the graph."""
        self.drops["left_graph"] += 1
        self._warnings.log(logging.WARNING, ("left graph", sysid), now,
                           "sysid %d heard from %s without a position fix after %.1f s of "
                           "silence: ignored (left_graph); a UAV that left the graph rejoins "
                           "only with a fresh GLOBAL_POSITION_INT", sysid, address, silent_s)

    def _conflict(self, sysid: int, known: Hashable, address: Hashable, now: float) -> None:
        """Count and report traffic for ``sysid`` from ``address`` while ``known`` is fresh.

        Logged once per sysid per :attr:`_warnings` interval, with the time left until the
        first address expires (a second ``mavroute sim``, or a UAV restarted on a new port,
        waits that long).
        """
        self.drops["address_conflict"] += 1
        self.address_conflicts[sysid] = address
        heard_s = now - self._last_seen_s[sysid]
        self._warnings.log(logging.WARNING, ("address conflict", sysid), now,
                           "sysid %d heard from %s while its address %s is fresh (heard %.1f s "
                           "ago): its traffic from %s is dropped (address_conflict, the "
                           "first-address rule); the old address expires in %.1f s if it stays "
                           "silent (--node-timeout %g s) (%d conflicts so far)",
                           sysid, address, known, heard_s, address,
                           max(0.0, self.node_timeout_s - heard_s), self.node_timeout_s,
                           self.drops["address_conflict"])

    def observe_position(self, event, address: Hashable, now: float) -> None:
        """GLOBAL_POSITION_INT (a :class:`~mavroute.link.events.PositionReport`).

        lat = lon = 0 is no fix: it is a sign of life only. The first fix sets the origin when
        none was given. A fix faster than ``max_speed_mps`` from the last one is dropped. The
        ENU conversion waits until a topology is built.
        """
        sysid = event.sysid
        lat_e7, lon_e7 = event.lat_e7, event.lon_e7
        no_fix = lat_e7 == 0 and lon_e7 == 0
        if self.uavs is not None and sysid not in self.uavs and \
                is_uav_sysid(sysid, self.own_sysid):
            self._not_configured(sysid, address, now)
            return
        if not self.observe(sysid, address, now, fix=not no_fix):
            return
        if no_fix:
            return
        fix = (lat_e7, lon_e7, event.alt_mm)
        if self._too_fast(sysid, fix, now):
            return
        if self.origin is None:
            self.origin = LocalFrame.from_e7(lat_e7, lon_e7, event.alt_mm)
        moved = fix != self._fix[sysid]
        self._fix[sysid] = fix
        self._fix_s[sysid] = now
        if sysid not in self._live:
            self._join(sysid, now)
        self._stay_fixes[sysid] += 1
        if moved:  # the same fix again changes nothing the graph depends on
            self._stale_enu.add(sysid)
            self._geometry_version += 1

    def _not_configured(self, sysid: int, address: Hashable, now: float) -> None:
        """Count and report a fix from a sysid outside the configured swarm."""
        self.drops["not_configured"] += 1
        self._warnings.log(logging.WARNING, ("not configured", sysid), now,
                           "GLOBAL_POSITION_INT (33) from sysid %d at %s dropped: not one of "
                           "the configured UAVs (--uavs), so it never joins "
                           "the graph (not_configured)", sysid, address)

    def _too_fast(self, sysid: int, fix: tuple[int, int, int], now: float) -> bool:
        """True (counted, logged) when ``fix`` is farther from the last accepted fix than the
        speed bound allows in the time between them."""
        last = self._fix[sysid]
        if last is None or self.max_speed_mps is None:
            return False
        jump_m = fix_distance_m(last, fix)
        allowed_m = self.max_speed_mps * (now - self._fix_s[sysid] + SPEED_JITTER_S) + FIX_NOISE_M
        if jump_m <= allowed_m:
            return False
        self.drops["too_fast"] += 1
        self._warnings.log(logging.WARNING, "too fast", now,
                           "GLOBAL_POSITION_INT (33) from sysid %d dropped: a %.0f m jump in "
                           "%.2f s is faster than --max-speed %g m/s", sysid, jump_m,
                           now - self._fix_s[sysid], self.max_speed_mps)
        return True

    def observe_queue(self, event, address: Hashable, now: float) -> float | None:
        """QUEUE_STATUS (a :class:`~mavroute.link.events.QueueReport`): the sender's eta and
        its packet length l_p.

        Eq. (12) charges L = eta * l_p with the sender's own l_p
        (:func:`~mavroute.topology.sender_packet_bytes`: 0 means "not given", then the
        model's ``params.packet_bytes``), and the own_transmission cost model prices one more
        packet of that size. eta is kept in the sender's packets. Returns the queue it
        replaced when the queue or its packet length changed, else None.
        """
        sysid = event.sysid
        if not self.observe(sysid, address, now):
            return None
        self._stay_telemetry[sysid] = True
        eta = float(event.queued_packets)
        lp = sender_packet_bytes(event.packet_bytes, self.params)
        was_reported, self._queue_reported[sysid] = self._queue_reported[sysid], True
        self._queue_evidence[sysid] = (self.queue_evidence(sysid, now) + 1.0, now)
        old = self._queue[sysid]
        resized = lp != self._packet_bytes[sysid]
        work_s = queue_work_s(event.queued_packets, event.queued_work_us)
        reworked = not (work_s == self._work_s[sysid]
                        or (math.isnan(work_s) and math.isnan(self._work_s[sysid])))
        self._work_s[sysid] = work_s
        if eta == old and not resized:
            if reworked:
                self._queue_version += 1
            return None
        window = self._queue_window[sysid]
        if resized:  # its queue's history counted packets of another size
            self._packet_bytes[sysid] = lp
            self._queue_peak[sysid] = (0.0, -math.inf)
            window.clear()
        elif old > eta and old >= self.queue_peak(sysid, now):
            self._queue_peak[sysid] = (old, now)
        if not was_reported:
            window.clear()  # the default before it was not its word
        window.append((now, eta))
        self._queue[sysid] = eta
        self._queue_version += 1
        return old

    def observe_accuracy(self, event, address: Hashable, now: float) -> None:
        """GPS_RAW_INT (a :class:`~mavroute.link.events.GpsReport`): the sender's receiver
        accuracy, its :attr:`~mavroute.link.events.GpsReport.sigma_m` (unknown: none). With
        ``link_hysteresis_m`` "auto", a change moves the links' hysteresis, so the geometry
        is computed again."""
        sysid = event.sysid
        if not self.observe(sysid, address, now):
            return
        self._stay_telemetry[sysid] = True
        sigma = event.sigma_m or 0.0
        if sigma != self._sigma_m[sysid]:
            self._sigma_m[sysid] = sigma
            if self.params.link_hysteresis_m == HYSTERESIS_AUTO and sysid in self._live:
                self._geometry_version += 1

    def gps_sigma_m(self, sysid: int) -> float | None:
        """``sysid``'s last reported horizontal 1-sigma GPS error in metres (None: none)."""
        return self._sigma_m[sysid] or None

    def _sigma_of(self, slots: np.ndarray) -> np.ndarray | None:
        """The reported 1-sigma errors of the UAVs at ``slots`` (0: none); None when the
        hysteresis is not "auto" or none of them reported one."""
        if self.params.link_hysteresis_m != HYSTERESIS_AUTO:
            return None
        sigma = np.array([self._sigma_m[s + 1] for s in slots.tolist()], dtype=float)
        return sigma if sigma.any() else None

    def queue_reported(self, sysid: int) -> bool:
        """True when ``sysid`` sent a QUEUE_STATUS (its queue is its word, not the default)."""
        return self._queue_reported[sysid]

    def queue_packets(self, sysid: int) -> float:
        """``sysid``'s eta now, in its packets (:meth:`packet_bytes`): its last QUEUE_STATUS,
        or the default (cheaper than :meth:`node`)."""
        return self._queue[sysid]

    def queue_work_s(self, sysid: int) -> float:
        """``sysid``'s queue as airtime (QUEUE_STATUS ``queued_work_us``), nan when it gives
        none: its unfinished work, the same whichever hop a packet joining it will take."""
        return self._work_s[sysid]

    def packet_bytes(self, sysid: int) -> int:
        """``sysid``'s l_p: the packet length its last QUEUE_STATUS gave, else the model's
        ``params.packet_bytes``. Its queue counts these packets, and a hop it sends carries
        one of them."""
        return self._packet_bytes[sysid]

    def queue_evidence(self, sysid: int, now: float) -> float:
        """The QUEUE_STATUS ``sysid`` sent, each weighted e^(-age / :data:`QUEUE_EVIDENCE_S`):
        about how many independent looks at its queue the last seconds hold."""
        count, at = self._queue_evidence[sysid]
        return count * math.exp(-max(0.0, now - at) / QUEUE_EVIDENCE_S) if count else 0.0

    def queue_heard_s(self, sysid: int) -> float:
        """When ``sysid``'s last QUEUE_STATUS arrived (``-inf``: never)."""
        return self._queue_evidence[sysid][1]

    def queue_peak(self, sysid: int, now: float) -> float:
        """The highest queue ``sysid`` reported within :data:`QUEUE_PEAK_HOLD_S` (its current
        one at least; the default for a UAV that never sent QUEUE_STATUS)."""
        peak, since_s = self._queue_peak[sysid]
        current = self._queue[sysid]
        return max(current, peak) if now - since_s <= QUEUE_PEAK_HOLD_S else current

    def queue_trough(self, sysid: int, now: float) -> float:
        """The lowest queue ``sysid`` reported within :data:`QUEUE_TROUGH_HOLD_S` (its current
        one at most; the default before its first QUEUE_STATUS is not one): what a packet of
        a recent hop report may have found."""
        window, start = self._queue_window[sysid], now - QUEUE_TROUGH_HOLD_S
        while len(window) > 1 and window[1][0] <= start:
            window.popleft()  # replaced before the window began
        return min((eta for _, eta in window), default=self._queue[sysid])

    # --- attacks ---------------------------------------------------------------------------

    def known(self, sysid: int) -> bool:
        """True when ``sysid`` is a UAV sysid this table has ever heard from."""
        return is_uav_sysid(sysid, self.own_sysid) and self._seen[sysid]

    def mark_attacked(self, sysid: int) -> bool:
        """Mark ``sysid`` destroyed (it loses every link); True when that is news."""
        if sysid in self.attacked:
            return False
        self.attacked.add(sysid)
        self._attack_version += 1
        return True

    def mark_restored(self, sysid: int) -> bool:
        """Take ``sysid`` out of the attacked set; True when it was in it."""
        if sysid not in self.attacked:
            return False
        self.attacked.discard(sysid)
        self._attack_version += 1
        return True

    # --- time ------------------------------------------------------------------------------

    def expire(self, now: float) -> list[int]:
        """Drop from the graph every UAV silent for longer than the node timeout.

        Returns the sysids that left the graph since the last call (a fault, not an attack:
        they rejoin when heard again), those a view's :meth:`geometry` dropped first too, so
        that the caller logs and counts each one.
        """
        gone = self._expire(now) + self._expired_unreported
        self._expired_unreported = []
        return sorted(gone)

    def _expire(self, now: float) -> list[int]:
        """:meth:`expire`'s work: the sysids that left the graph on this call."""
        self._admit_due(now)
        if now <= self._expiry_s:
            return []  # nobody's silence has lasted the timeout yet
        deadline_s = now - self.node_timeout_s
        gone = [s for s in self._live if self._last_seen_s[s] < deadline_s]
        for s in gone:
            self._live.discard(s)
            self._admitted.discard(s)
            self._stay_telemetry[s] = False
        if gone:
            self._geometry_version += 1
        self._expiry_s = min((self._last_seen_s[s] for s in self._live),
                             default=math.inf) + self.node_timeout_s
        return sorted(gone)

    def next_expiry_s(self) -> float:
        """No live UAV can time out, and none on probation be admitted, before this (``inf``
        with none live); cheap to ask."""
        return min(self._expiry_s, self._admit_s)

    def live_sysids(self, now: float) -> list[int]:
        """UAVs in the graph at ``now`` (a fix, and heard within the timeout), attacked or not.

        A pure view: it does not expire anyone (that is :meth:`expire`'s job).
        """
        deadline_s = now - self.node_timeout_s
        return sorted(s for s in self._live if self._last_seen_s[s] >= deadline_s)

    # --- views -----------------------------------------------------------------------------

    @property
    def version(self) -> int:
        """Grows whenever something that can change the topology changes."""
        return self._geometry_version + self._queue_version + self._attack_version

    @property
    def queue_version(self) -> int:
        """Grows when a UAV's queue changed (what ``serve --paths``'s weight steps follow)."""
        return self._queue_version

    @property
    def cost_version(self) -> int:
        """Grows whenever a fix, the live set or a queue changes (what moves the delays);
        attacks aside."""
        return self._geometry_version + self._queue_version

    def seen_sysids(self) -> list[int]:
        """Every UAV sysid ever heard from, with or without a fix."""
        return [s for s in SLOT_IDS if self._seen[s]]

    def fixed_sysids(self) -> list[int]:
        """Every UAV sysid that has sent a fix."""
        return [s for s in SLOT_IDS if self._fix[s] is not None]

    def address(self, sysid: int) -> Hashable | None:
        """Where to send ``sysid`` its messages: the address its own traffic came from."""
        return self.addresses.get(sysid)

    def node(self, sysid: int) -> NodeView:
        """A view of one UAV. Raises KeyError naming the sysid when it was never heard."""
        if not self.known(sysid):
            raise KeyError(f"sysid {sysid} was never heard")
        self._convert_stale()
        position = None
        if self._fix[sysid] is not None:
            position = tuple(float(v) for v in self._enu_m[slot(sysid)])
        return NodeView(sysid, position, self._queue[sysid], self._last_seen_s[sysid],
                        self.addresses.get(sysid), sysid in self._live, sysid in self.attacked,
                        sysid in self._admitted, self.gps_sigma_m(sysid),
                        self._packet_bytes[sysid])

    def geometry(self, now: float) -> LinkGeometry:
        """Distances and links among the admitted UAVs live at ``now``, before attacks.

        Computed on the live UAVs only, once per change of their fixes or of the live set, and
        cached: the link check, the topology and the recompute job share it.
        """
        cached = self._cached_geometry(now)
        if cached is not None:
            return cached
        slots, positions = self._live_positions()
        geometry = LinkGeometry.of(slots, positions, self.params, self.last_geometry(),
                                   self._sigma_of(slots))
        self._geometry = (self._geometry_version, geometry)
        return geometry

    def _cached_geometry(self, now: float) -> LinkGeometry | None:
        """The geometry at ``now`` if it is cached (after expiring the silent UAVs, whom the
        next :meth:`expire` returns)."""
        self._expired_unreported += self._expire(now)
        cached = self._geometry
        if cached is not None and cached[0] == self._geometry_version:
            return cached[1]
        return None

    def _live_positions(self) -> tuple[np.ndarray, np.ndarray]:
        """(slots, positions) of the admitted live UAVs, a copy, slots ascending."""
        self._convert_stale()
        routed = self._live & self._admitted
        slots = np.fromiter(sorted(slot(s) for s in routed), dtype=np.intp, count=len(routed))
        return slots, self._enu_m[slots]

    def last_geometry(self) -> LinkGeometry | None:
        """The last geometry computed, current or not: the history of the links' hysteresis."""
        return None if self._geometry is None else self._geometry[1]

    def adopt_geometry(self, version: int, geometry: LinkGeometry) -> None:
        """Cache ``geometry``, computed elsewhere for geometry ``version``, if still current."""
        if version == self._geometry_version:
            self._geometry = (version, geometry)

    def links(self, now: float) -> np.ndarray:
        """The (254, 254) link matrix over :data:`SLOT_IDS`, attacked UAVs cut (read-only).

        This is what the router compares to notice link changes. Cached until the geometry or
        the attacked set changes.
        """
        geometry = self.geometry(now)
        key = (self._geometry_version, self._attack_version)
        if self._links is None or self._links[0] != key:
            links = clear_attacked(geometry.slot_links(), [slot(a) for a in self.attacked])
            links.flags.writeable = False
            self._links = (key, links)
        return self._links[1]

    def delay_inputs(self, now: float) -> DelayInputs:
        """What the recompute job needs to build the delay matrix, off the event loop.

        A copy of the live positions and queues; the geometry too when it is cached, else the
        job computes it.
        """
        geometry = self._cached_geometry(now)
        if geometry is not None:
            slots, positions = geometry.slots, geometry.positions_m
        else:
            slots, positions = self._live_positions()
        sysids = (slots + 1).tolist()
        queue = np.array([self._queue[s] for s in sysids], dtype=float)
        lp = np.array([self._packet_bytes[s] for s in sysids], dtype=float)
        work = np.array([self._work_s[s] for s in sysids], dtype=float)
        return DelayInputs(slots, positions, queue, lp, self.params,
                           tuple(sorted(slot(a) for a in self.attacked)),
                           (self._geometry_version, self._queue_version), geometry,
                           None if geometry is not None else self.last_geometry(),
                           None if geometry is not None else self._sigma_of(slots),
                           work)

    def topology(self, now: float) -> Topology:
        """The swarm at ``now`` as a :class:`Topology` over :data:`SLOT_IDS` (for views).

        Links follow the O_min/O_max rule among live UAVs (:meth:`geometry`); attacked UAVs
        keep their slot but no links. The router never needs this: the recompute job builds
        its delay matrix from :meth:`delay_inputs`. Cached until something it shows changes.
        """
        geometry = self.geometry(now)
        if self._topology is not None and self._topology[0] == self.version:
            return self._topology[1]
        queue = np.asarray(self._queue[1:], dtype=float)
        topology = Topology(SLOT_IDS, self._enu_m.copy(), queue, self.params,
                            geometry.slot_links(), frozenset(self.attacked),
                            packet_bytes=np.asarray(self._packet_bytes[1:], dtype=float))
        self._topology = (self.version, topology)
        return topology

    def _convert_stale(self) -> None:
        """Turn the fixes received since the last call into ENU metres."""
        if not self._stale_enu:
            return
        for sysid in self._stale_enu:
            lat_e7, lon_e7, alt_mm = self._fix[sysid]
            self._enu_m[slot(sysid)] = self.origin.to_enu(lat_e7, lon_e7, alt_mm)
        self._stale_enu.clear()

    # --- persistence -----------------------------------------------------------------------

    def snapshot(self) -> dict:
        """What a restart must not lose, as plain JSON-able data.

        ``origin`` keeps the ENU frame stable, ``attacked`` keeps destroyed UAVs destroyed and
        ``seen`` keeps notices about them from being answered UNKNOWN_SYSTEM. Positions,
        queues and addresses are not kept: the UAVs' own traffic brings them back.
        """
        origin = None
        if self.origin is not None:
            origin = [self.origin.lat_deg, self.origin.lon_deg, self.origin.alt_m]
        return {"origin": origin, "attacked": sorted(self.attacked), "seen": self.seen_sysids()}

    def restore(self, state: dict) -> None:
        """Load what :meth:`snapshot` returned (an origin given to the constructor wins).

        Raises ValueError, before changing anything, for a malformed state: an origin that
        is not a valid (lat, lon, alt), or an attacked or seen id that is not a UAV sysid.
        """
        try:
            origin = state.get("origin")
            origin = None if origin is None else LocalFrame(*(float(v) for v in origin))
            attacked = {int(s) for s in state.get("attacked", ())}
            seen = {int(s) for s in state.get("seen", ())}
        except (TypeError, ValueError, AttributeError) as exc:
            raise ValueError(f"swarm state: {exc}") from None
        bad = sorted(s for s in attacked | seen if not 1 <= s <= MAX_UAV_SYSID)
        if bad:
            raise ValueError(f"swarm state: sysid {bad[0]} is not a UAV sysid (1..{MAX_UAV_SYSID})")
        if self.origin is None:
            self.origin = origin
        self.attacked = attacked - {self.own_sysid}
        for sysid in seen | attacked:
            if is_uav_sysid(sysid, self.own_sysid):
                self._seen[sysid] = True
        self._attack_version += 1


def fix_distance_m(a: tuple[int, int, int], b: tuple[int, int, int]) -> float:
    """Distance in metres between two fixes (lat_e7, lon_e7, alt_mm), flat-earth.

    Exact enough for a plausibility bound (well under 1 % for jumps of a few km) and a few
    float operations per fix, which keeps the per-packet path cheap.

    Examples
    --------
    >>> round(fix_distance_m((473977420, 85455940, 488000), (473986420, 85455940, 488000)))
    100
    >>> round(fix_distance_m((0, 1_799_999_999, 0), (0, -1_799_999_999, 0)), 2)  # across 180 deg
    0.02
    """
    dlon_e7 = (b[1] - a[1] + 1_800_000_000) % 3_600_000_000 - 1_800_000_000
    north_m = (b[0] - a[0]) * 1e-7 * _METRES_PER_DEG
    east_m = dlon_e7 * 1e-7 * _METRES_PER_DEG * math.cos(math.radians(a[0] * 1e-7))
    up_m = (b[2] - a[2]) * 1e-3
    return math.sqrt(north_m * north_m + east_m * east_m + up_m * up_m)


def pairwise_extent_m(topology: Topology, sysids: Iterable[int]) -> tuple[float, float] | None:
    """Smallest and largest distance between two of ``sysids`` in metres (None for < 2)."""
    idx = [slot(s) for s in sysids]
    if len(idx) < 2:
        return None
    d = topology.distance_m[np.ix_(idx, idx)]
    upper = d[np.triu_indices(len(idx), 1)]
    return float(upper.min()), float(upper.max())
