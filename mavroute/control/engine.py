"""The one sans-IO core that ``mavroute serve`` and ``mavroute replay`` both drive.

An :class:`Engine` owns the :class:`~mavroute.link.codec.Codec` and the
:class:`~mavroute.control.router.Router` (over a
:class:`~mavroute.control.nodes.NodeTable`). Its caller feeds it datagrams and the time, and
gets back an :class:`Outbox`: the messages to send with their addresses, whether a recompute
may be due, whether the state a restart needs changed, and the next deadline. It never touches
a socket, a thread or a clock of its own (the codec's signing clock is injected), in the manner
of h11: the service (:mod:`mavroute.service`) moves bytes and time with asyncio, the replay
(:mod:`mavroute.replay`) with the log's own timestamps.

A recompute is driven in steps so that the caller decides where the job runs::

    job = engine.start_recompute(now)          # None: nothing due
    result = job.run()                         # pure: a worker thread may run it
    outbox = engine.finish_recompute(result, now)
    ...send outbox.messages...
    result.measure_optimum()                   # the gap of the log line, after the send
    engine.complete_report(result)
"""

from __future__ import annotations

import logging
import math
import struct
import time
from collections import Counter
from collections.abc import Callable, Hashable, Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path

from ..argtypes import Number, NumberOr, flow_spec, http_address, origin_spec, output_file, sysid_set
from ..geo import LocalFrame
from ..link.codec import Codec, SigningKeys, load_signing_key, load_signing_keys
from ..link.events import Heartbeat, RouteUpdate
from ..logutil import LogLimiter
from ..settings import check_fields, copy_into, same_as, setting
from ..topology import COST_MODELS, HYSTERESIS_AUTO, HYSTERESIS_PER_SIGMA, NetworkParams
from .flows import Flow
from .nodes import DEFAULT_MAX_SPEED_MPS, DEFAULT_NODE_TIMEOUT_S, DEFAULT_QUEUE_PACKETS, NodeTable
from .outgoing import Outgoing
from .recompute import RecomputeJob, RecomputeReport, RecomputeResult
from .view import RecomputeLog
from .router import Router, RouterConfig
from .durable import DurableAcks

logger = logging.getLogger("mavroute.service")

DEFAULT_LISTEN = "udpin:127.0.0.1:14550"
DEFAULT_STATUS_S = 10.0
DEFAULT_TICK_S = 0.02
"""``ServiceConfig.tick_s``: the timer resolution of serve, replay and the simulator."""
PACING_NO_FLAG = "pacing of the state store's writes, not a routing choice; tests set it in code"
"""Why the save intervals have no flag."""
MAX_DISTANCE_M = 100_000.0
"""Bound of ``--o-min`` and ``--o-max``: no radio link reaches 100 km."""
MAX_QUEUE_PACKETS = 1_000_000
"""Bound of ``--default-queue``, far above what QUEUE_STATUS can carry (a uint16)."""
MAX_PACKET_BYTES = 0xFFFF
"""Bound of ``--packet-bytes``: the largest packet length QUEUE_STATUS can state (uint16)."""
MAX_SPEED_MPS = 10_000.0
"""Bound of ``--max-speed``: ten times faster than any UAV."""
RECEIVE_BUFFER_BYTES = 4 << 20
"""Asked of the OS for the listening socket, so a burst survives a busy moment."""
STATE_SAVE_INTERVAL_S = 0.02
"""Least time between two state saves (a burst of changes is saved once)."""
Q_SAVE_INTERVAL_S = 1.0
"""Least time between two saves of the Q-tables (the larger part, and only a warm start)."""
WALL_STEP_S = 1.0
"""The wall clock and the engine's time may drift this far apart before the route stamps
follow the wall clock (a step of the wall clock is larger)."""
MAX_DATAGRAM_BYTES = 1472
"""Largest datagram sent: an Ethernet MTU's UDP payload, so none is fragmented on the way."""
SERVE_PROBATION_S = 2.0
"""``serve --probation``'s default: seconds of fixes and telemetry before a UAV may relay."""
HEARTBEAT_S = 1.0
HEARD_MAX = 512
"""Addresses whose last datagram time is kept for the HEARTBEAT before the ones outside the
node table (at most one per sysid) are forgotten: a flood from spoofed sources stays bounded."""
"""Period of the service's HEARTBEAT (1 Hz, docs/PROTOCOL.md)."""
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_AUTOPILOT_INVALID = 8
MAV_STATE_ACTIVE = 4


@dataclass(frozen=True)
class ServiceConfig:
    """Everything ``mavroute serve`` takes: the service layer's settings.

    Each field that is a setting declares its flag, help and check here or, for the
    router's, in :class:`~mavroute.control.router.RouterConfig` (:func:`same_as`);
    ``serve``'s flags and config keys are generated from them (:mod:`mavroute.settings`).
    The replay takes the routing part of it. Import it from :mod:`mavroute.service`.
    Construction checks every value (ValueError naming the flag).
    """

    listen: str = setting(DEFAULT_LISTEN, flag="--listen", metavar="udpin:HOST:PORT",
                          help="UDP endpoint to serve on")
    origin: LocalFrame | None = setting(
        None, flag="--origin", check=origin_spec, metavar="LAT,LON,ALT", validate=False,
        help="ENU origin in degrees, degrees, metres MSL (default: the first fix)")
    flows: tuple[Flow, ...] = setting((), flag="--flow", check=flow_spec, metavar="S:D",
                                      repeatable=True, convert=tuple,
                                      help="route packets from sysid S to sysid D (repeatable)")
    sysid: int = same_as(RouterConfig, "sysid")
    compid: int = same_as(RouterConfig, "compid")
    o_min_m: float = setting(NetworkParams().o_min_m, flag="--o-min", metavar="M", unit="m",
                             check=Number(0, MAX_DISTANCE_M),
                             help="O_min, the collision distance in metres")
    o_max_m: float = setting(NetworkParams().o_max_m, flag="--o-max", metavar="M", unit="m",
                             check=Number(0, MAX_DISTANCE_M, low_open=True),
                             help="O_max, the radio range in metres")
    default_queue: int = setting(DEFAULT_QUEUE_PACKETS, flag="--default-queue", metavar="N",
                                   check=Number(0, MAX_QUEUE_PACKETS, integer=True),
                                   help="queue eta of a UAV that sent no QUEUE_STATUS")
    cost_model: str = setting(
        "own_transmission", flag="--cost-model", choices=COST_MODELS,
        help="hop price: own_transmission = d/c + (eta+1) l_p/R, the queue and the packet's "
             "own transmission; paper = eq. (5) as written, d/c + eta l_p/R; l_p is the "
             "sender's packet length from its QUEUE_STATUS, or --packet-bytes")
    packet_bytes: int = setting(
        NetworkParams().packet_bytes, flag="--packet-bytes", metavar="B", unit="bytes",
        check=Number(1, MAX_PACKET_BYTES, integer=True),
        help="l_p of a UAV whose QUEUE_STATUS gives no packet length (packet_bytes 0) or "
             "that sent none: its queue's packets and its own transmission (default: the "
             "paper's 512)")
    link_hysteresis_m: float | str = setting(
        HYSTERESIS_AUTO, flag="--link-hysteresis", metavar="M|auto", unit="m",
        check=NumberOr(HYSTERESIS_AUTO, Number(0, MAX_DISTANCE_M)),
        help="a link comes at O_max - M and goes at O_max + M (the same at O_min), so that "
             "fixes wandering by GPS noise do not make links come and go; auto: each link's "
             f"M is {HYSTERESIS_PER_SIGMA:g} times the larger 1-sigma error its two ends' "
             "receivers report in GPS_RAW_INT (0 when neither reports one; "
             "docs/OPERATING.md); 0: the rule as written")
    node_timeout_s: float = setting(DEFAULT_NODE_TIMEOUT_S, flag="--node-timeout", metavar="S",
                                    unit="s", check=Number(0, 86400, low_open=True),
                                    help="a UAV silent this long leaves the graph")
    signing_key: bytes | None = setting(
        None, flag="--signing-key", metavar="FILE", convert=load_signing_key, validate=False,
        help="MAVLink 2 signing key: 32 raw bytes, or a passphrase (SHA-256); attack notices, "
             "flow changes and ROUTE_HOP_REPORT must then be signed, and everything the "
             "service sends is signed")
    signing_keys: SigningKeys | None = setting(
        None, flag="--signing-keys", metavar="DIR", convert=load_signing_keys, validate=False,
        help="per-UAV signing keys: DIR/N.key is UAV N's key, in --signing-key's format "
             "(`mavroute keys` makes them). UAV N must then sign all it sends with its own "
             "key, and no other key can speak as N; --signing-key stays the detector's and "
             "operator's key, and --uavs defaults to DIR's sysids (docs/TRUST.md)")
    accept_unsigned_telemetry: bool = setting(
        True, flag="--accept-unsigned-telemetry", off_flag="--require-signed-telemetry",
        help="with --signing-key, accept unsigned HEARTBEAT, GLOBAL_POSITION_INT and "
             "QUEUE_STATUS (the default; ROUTE_HOP_REPORT must be signed whenever there is a "
             "key)\n"
             "with --signing-key, drop unsigned HEARTBEAT, GLOBAL_POSITION_INT and "
             "QUEUE_STATUS too")
    max_speed_mps: float | None = setting(
        DEFAULT_MAX_SPEED_MPS, flag="--max-speed", metavar="M/S", unit="m/s",
        check=Number(0, MAX_SPEED_MPS, low_open=True),
        help="drop a fix that jumps faster than this from the UAV's last one (counted "
             "too_fast)")
    """None (in code) turns the check off."""
    uavs: frozenset[int] | None = setting(
        None, flag="--uavs", check=sysid_set, convert=frozenset, metavar="LIST", validate=False,
        help="the swarm's sysids, e.g. 1-20,31: a fix from any other sysid is dropped "
             "(not_configured) and it never relays (default: any UAV sysid; docs/TRUST.md)")
    probation_s: float | None = setting(
        None, flag="--probation", metavar="S", unit="s", check=Number(0, 3600),
        help="a UAV relays traffic and its ROUTE_HOP_REPORTs count only once it has sent "
             f"position fixes and telemetry (HEARTBEAT or QUEUE_STATUS) for S seconds in the "
             f"graph; 0 admits it with its first fix (default {SERVE_PROBATION_S:g} s)")
    """None: ``serve`` uses :data:`SERVE_PROBATION_S`; a config built in code (tests, the
    simulator, the replay) admits at once."""
    max_flows: int = same_as(RouterConfig, "max_flows")
    tlog: str | Path | None = setting(None, flag="--tlog", check=output_file,
                                           metavar="FILE", validate=False,
                                           help="record every packet received and sent")
    state_dir: str | Path | None = setting(
        None, flag="--state-dir", metavar="DIR", validate=False,
        help="keep the attacked set, flows and Q-values here and resume from them after a "
             "restart (a corrupt state file is set aside)")
    state_save_interval_s: float = setting(STATE_SAVE_INTERVAL_S, unit="s",
                                           check=Number(0, 3600), no_flag=PACING_NO_FLAG,
                                           help="least time between two state saves")
    q_save_interval_s: float = setting(Q_SAVE_INTERVAL_S, unit="s", check=Number(0, 3600),
                                       no_flag=PACING_NO_FLAG,
                                       help="least time between two saves of the Q-tables")
    debounce_s: float = same_as(RouterConfig, "debounce_s")
    refresh_s: float = same_as(RouterConfig, "refresh_s")
    repeats: int = same_as(RouterConfig, "repeats")
    repeat_interval_s: float = same_as(RouterConfig, "repeat_interval_s")
    status_s: float = setting(DEFAULT_STATUS_S, flag="--status", metavar="S", unit="s",
                              check=Number(0, 86400),
                              help="log a status line with drop counters this often; 0 for "
                                   "never")
    algorithm: str = same_as(RouterConfig, "algorithm")
    episodes: int | None = same_as(RouterConfig, "episodes")
    seed: int = same_as(RouterConfig, "seed")
    tick_s: float = setting(DEFAULT_TICK_S, unit="s", check=Number(0, 1, low_open=True),
                            no_flag="a resolution well under --debounce; the simulator and "
                                    "tests set it in code",
                            help="timer resolution: timeouts, debounce and refresh fire "
                                 "within this of their time (the timer sleeps until the "
                                 "engine's next deadline, and at least this long between "
                                 "steps)")
    learn_in_thread: bool = setting(
        True, no_flag="debugging only: on the event loop a recompute stalls the service",
        help="run recomputes in a worker thread (False: on the event loop)")
    receive_buffer_bytes: int = setting(RECEIVE_BUFFER_BYTES,
                                        check=Number(0, 1 << 30, integer=True),
                                        no_flag="the OS caps it (net.core.rmem_max); "
                                                "tests set it in code",
                                        help="asked of the OS for the listening socket")
    heartbeat_s: float = setting(HEARTBEAT_S, unit="s", check=Number(0, 3600),
                                 no_flag="the dialect's 1 Hz sign of life (docs/PROTOCOL.md); "
                                         "the simulator turns it off in code",
                                 help="period of the HEARTBEAT sent to every address heard; "
                                      "0 turns it off")
    http: tuple[str, int] | None = setting(
        None, flag="--http", check=http_address, metavar="HOST:PORT", validate=False,
        help="also serve the live view, /api/state and /metrics (loopback unless HOST says "
             "otherwise, e.g. 127.0.0.1:8080)")
    http_allow_hosts: tuple[str, ...] = setting(
        (), flag="--http-allow-host", metavar="NAME", repeatable=True, convert=tuple,
        help="also accept requests whose Host is NAME (repeatable); by default only the "
             "--http address, and localhost on loopback, so that no web page can read the "
             "service by DNS rebinding")
    drift_check_s: float = same_as(RouterConfig, "drift_check_s")
    drift_ratio: float = same_as(RouterConfig, "drift_ratio")
    drift_min_excess_s: float = same_as(RouterConfig, "drift_min_excess_s")
    learning: str = same_as(RouterConfig, "learning")
    explore: float = same_as(RouterConfig, "explore")
    prepare: int = same_as(RouterConfig, "prepare")
    paths: int = same_as(RouterConfig, "paths")
    self_load: str = same_as(RouterConfig, "self_load")

    def __post_init__(self):
        check_fields(self)
        if self.o_min_m > self.o_max_m:
            raise ValueError(f"--o-min {self.o_min_m:g} is larger than --o-max "
                             f"{self.o_max_m:g}")
        if self.link_hysteresis_m != HYSTERESIS_AUTO and self.link_hysteresis_m > 0 and \
                2 * self.link_hysteresis_m >= self.o_max_m - self.o_min_m:
            raise ValueError(f"--link-hysteresis {self.link_hysteresis_m:g} must be under half "
                             f"of --o-max minus --o-min")
        for source, dest in self.flows:
            if self.sysid in (source, dest):
                raise ValueError(f"--flow {source}:{dest} names the service's own sysid "
                                 f"{self.sysid}")
        if len(self.flows) > self.max_flows:
            raise ValueError(f"{len(self.flows)} --flow given, more than --max-flows "
                             f"{self.max_flows}")
        if not self.accept_unsigned_telemetry and self.signing_key is None:
            raise ValueError("--require-signed-telemetry needs --signing-key")
        if self.signing_keys is not None:
            self._check_signing_keys()
        if self.uavs is not None and self.sysid in self.uavs:
            raise ValueError(f"--uavs names the service's own sysid {self.sysid}")
        if self.http_allow_hosts and self.http is None:
            raise ValueError("--http-allow-host needs --http")
        self.router_config()  # the router's own checks (--explore needs --learning online)

    def _check_signing_keys(self) -> None:
        keys, where = self.signing_keys, self.signing_keys.directory
        if self.signing_key is None:
            raise ValueError("--signing-keys needs --signing-key: the detector's and "
                             "operator's key (attack notices, flow changes), kept apart from "
                             "the UAVs' keys")
        if self.sysid in keys:
            raise ValueError(f"--signing-keys {where} holds {self.sysid}.key, the service's "
                             f"own sysid: it is no UAV")
        if any(bytes(key) == bytes(self.signing_key) for key in keys.values()):
            raise ValueError(f"--signing-key is also a UAV's key in --signing-keys {where}: "
                             f"that UAV could send notices; give the ground side its own key")
        if self.uavs is not None and not self.uavs <= set(keys):
            missing = ", ".join(map(str, sorted(self.uavs - set(keys))))
            raise ValueError(f"--uavs names {missing} without a key in --signing-keys {where}: "
                             f"every UAV needs its own N.key (`mavroute keys`)")

    def swarm(self) -> frozenset[int] | None:
        """The sysids that may be UAVs: ``--uavs``, else the sysids of ``--signing-keys``,
        else None (any)."""
        if self.uavs is not None or self.signing_keys is None:
            return self.uavs
        return frozenset(self.signing_keys)

    def router_config(self) -> RouterConfig:
        return copy_into(RouterConfig, self, signing_required=self.signing_key is not None)

    def network_params(self) -> NetworkParams:
        return NetworkParams(o_min_m=self.o_min_m, o_max_m=self.o_max_m,
                             packet_bytes=self.packet_bytes, cost_model=self.cost_model,
                             link_hysteresis_m=self.link_hysteresis_m)


@dataclass(slots=True)
class Outbox:
    """What the engine wants done after one call."""

    messages: list[Outgoing] = field(default_factory=list)
    """Messages to send, each with its address (:meth:`Engine.datagrams` encodes them)."""
    recompute_due: bool = False
    """A recompute may be due now: call :meth:`Engine.start_recompute`."""
    state_changed: bool = False
    """Something a restart must not lose changed (save the state)."""
    next_deadline_s: float | None = None
    """Call :meth:`Engine.tick` at this time (None: no timed work)."""
    events: int = 0
    """Events the datagram decoded to (:meth:`Engine.receive`)."""
    prepare_due: bool = False
    """Ask again for a recovery to prepare (:meth:`Engine.next_preparation`): half a round
    passed since there was none (:meth:`Engine.tick` only)."""


@dataclass(frozen=True, slots=True)
class Datagram:
    """Encoded packets for one address, at most :data:`MAX_DATAGRAM_BYTES` together."""

    address: Hashable
    packets: list[bytes]
    messages: list[Outgoing]


class Engine:
    """Codec and router: datagrams and time in, an :class:`Outbox` out.

    Parameters
    ----------
    config : ServiceConfig
    clock : callable
        The wall clock (UNIX seconds), for timestamps only: the codec's signing timestamps,
        ROUTE_NEXT_HOP.time_usec (:meth:`_wall_stamped`) and the wall-clock floor of
        route_version. Every interval, timeout and deadline runs on the ``now`` of each
        call, which must never go back (the service passes a monotonic clock, the replay
        the log's time made monotonic).
    state : dict, optional
        What :meth:`mavroute.state.StateStore.load` returned. Its flows come first, in their
        saved order, then the flows of ``config`` that are new. Raises ValueError for a
        malformed state.
    learn : callable, optional
        The learner (see :class:`~mavroute.control.router.Router`).
    online_params : mavroute.rl.online.OnlineParams, optional
        With ``learning="online"``: the online learner's parameters (None: its defaults
        with ``explore``).
    hold_acks : bool
        Hold each ACK of an applied notice until :meth:`mark_durable` says the state that
        holds it is on disk (:mod:`~mavroute.control.durable`; the service with
        ``state_dir``).

    Attributes
    ----------
    codec : Codec
    router : Router
    nodes : NodeTable
    counters : collections.Counter
        ``datagrams_in``, ``handler_errors`` (events dropped by an internal error),
        ``encode_failed`` and ``heartbeats`` (HEARTBEAT messages queued); the service adds
        its own.
    recomputes : RecomputeLog
        When each recompute was installed and how long it took (:mod:`~mavroute.control.view`).
    """

    def __init__(self, config: ServiceConfig = ServiceConfig(),
                 clock: Callable[[], float] = time.time, state: dict | None = None,
                 learn: Callable | None = None, online_params=None, hold_acks: bool = False):
        self.config = config
        self.counters: Counter[str] = Counter()
        self._acks = DurableAcks(self.counters) if hold_acks else None
        self.codec = Codec(config.sysid, config.compid, signing_key=config.signing_key,
                           accept_unsigned_telemetry=config.accept_unsigned_telemetry,
                           clock=clock, signing_keys=config.signing_keys)
        self.codec.durable_signing_leads = config.state_dir is not None
        self.nodes = NodeTable(config.network_params(), origin=config.origin,
                               default_queue_packets=config.default_queue,
                               node_timeout_s=config.node_timeout_s, own_sysid=config.sysid,
                               max_speed_mps=config.max_speed_mps, uavs=config.swarm(),
                               probation_s=config.probation_s or 0.0)
        router_config = config.router_config()
        if online_params is not None:
            router_config = replace(router_config, online_params=online_params)
        self.router = Router(self.nodes, router_config, learn=learn, wall_clock=clock)
        self._wall = clock
        self._wall_offset_us = 0  # wall clock minus engine time (see _wall_stamped)
        self._errors = LogLimiter(logger)
        self._deadline: tuple[tuple | None, float | None] = (None, None)  # (key, deadline)
        self._next_heartbeat_s = -math.inf if config.heartbeat_s > 0 else None
        self._heard_s: dict[Hashable, float] = {}  # address -> last decoded datagram (HEARTBEAT)
        self.recomputes = RecomputeLog()
        if state is not None:
            self.codec.restore_signing_state(state.get("signing", {}))
            self.router.restore({**state.get("router", {}), "q": state.get("q", {})})
        for source, destination in config.flows:
            try:
                self.router.add_flow(source, destination)
            except ValueError as exc:
                if state is None:
                    raise
                logger.warning("--flow %d:%d not added: %s", source, destination, exc)

    # --- input -----------------------------------------------------------------------------

    def receive(self, datagram: bytes, address: Hashable, now: float) -> Outbox:
        """Decode one datagram from ``address`` and apply its events at ``now``.

        An event whose handling raises is logged (rate-limited, with the traceback), counted
        in ``handler_errors`` and dropped; the other events of the datagram still apply.
        """
        return self.receive_many(((datagram, address),), now)

    def receive_many(self, datagrams: Iterable[tuple[bytes, Hashable]], now: float) -> Outbox:
        """:meth:`receive` for many datagrams at once (``(data, address)`` pairs, in order),
        all at ``now``: one outbox for them all, so the per-call work (the outbox, the
        deadline, the counters) is paid once per batch instead of once per datagram.

        Each datagram is decoded and applied exactly as :meth:`receive` does, in order; the
        outbox's messages are theirs in that order, ``events`` their total. With
        ``hold_acks``, the ACKs of applied notices wait for :meth:`mark_durable`.
        """
        router = self.router
        version = self.state_version
        messages: list[Outgoing] = []
        decode = self.codec.receive
        apply = router.receive
        count = events = 0
        heard = self._heard_s
        for datagram, address in datagrams:
            count += 1
            decoded = decode(datagram, address)
            events += len(decoded)
            if decoded:
                heard[address] = now
                if len(heard) > HEARD_MAX:  # spoofed sources: keep the node table's only
                    heard = self._heard_s = self._heard_of_nodes()
            for event in decoded:
                try:
                    out = apply(event, address, now)
                except Exception:  # noqa: BLE001 - one bad event must not stop the service
                    self._event_failed(event, address, now)
                    continue
                if out:
                    messages += out
        self.counters["datagrams_in"] += count
        if self._acks is not None and messages:
            messages = self._acks.hold(messages, self.state_version)
        deadline, key = self._deadline, router.deadline_key()
        if deadline[0] != key:  # only what the key holds can move it here
            deadline = self._deadline = (key, router.next_deadline_s())
        return Outbox(messages, router.wake, self.state_version != version,
                      _earliest(deadline[1], self._next_heartbeat_s), events)

    def _event_failed(self, event, address, now: float) -> None:
        self.counters["handler_errors"] += 1
        msgid = event.msgid
        self._errors.log(logging.ERROR, ("event", type(event)), now,
                         "internal error handling %s (msgid %s) from sysid %s at %s: dropped "
                         "(%d so far)", type(event).__name__, msgid,
                         getattr(event, "sysid", "?"), address, self.counters["handler_errors"],
                         exc_info=True)

    def tick(self, now: float) -> Outbox:
        """Do the timed work due at ``now`` (timeouts, link check, debounce, repeats, refresh,
        HEARTBEAT, the prepare round)."""
        router = self.router
        version = router.state_version
        messages = router.tick(now)
        messages += self._heartbeats(now)
        prepare_due = router.preparation_due(now)  # before the deadline: it takes its own
        return Outbox(messages, router.wake, router.state_version != version,
                      self.next_deadline_s(), prepare_due=prepare_due)

    def next_deadline_s(self) -> float | None:
        """When :meth:`tick` next has work (None: none): the earliest deadline of the router's
        parts (:meth:`Router.next_deadline_s`) and the HEARTBEAT."""
        deadline = self.router.next_deadline_s()
        self._deadline = (self.router.deadline_key(), deadline)
        return _earliest(deadline, self._next_heartbeat_s)

    # --- HEARTBEAT (the service is a MAVLink component) -------------------------------------

    def _heartbeats(self, now: float) -> list[Outgoing]:
        """The HEARTBEAT due at ``now``: one to every address the node table holds that was
        heard within the node timeout, else none.

        Sent every ``heartbeat_s`` from the service's sysid/compid as MAV_TYPE_ONBOARD_CONTROLLER
        with MAV_AUTOPILOT_INVALID, so ground stations and MAVSDK discover the service. The
        addresses are at most one per sysid (the node table's), each sent one copy; one silent
        for longer than ``node_timeout_s`` gets none until it is heard again.
        """
        due = self._next_heartbeat_s
        if due is None or now < due:
            return []
        self._next_heartbeat_s = now + self.config.heartbeat_s
        beat = Heartbeat(self.config.sysid, self.config.compid, MAV_TYPE_ONBOARD_CONTROLLER,
                         MAV_AUTOPILOT_INVALID, 0, 0, MAV_STATE_ACTIVE, 3)
        cutoff_s = now - self.nodes.node_timeout_s
        heard = self._heard_s = {a: t for a, t in self._heard_s.items() if t >= cutoff_s}
        addresses: dict[Hashable, int] = {}  # address -> its first sysid (whose key signs)
        for sysid, where in sorted(self.nodes.addresses.items()):
            if where in heard:
                addresses.setdefault(where, sysid)
        self.counters["heartbeats"] += len(addresses)
        return [Outgoing(beat, where, sysid) for where, sysid in addresses.items()]

    def _heard_of_nodes(self) -> dict[Hashable, float]:
        """The heard times of the node table's addresses alone (what a HEARTBEAT can go to)."""
        addresses = set(self.nodes.addresses.values())
        return {a: t for a, t in self._heard_s.items() if a in addresses}

    def flush(self) -> None:
        """The input has ended: count what the codec still holds as dropped."""
        self.codec.flush()

    # --- recompute -------------------------------------------------------------------------

    @property
    def busy(self) -> bool:
        """True while a recompute job is in flight."""
        return self.router.busy

    def start_recompute(self, now: float) -> RecomputeJob | None:
        """The recompute due now, or None (see :meth:`Router.start_recompute`)."""
        job = self.router.start_recompute(now)
        self.next_deadline_s()  # a full job takes the link change in
        return job

    def finish_recompute(self, result: RecomputeResult, now: float) -> Outbox:
        """Install a finished job; the outbox holds its ROUTE_NEXT_HOP updates."""
        router = self.router
        messages = router.finish_recompute(result, now)
        if result.drifted:  # a drift check that kept every path installed nothing
            self.recomputes.record(router.route_version, result.compute_s, now)
        return Outbox(messages, router.wake, True, self.next_deadline_s())

    def complete_report(self, result: RecomputeResult) -> RecomputeReport | None:
        """Add the optimality gap to the job's report and log it (after the send)."""
        return self.router.complete_report(result)

    def next_preparation(self, now: float) -> RecomputeJob | None:
        """A recovery to learn before its notice, or None (:meth:`Router.next_preparation`);
        after None, an :meth:`tick` outbox says when to ask again (``prepare_due``), and
        :meth:`next_deadline_s` has that time."""
        job = self.router.next_preparation(now)
        self.next_deadline_s()
        return job

    def keep_prepared(self, job: RecomputeJob, result: RecomputeResult, now: float) -> bool:
        """Keep a prepared recovery (:meth:`Router.keep_prepared`)."""
        return self.router.keep_prepared(job, result, now)

    def take_prepared(self, job: RecomputeJob, now: float) -> RecomputeResult | None:
        """The prepared result of the job just started, or None (:meth:`Router.take_prepared`)."""
        return self.router.take_prepared(job, now)

    def abandon(self, job: RecomputeJob | None = None) -> bool:
        """Forget an in-flight job that failed (None: whichever is in flight); its flows stay
        due. False when it is not the job in flight (or none is): nothing changes."""
        job = job if job is not None else self.router.in_flight
        if job is None or not self.router.abandon(job):
            return False
        self.next_deadline_s()
        return True

    def recompute_now(self, now: float) -> Outbox:
        """Start, run and finish every due recompute here and now (replay and tests)."""
        router = self.router
        version = router.state_version
        messages = router.recompute_now(now)
        return Outbox(messages, False, router.state_version != version, self.next_deadline_s())

    # --- output ----------------------------------------------------------------------------

    def datagrams(self, messages: Iterable[Outgoing], now: float | None = None
                  ) -> list[Datagram]:
        """Encode ``messages``; join the packets for one address in datagrams of at most
        :data:`MAX_DATAGRAM_BYTES`.

        With ``now`` (the engine time of the send), ROUTE_NEXT_HOP.time_usec is given in
        the wall clock (see :meth:`_wall_stamped`).

        One datagram is never reordered against itself, so a UAV that checks signatures
        accepts every packet of it (two datagrams swapped on the way would make it refuse the
        older one as a replay), and a burst costs one send per UAV. A message that cannot be
        encoded is logged and counted (``encode_failed``).
        """
        by_address: dict[Hashable, list[tuple[bytes, Outgoing]]] = {}
        if now is not None:
            messages = self._wall_stamped(messages, now)
        for item in messages:
            try:
                data = self.codec.encode(item.event, item.for_sysid)
            except (ValueError, TypeError, struct.error) as exc:
                self.counters["encode_failed"] += 1
                logger.error("cannot encode %r: %s", item.event, exc)
                continue
            by_address.setdefault(item.address, []).append((data, item))
        out = []
        for where, encoded in by_address.items():
            packets: list[bytes] = []
            items: list[Outgoing] = []
            size = 0
            for data, item in encoded:
                if packets and size + len(data) > MAX_DATAGRAM_BYTES:
                    out.append(Datagram(where, packets, items))
                    packets, items, size = [], [], 0
                packets.append(data)
                items.append(item)
                size += len(data)
            out.append(Datagram(where, packets, items))
        return out

    # --- clocks ----------------------------------------------------------------------------

    def _wall_stamped(self, messages: Iterable[Outgoing], now: float) -> list[Outgoing]:
        """``messages`` with each ROUTE_NEXT_HOP.time_usec moved from engine time to the
        wall clock (the ``clock`` given at construction).

        The engine's ``now`` is monotonic (every timer runs on it); the router stamps routes
        with it. Here the stamp becomes the same instant on the wall clock as it reads at
        ``now``, so a stepped wall clock changes the stamps, never a timer. The offset
        between the clocks is sticky: it moves only when they drift apart by more than
        :data:`WALL_STEP_S`, so a refresh re-sends the very stamp its route was first sent
        with. When the two clocks agree (the replay), nothing changes.
        """
        offset_s = self._wall() - now
        if abs(offset_s - self._wall_offset_us / 1e6) > WALL_STEP_S:
            self._wall_offset_us = round(offset_s * 1e6)
        offset_us = self._wall_offset_us
        if offset_us == 0:
            return list(messages)
        out = []
        for item in messages:
            event = item.event
            if isinstance(event, RouteUpdate):
                item = Outgoing(replace(event, time_usec=min(max(0, event.time_usec + offset_us),
                                                             (1 << 64) - 1)), item.address,
                                item.for_sysid)
            out.append(item)
        return out

    # --- views and state -------------------------------------------------------------------

    def drops(self) -> Counter:
        """Everything dropped, by reason: the codec's frames, the node table's events, the
        hop reports refused (:data:`~mavroute.control.measured.DROP_REASONS`) and the hops
        the forwarded rates could not count (:data:`~mavroute.control.selfload.DROP_REASONS`)."""
        return (self.codec.drops + self.nodes.drops + self.router.measured.drops
                + self.router.rates.drops)

    @property
    def state_version(self) -> int:
        """Grows on every change a restart must not lose (a signing lead to save too)."""
        return self.router.state_version + self.codec.signing_lead_version

    def mark_durable(self, version: int) -> list[Outgoing]:
        """State ``version`` (a :attr:`state_version`) is on disk: the held ACKs it makes
        true, to send now (none without ``hold_acks``)."""
        return [] if self._acks is None else self._acks.mark_durable(version)

    @property
    def durable_version(self) -> int:
        """The newest state version :meth:`mark_durable` was told of (-1: none)."""
        return -1 if self._acks is None else self._acks.durable_version

    @property
    def held_acks(self) -> int:
        """ACKs waiting for the state that holds their notice to be durable."""
        return 0 if self._acks is None else len(self._acks)

    def drop_held_acks(self) -> int:
        """The state will never be durable (the final save failed): drop the held ACKs,
        never sent as if durable; returns how many (``acks_dropped``)."""
        return 0 if self._acks is None else self._acks.drop()

    @property
    def q_version(self) -> tuple[int, int]:
        """Changes whenever a Q-table may have (:attr:`Router.q_version`)."""
        return self.router.q_version

    @property
    def route_version(self) -> int:
        """Version of the last recompute installed (0 before the first)."""
        return self.router.route_version

    @property
    def link_check_s(self) -> float:
        """Least time between two comparisons of the link set (a change is routed at most
        this plus ``debounce_s`` after it)."""
        return self.router.link_check_s

    def count(self, name: str) -> int:
        """The counter ``name`` of the engine or of its router (``recomputes``,
        ``hop_reports``, ``notices_accepted``, ...; 0 when never counted)."""
        return self.counters[name] or self.router.counters[name]

    def flows(self) -> list:
        """The flows routed (:class:`~mavroute.control.flows.FlowState`), in the order added."""
        return list(self.router.flows.values())

    def q_destinations(self) -> list[int]:
        """The destinations that have a Q-table (the warm starts a restart keeps)."""
        return self.router.q_destinations()

    def reports(self) -> list[RecomputeReport]:
        """The last recompute reports (:data:`~mavroute.control.config.REPORT_MEMORY`),
        newest last."""
        return list(self.router.reports)

    def path_delay_s(self, flow: Flow, now: float) -> float:
        """The delay of ``flow``'s pushed path on the swarm at ``now`` (inf: none)."""
        return self.router.path_delay_s(flow, now)

    def snapshot(self, q: bool) -> tuple[dict, dict | None]:
        """(state for :meth:`mavroute.state.StateStore.save`, its Q-tables or None)."""
        router_state = self.router.snapshot(q=q)
        tables = router_state.pop("q", None)
        return {"router": router_state, "signing": self.codec.signing_state()}, tables


def _earliest(*deadlines: float | None) -> float | None:
    """The earliest of ``deadlines`` that is not None (None when all are)."""
    return min((d for d in deadlines if d is not None), default=None)
