"""Routing modes in the field world: delivery, delay, recovery in the data plane, cost.

``mavroute experiment field`` runs every routing mode on the field world of :mod:`sim.world`
(real queues, SNR-based loss, random-waypoint flight, noisy, late and lost telemetry, a lossy,
late control channel, the ground truth kept) under a few conditions, on the same seeds for every
mode, and measures per run. The headline measures do not depend on the mode's own congestion:

- ``delivery_ratio``: of the packets created in the measured window, those delivered;
  ``goodput_per_s``: those delivered per second of the window;
- ``mean_delay_s`` and ``p95_delay_s``: end-to-end delay of the delivered ones;
- ``over_zero_load``: mean of delay / (Dijkstra on the true links at the packet's creation
  with every queue empty) - 1, the same denominator for every mode
  (``zero_load_optimum_s`` is its mean);
- ``over_optimum`` (diagnostic only): the same over Dijkstra on the true state with the true
  queues, a denominator the mode's own congestion inflates;
- ``stranded``: packets dropped for want of a usable next hop at a UAV other than their
  source (they had been forwarded there);
- ``recovery_data_s`` (attacked runs): per cut flow (one whose path under the mode crossed a
  victim at the strike), from the strike to the delivery of its first packet over a path that
  avoids every destroyed UAV, averaged over the run's cut flows; a cut flow that never
  recovers counts the rest of the run (a lower bound) and is counted in ``unrecovered_flows``;
  flows the attack disconnects are left out. ``lost_in_recovery``: packets of the cut flows
  created between the strike and that delivery and never delivered;
- ``recovery_s``: the older control-plane-like measure (until every flow delivers again);
- ``control_per_s``: the mode's control messages per simulated second.

The swarm (:func:`swarm`): :data:`N_UAVS` UAVs in the paper's 1 km square at 130-140 m, the
paper's link rule and radio, and packets of :data:`PACKET_BYTES` on the air (100 times the
paper's 512 B), so a hop takes milliseconds instead of about 70 microseconds: saturating load is
then a few hundred packets per second, which a pure-Python event loop runs in seconds. Each hop
loses a packet with the probability of a 512-B packet (:class:`ScaledPacketLinks`; the loss
curve of :mod:`sim.loss` is stated for the paper's size). Every mode is told that size (the
learner modes' model, the service's QUEUE_STATUS), so its model's units match the world's.
:data:`FLOWS` random connected flows carry Poisson traffic, the offered load split evenly.
Telemetry: a fix every 0.5 s per UAV, 5 m GPS noise per axis, 10 % lost, 0.1-0.15 s late.

One information set and one cost of control for every mode: every control message (push,
notice, ACK, QUEUE_STATUS, hop report, flow request, hello, link-state flood hop, Q-routing
reply) crosses a separate control channel (:data:`CONTROL`: :mod:`sim.control`) with the same
latency and loss; QUEUE_STATUS every 0.5 s from every UAV for every mode that uses it; a
ground-station plan or recompute takes the CPU time it really took before its pushes leave;
hops are priced with the packet's own transmission (``own_transmission``,
:data:`mavroute.topology.COST_MODELS`) by the service, the learner modes and link state; link
state and Q-routing sense neighbours by hellos every :data:`HELLO_INTERVAL_S` with RFC 5148
jitter and lose them after 3 silent intervals. An attack notice is sent over the channel and
re-sent on the schedule of :mod:`mavroute.client` until its ACK comes back. Every UAV of
every mode keeps a packet it was forwarded and has no usable next hop for up to
:data:`ROUTE_WAIT_S` before
dropping it (:attr:`sim.world.FieldConfig.route_wait_s`).

Conditions: one factor at a time around :data:`BASE` (speed, offered load, loss, attack);
:data:`DEFAULT_GRID` is small, ``--full`` runs :data:`FULL_GRID`; ``--modes`` and
``--conditions`` (labels as in field.md) select a subset. Attacks (:data:`ATTACK_K` UAVs, never
a flow's endpoint) strike at a time drawn per seed uniformly in ``[attack_s, attack_s +``
:data:`ATTACK_SPREAD_S` ``)``, the same for every mode and random against every periodic clock
(hellos, plans, refresh, QUEUE_STATUS): ``static``, the top NIRM of the true graph at that
instant (:func:`mavroute.importance.attack_targets`); ``sequential``, one UAV at a time
:data:`SEQUENTIAL_GAP_S` apart, re-ranked on the graph left; ``relays``, the top NIRM among the
relays of the flows' current paths under the mode being measured. The ground-station modes
receive the attack notice over the control channel; Q-routing and link state learn of it from
their own hellos.

Modes (:data:`MODES`): static shortest paths on zero-load delays; Boyan-Littman Q-routing as
published (estimates start at 0) and with the zero-load initialisation (``q_routing_zero_load``);
OLSR-like link state; the paper's Sarsa(lambda), Sarsa and Q-learning with the paper's
parameters and the tuned ones (:class:`sim.learner_modes.LearnerMode`, planning every second on
the reported picture); and the service's model-based and online modes
(:class:`sim.service_mode.ServiceMode`) where this tree's service runs them
(:func:`service_modes`).

Statistics (:mod:`mavroute.stats`): the mean over seeds with its Student-t 95 % interval, and
paired differences against a reference mode seed by seed, "no difference" when the interval
covers 0.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
from scipy.sparse.csgraph import connected_components

from .. import importance, stats
from ..rl.train import PAPER_ALGORITHMS
from ..topology import NetworkParams, build_topology, geometric_links, distance_matrix_m
from ..argtypes import UsageError
from .common import RunConfig, new_figure, save_figure, summary_columns, write_csv

NAME = "field"
DESCRIPTION = ("routing modes in the field world: delivery, delay over the true optimum, "
               "recovery and control cost against speed, load, loss and attacks")
DEFAULT_SEEDS = 3
"""Seeds when ``--seeds`` is not given (the field runs are long)."""

N_UAVS = 20
FLOWS = 6
PACKET_BYTES = 51_200
"""l_p on the air: the paper's 512 B times 100 (module docstring)."""
LOSS_PACKET_BYTES = 512
"""The packet size the loss is drawn for (the paper's)."""
TELEMETRY = dict(telemetry_period_s=0.5, gps_sigma_m=5.0, telemetry_loss=0.1,
                 telemetry_latency_s=0.1, telemetry_jitter_s=0.05)
PLAN_INTERVAL_S = 1.0
"""How often the learner modes plan."""
LOADS_PPS = {"light": 50.0, "medium": 200.0, "heavy": 400.0, "saturating": 800.0}
"""Offered load (packets per second, over all flows) by name."""
SPEEDS_MPS = (0.0, 5.0, 10.0, 20.0)
LOSSES = ("off", "on")
"""``on``: the Rayleigh BPSK curve of :mod:`sim.loss`; ``off``: no link loses a packet."""
ATTACKS = ("none", "static", "sequential", "relays")
ATTACK_K = 2
"""UAVs destroyed by an attack (10 % of 20)."""
SEQUENTIAL_GAP_S = 2.0
ATTACK_SPREAD_S = 2.0
"""An attack strikes uniformly within this long after ``Timing.attack_s`` (the longest
periodic clock of any mode: the hello interval)."""
HELLO_INTERVAL_S = 2.0
"""Link state's and Q-routing's HELLO_INTERVAL (OLSR's default)."""
CONTROL_LATENCY_S = 0.02
CONTROL_JITTER_S = 0.02
CONTROL_LOSS = 0.05
"""Each control transmission (one air hop, or the ground link) arrives 20-40 ms late or is
lost with this probability (:class:`sim.control.ControlConfig`)."""
ROUTE_WAIT_S = 1.0
"""How long every UAV, in every mode, keeps a packet it was forwarded and has no usable next
hop for before
dropping it (:attr:`sim.world.FieldConfig.route_wait_s`), asking its mode again every
:data:`ROUTE_RETRY_S`."""
ROUTE_RETRY_S = 0.05
RECOVERY_WINDOW_S = 1.0
RECOVERED_SHARE = 0.75


@dataclass(frozen=True)
class Condition:
    """One condition of the grid."""

    speed_mps: float = 5.0
    load: str = "medium"
    loss: str = "on"
    attack: str = "none"

    @property
    def label(self) -> str:
        return (f"{self.speed_mps:g} m/s, {self.load} ({LOADS_PPS[self.load]:g} packets/s), "
                f"loss {self.loss}, attack {self.attack}")

    def short(self, base: "Condition") -> str:
        """The factors that differ from ``base``, or "base"."""
        changed = []
        if self.speed_mps != base.speed_mps:
            changed.append(f"speed {self.speed_mps:g} m/s")
        if self.load != base.load:
            changed.append(f"load {self.load} ({LOADS_PPS[self.load]:g}/s)")
        if self.loss != base.loss:
            changed.append(f"loss {self.loss}")
        if self.attack != base.attack:
            changed.append(f"attack {self.attack}")
        return ", ".join(changed) or "base"


@dataclass(frozen=True)
class Timing:
    """The run's clock (simulated seconds)."""

    duration_s: float = 12.0
    """Arrivals from 0 to here."""
    warmup_s: float = 3.0
    """Packets created before this are not measured."""
    attack_s: float = 6.0
    drain_s: float = 2.0
    """The world runs this long after the last arrival."""


BASE = Condition()
TIMING = Timing()
FULL_TIMING = TIMING
"""The full grid runs as long as the default one (a longer run would change little but the
CPU bill on a shared machine)."""
QUICK_TIMING = Timing(duration_s=3.5, warmup_s=1.5, attack_s=2.0, drain_s=0.5)


def one_at_a_time(speeds=(), loads=(), losses=(), attacks=()) -> list[Condition]:
    """:data:`BASE` and, for each factor, BASE with that factor changed to each value given."""
    grid = [BASE]
    grid += [replace(BASE, speed_mps=float(s)) for s in speeds]
    grid += [replace(BASE, load=x) for x in loads]
    grid += [replace(BASE, loss=x) for x in losses]
    grid += [replace(BASE, attack=x) for x in attacks]
    return list(dict.fromkeys(grid))


DEFAULT_GRID = one_at_a_time(speeds=(0.0, 20.0), loads=("light", "saturating"),
                             losses=("off",), attacks=("static", "relays"))
FULL_GRID = one_at_a_time(speeds=SPEEDS_MPS, loads=tuple(LOADS_PPS), losses=LOSSES,
                          attacks=ATTACKS)
QUICK_GRID = [BASE, replace(BASE, attack="static")]

LEARNER_MODES = tuple(f"{a}-{p}" for a in PAPER_ALGORITHMS for p in ("paper", "tuned"))
SERVICE_MODES = ("service_model", "service_online", "service_model_paths1")
"""The service with ``--learning model`` and ``online`` at the engine's default
``--paths``, and the model one with ``--paths 1`` (a single next hop, the paper's method), so
that multipath and single path run paired in the same run."""
MODES = ("shortest_path", "q_routing", "q_routing_zero_load", "link_state", *LEARNER_MODES,
         *SERVICE_MODES)
REFERENCE = "link_state"
"""The mode every other is compared with, seed by seed, in field.md."""
QUICK_MODES = ("shortest_path", "q_routing", "link_state", "sarsa-lambda-tuned", "service_model")


def service_modes() -> tuple[str, ...]:
    """The service modes of :data:`SERVICE_MODES` this tree can run: :mod:`sim.service_mode`
    must be present, and the online one needs the service's ``learning`` setting."""
    try:
        import sim.service_mode  # noqa: F401
    except ImportError:
        return ()
    from ..control.engine import ServiceConfig

    online = "learning" in ServiceConfig.__dataclass_fields__
    return SERVICE_MODES if online else ("service_model", "service_model_paths1")


def network() -> NetworkParams:
    """The paper's link rule and radio with the packets of :data:`PACKET_BYTES`."""
    return NetworkParams(packet_bytes=PACKET_BYTES)


def scaled_links(mobility, loss_on: bool):
    """:class:`ScaledPacketLinks` on ``mobility`` with the loss curve on or off."""
    from sim.loss import LossModel
    from sim.world import RadioLinks

    class ScaledPacketLinks(RadioLinks):
        """Radio links whose loss is that of a :data:`LOSS_PACKET_BYTES` packet whatever the
        size sent (the airtime is the size's)."""

        def loss_probability(self, i: int, j: int, packet_bytes: int) -> float:
            return float(self.per[i, j])

    return ScaledPacketLinks(mobility, NetworkParams(packet_bytes=LOSS_PACKET_BYTES),
                             LossModel(enabled=loss_on))


def swarm(seed: int, n: int = N_UAVS, flows: int = FLOWS) -> tuple[np.ndarray, list]:
    """Start positions (connected under the link rule) and ``flows`` random flows of ``seed``.

    Positions are redrawn until the swarm is connected (at most 100 draws; the last is kept).
    Flows are distinct ordered pairs of distinct UAVs, drawn uniformly.
    """
    from sim.mobility import Area

    rng = np.random.default_rng([seed, 11])
    params = network()
    for _ in range(100):
        positions = Area().sample_m(rng, n)
        links = geometric_links(distance_matrix_m(positions), params.o_min_m, params.o_max_m)
        if connected_components(links, directed=False)[0] == 1:
            break
    pairs = [(s, d) for s in range(n) for d in range(n) if s != d]
    picks = rng.choice(len(pairs), size=min(flows, len(pairs)), replace=False)
    return positions, [pairs[int(k)] for k in picks]


def make_mode(name: str, flows: list, params: NetworkParams):
    """The routing mode ``name`` of :data:`MODES` for ``flows``."""
    from sim.learner_modes import LearnerMode
    from sim.linkstate import LinkState
    from sim.modes import ShortestPath
    from sim.qrouting import QRouting

    if name == "shortest_path":
        return ShortestPath(metric="delay")
    if name in ("q_routing", "q_routing_zero_load"):
        from sim.qrouting import QRoutingConfig

        initial = "zero_load" if name.endswith("zero_load") else "constant"
        return QRouting(QRoutingConfig(initial=initial), hello_interval_s=HELLO_INTERVAL_S)
    if name == "link_state":
        return LinkState(hello_interval_s=HELLO_INTERVAL_S)
    if name in LEARNER_MODES:
        algorithm, preset = name.rsplit("-", 1)
        return LearnerMode(flows, algorithm, preset, interval_s=PLAN_INTERVAL_S, network=params)
    if name in SERVICE_MODES:
        from sim.service_mode import ServiceMode

        learning, _, paths = name.split("_", 1)[1].partition("_paths")
        return ServiceMode(learning, flows=flows, paths=int(paths) if paths else None)
    raise ValueError(f"unknown mode {name!r}; choose from {', '.join(MODES)}")


# --- the attacks --------------------------------------------------------------------------

def true_topology(world, params: NetworkParams):
    """The true swarm now as a :class:`~mavroute.topology.Topology` (ids are indices)."""
    n = world.n
    return build_topology(range(n), world.links.positions_m, np.zeros(n), params,
                          attacked=sorted(world.links.down))


def current_path(mode, source: int, destination: int, now_s: float, n: int) -> list[int]:
    """The path a packet from ``source`` would follow now under ``mode`` (may stop short;
    where a mode splits, the hops it would price a packet at, without counting a pick)."""
    path = [source]
    while path[-1] != destination and len(path) <= n:
        hop = mode.provisional_hop(path[-1], destination, now_s)
        if hop is None or hop in path:
            break
        path.append(hop)
    return path


def choose_victims(world, mode, attack: str, k: int, flows: list, params: NetworkParams,
                   now_s: float) -> list[int]:
    """The ``k`` UAVs ``attack`` destroys now (``sequential`` chooses one: see the caller)."""
    topo = true_topology(world, params)
    ends = {u for flow in flows for u in flow}
    order = importance.attack_targets(topo, world.n, protected=ends)
    if attack == "relays":
        relays = {u for s, d in flows for u in quiet_path(mode, s, d, now_s, world.n)[1:]
                  if u not in ends}
        first = [u for u in order if u in relays]
        return (first + [u for u in order if u not in relays])[:k]
    return order[:k]


ATTACKER_SYSID = 252
"""The sysid the attack notices come from (as in the benchmarks' simulator)."""


def notify(world, victims: list[int], now_s: float) -> None:
    """Send one ROUTE_ATTACK_NOTICE per victim to a ground-station mode over the control
    channel, re-sent after :func:`mavroute.client.retry_delay_s` until its ACK comes back (at
    most :data:`mavroute.client.DEFAULT_TIMEOUT_S`).

    A :class:`sim.learner_modes.LearnerMode` takes it as
    :meth:`~sim.learner_modes.LearnerMode.on_attack`; a :class:`sim.service_mode.ServiceMode`
    as the encoded notice into its engine (:meth:`~sim.service_mode.ServiceMode.receive_notice`),
    whose ACK goes back. Q-routing and link state get nothing: they learn of the loss from
    their own hellos.
    """
    mode = world.mode
    if not hasattr(mode, "on_attack") and getattr(mode, "engine", None) is None:
        return
    for victim in victims:
        _Notice(world, victim, now_s).send(now_s)


class _Notice:
    """One attack notice in flight: sent, re-sent until its ACK arrives or it times out."""

    def __init__(self, world, victim: int, now_s: float):
        self.world, self.victim, self.start_s = world, victim, now_s
        self.seq = (round(now_s * 1000) + victim) % 65536
        self.sends = 0
        self.acked = False

    def _count(self) -> None:
        mode = self.world.mode
        if not hasattr(mode, "on_attack"):      # the learner modes count the channel's
            mode.control_messages += 1

    def send(self, now_s: float) -> None:
        from sim.control import mavlink_bytes

        from ..client import DEFAULT_TIMEOUT_S, retry_delay_s

        if self.acked or now_s - self.start_s > DEFAULT_TIMEOUT_S:
            return
        self.sends += 1
        self._count()
        self.world.control.send("notice", self._arrive, size_bytes=mavlink_bytes("notice"))
        self.world.call_at(now_s + retry_delay_s(self.sends), self.send)

    def _arrive(self, now_s: float) -> None:
        from sim.control import mavlink_bytes

        mode = self.world.mode
        if hasattr(mode, "on_attack"):
            mode.on_attack([self.victim], now_s)
            acked = True
        else:
            from sim.service_mode import EPOCH_S

            from ..link.codec import Codec
            from ..link.events import STATE_ATTACKED, AttackNotice

            notice = AttackNotice(ATTACKER_SYSID, 1, round((EPOCH_S + self.start_s) * 1e6),
                                  self.seq, mode.ids[self.victim], STATE_ATTACKED)
            acked = bool(mode.receive_notice(Codec(ATTACKER_SYSID, 1).encode(notice),
                                             ("attacker", ATTACKER_SYSID), now_s))
        if acked:
            self._count()
            self.world.control.send("ack", self._acked, size_bytes=mavlink_bytes("ack"))

    def _acked(self, now_s: float) -> None:
        self.acked = True


def schedule_attack(world, attack: str, at_s: float, flows: list, params: NetworkParams,
                    log: list) -> None:
    """Schedule ``attack`` on ``world`` from ``at_s``; each strike goes to ``log`` as
    (time, victims, the indices of the flows whose path under the mode crossed a victim)."""
    if attack == "none":
        return
    if attack not in ATTACKS:
        raise ValueError(f"unknown attack {attack!r}; choose from {', '.join(ATTACKS)}")

    def strike(now_s: float, count: int) -> None:
        mode = world.mode
        victims = choose_victims(world, mode, attack, count, flows, params, now_s)
        hit = set(victims)
        cut = [k for k, (s, d) in enumerate(flows)
               if hit & set(quiet_path(mode, s, d, now_s, world.n))]
        for v in victims:
            world.destroy(v)
        log.append((now_s, victims, cut))
        notify(world, victims, now_s)

    if attack == "sequential":
        for j in range(ATTACK_K):
            world.call_at(at_s + j * SEQUENTIAL_GAP_S, lambda t: strike(t, 1))
    else:
        world.call_at(at_s, lambda t: strike(t, ATTACK_K))


def quiet_path(mode, source: int, destination: int, now_s: float, n: int) -> list[int]:
    """:func:`current_path` without side effects: a service-mode UAV does not ask for a flow
    because the experiment looked at its table."""
    auto = getattr(mode, "auto_flows", None)
    if auto is not None:
        mode.auto_flows = False
    try:
        return current_path(mode, source, destination, now_s, n)
    finally:
        if auto is not None:
            mode.auto_flows = auto


def attack_time_s(seed: int, timing: "Timing") -> float:
    """When the (first) strike of seed ``seed`` falls: uniform in ``[attack_s, attack_s +``
    :data:`ATTACK_SPREAD_S` ``)``, the same for every mode."""
    return timing.attack_s + float(np.random.default_rng([seed, 14]).random()) * ATTACK_SPREAD_S


# --- one run ------------------------------------------------------------------------------

def arrivals(flows: list, rate_pps: float, until_s: float, seed: int) -> tuple[np.ndarray, ...]:
    """Poisson arrivals of ``rate_pps`` in all, split evenly over ``flows``, sorted by time.

    Returns (times_s, flow index of each packet)."""
    rng = np.random.default_rng([seed, 13])
    times, which = [], []
    for k in range(len(flows)):
        t = rng.exponential(len(flows) / rate_pps, size=int(3 * rate_pps * until_s + 50))
        t = np.cumsum(t)
        t = t[t < until_s]
        times.append(t)
        which.append(np.full(len(t), k))
    times, which = np.concatenate(times), np.concatenate(which)
    order = np.argsort(times, kind="stable")
    return times[order], which[order]


def recovery(created_s: np.ndarray, flow_of: np.ndarray, delivered: np.ndarray, flows: list,
             since_s: float, end_s: float, reachable: Sequence[bool]) -> tuple[float, int]:
    """(recovery time, flows never recovered) after an attack at ``since_s`` (module docstring).

    ``reachable[k]``: flow k still had a path on the true graph just after the attack; the
    others are left out (no mode can recover them).
    """
    worst, never = 0.0, 0
    for k in range(len(flows)):
        if not reachable[k]:
            continue
        sel = (flow_of == k) & (created_s >= since_s)
        t, ok = created_s[sel], delivered[sel]
        found = None
        for i in range(len(t)):
            if t[i] + RECOVERY_WINDOW_S > end_s:
                break
            window = ok[i:][t[i:] < t[i] + RECOVERY_WINDOW_S]
            if ok[i] and window.mean() >= RECOVERED_SHARE:
                found = t[i] - since_s
                break
        if found is None:
            never += 1
            found = end_s - since_s
        worst = max(worst, found)
    return worst, never


def data_plane_recovery(deliveries, created_s: np.ndarray, flow_of: np.ndarray,
                        delivered: np.ndarray, strikes: list, end_s: float,
                        connected: Sequence[bool]) -> tuple[float, int, int, int]:
    """(mean recovery over cut flows, packets lost in recovery, cut flows, never recovered).

    ``strikes``: (time, victims, cut flow indices) per strike; the victims of a strike and of
    every earlier one are the destroyed UAVs its cut flows must avoid. A cut flow recovers at
    the delivery of its first packet, after the strike, over a path with no destroyed UAV;
    lost in recovery are its packets created from the strike to that packet's delivery and
    never delivered. ``connected[k]``: flow k's ends were still connected after the attack
    (the others are left out). A flow that never recovers counts ``end_s`` - strike.
    """
    times, lost, cut_flows, never = [], 0, 0, 0
    dead: set[int] = set()
    by_flow: dict[int, list] = {}
    pairs = {}
    for strike_s, victims, cut in strikes:
        dead |= set(victims)
        for k in cut:
            if not connected[k]:
                continue
            pairs[k] = (strike_s, frozenset(dead))
    for d in deliveries:
        k = int(flow_of[d.packet_id])
        if k in pairs:
            by_flow.setdefault(k, []).append(d)
    for k, (strike_s, gone) in pairs.items():
        cut_flows += 1
        good = [d.delivered_s for d in by_flow.get(k, ())
                if d.delivered_s > strike_s and not gone & set(d.path)]
        if good:
            back_s = min(good)
        else:
            back_s = end_s
            never += 1
        times.append(back_s - strike_s)
        sel = (flow_of == k) & (created_s >= strike_s) & (created_s < back_s)
        lost += int((sel & ~delivered).sum())
    return (float(np.mean(times)) if times else math.nan), lost, cut_flows, never


def run_one(mode_name: str, seed: int, condition: dict, timing: dict, n: int = N_UAVS,
            flows_count: int = FLOWS, route_wait_s: float | None = None) -> dict:
    """One run of ``mode_name`` under ``condition`` (a :class:`Condition` as a dict) and
    ``timing`` (a :class:`Timing` as a dict); the row of the raw CSV. ``route_wait_s``:
    ``--route-wait`` (default :data:`ROUTE_WAIT_S`)."""
    from sim.control import ControlConfig
    from sim.mobility import RandomWaypoint
    from sim.world import FieldConfig, FieldWorld

    cond, tm = Condition(**condition), Timing(**timing)
    params = network()
    positions, flows = swarm(seed, n, flows_count)
    mobility = RandomWaypoint(positions, cond.speed_mps, np.random.default_rng([seed, 12]))
    links = scaled_links(mobility, cond.loss == "on")
    mode = make_mode(mode_name, flows, params)
    control = ControlConfig(CONTROL_LATENCY_S, CONTROL_JITTER_S, CONTROL_LOSS)
    wait_s = ROUTE_WAIT_S if route_wait_s is None else float(route_wait_s)
    world = FieldWorld(links, mode, FieldConfig(packet_bytes=params.packet_bytes,
                                                control=control, route_wait_s=wait_s,
                                                route_retry_s=ROUTE_RETRY_S, **TELEMETRY),
                       seed=seed)
    created_s, flow_of = arrivals(flows, LOADS_PPS[cond.load], tm.duration_s, seed)
    for t, k in zip(created_s, flow_of):
        world.send(*flows[k], at_s=float(t))
    attacks: list = []
    attack_s = attack_time_s(seed, tm)
    schedule_attack(world, cond.attack, attack_s, flows, params, attacks)
    reachable: list[bool] = []
    if cond.attack != "none":
        last_s = attack_s + (ATTACK_K - 1) * SEQUENTIAL_GAP_S * (cond.attack == "sequential")
        world.run_until(last_s)              # the last strike, at last_s, has run
        labels = connected_components(world.links.links, directed=False)[1]
        reachable = [labels[s] == labels[d] for s, d in flows]
    end_s = tm.duration_s + tm.drain_s
    world.run_until(end_s)

    # packet k of the world is arrival k (all sent in time order): ids index created_s
    delivered = np.zeros(len(created_s), dtype=bool)
    delay = np.full(len(created_s), np.nan)
    optimum = np.full(len(created_s), np.nan)
    zero = np.full(len(created_s), np.nan)
    hops = np.full(len(created_s), np.nan)
    for d in world.deliveries:
        delivered[d.packet_id] = True
        delay[d.packet_id] = d.delay_s
        optimum[d.packet_id] = d.optimum_s
        zero[d.packet_id] = d.zero_load_optimum_s
        hops[d.packet_id] = d.hops
    window = (created_s >= tm.warmup_s) & (created_s < tm.duration_s)
    got = window & delivered
    good = got & np.isfinite(optimum) & (optimum > 0)
    zok = got & np.isfinite(zero) & (zero > 0)

    def mean(x, sel):
        return float(np.mean(x[sel])) if sel.any() else math.nan

    row = {"mode": mode_name, "seed": seed, **asdict(cond),
           "created": int(window.sum()), "delivered": int(got.sum()),
           "delivery_ratio": float(got.sum() / max(1, window.sum())),
           "goodput_per_s": float(got.sum()) / (tm.duration_s - tm.warmup_s),
           "mean_delay_s": mean(delay, got),
           "p95_delay_s": float(np.percentile(delay[got], 95)) if got.any() else math.nan,
           "zero_load_optimum_s": mean(zero, zok),
           "over_zero_load": mean(delay / zero - 1, zok),
           "over_optimum": mean(delay / optimum - 1, good),
           "mean_hops": mean(hops, got),
           "stranded": int(world.counters["stranded"]),
           "looped_hops": int(world.counters["looped_hops"]),
           "route_wait_s": wait_s, "held": int(world.counters["held"]), "held_routed": int(world.counters["held_routed"]),
           "control_per_s": mode.control_messages / end_s,
           "control_bytes_per_s": mode.control_bytes / end_s,
           "recovery_s": math.nan, "unrecovered_flows": 0,
           "recovery_data_s": math.nan, "lost_in_recovery": 0, "cut_flows": 0,
           "attack_s": attacks[0][0] if attacks else math.nan,
           "victims": " ".join(str(v) for _, vs, _ in attacks for v in vs)}
    if attacks:
        row["recovery_s"], _ = recovery(created_s, flow_of, delivered, flows, attacks[-1][0],
                                        tm.duration_s, reachable)
        (row["recovery_data_s"], row["lost_in_recovery"], row["cut_flows"],
         row["unrecovered_flows"]) = data_plane_recovery(
            world.deliveries, created_s, flow_of, delivered, attacks, end_s, reachable)
    for reason in ("lost", "link_down", "no_route", "not_a_neighbour", "ttl", "destroyed"):
        row[f"dropped_{reason}"] = world.counters["dropped_" + reason]
    row["episodes"] = getattr(mode, "episodes", 0)
    row["interactions"] = getattr(mode, "interactions", 0)
    row["plan_cpu_s"] = getattr(mode, "plan_cpu_s", getattr(mode, "recompute_cpu_s", math.nan))
    return row


# --- tables and figure --------------------------------------------------------------------

KEYS = ["mode", "speed_mps", "load", "loss", "attack"]
VALUES = ["delivery_ratio", "goodput_per_s", "mean_delay_s", "p95_delay_s", "over_zero_load",
          "zero_load_optimum_s", "over_optimum", "stranded", "recovery_data_s",
          "lost_in_recovery", "recovery_s", "control_per_s", "control_bytes_per_s", "mean_hops",
          "unrecovered_flows", "looped_hops"]
STATS = ("mean", "ci_lo", "ci_hi", "n")
"""``ci_lo``/``ci_hi``: the Student-t 95 % interval of the mean over seeds (:mod:`mavroute.stats`)."""
COLUMNS = ["mode", "seed", "speed_mps", "load", "loss", "attack", "created", "delivered",
           "delivery_ratio", "goodput_per_s", "mean_delay_s", "p95_delay_s",
           "zero_load_optimum_s", "over_zero_load", "over_optimum", "mean_hops", "stranded",
           "looped_hops", "control_per_s", "control_bytes_per_s", "attack_s", "recovery_data_s", "lost_in_recovery", "cut_flows",
           "recovery_s", "unrecovered_flows", "victims", "dropped_lost", "dropped_link_down",
           "dropped_no_route", "dropped_not_a_neighbour", "dropped_ttl", "dropped_destroyed",
           "route_wait_s", "held", "held_routed", "episodes", "interactions", "plan_cpu_s"]
HEADLINE = [("delivery_ratio", "delivery ratio", 3, 1.0, False),
            ("goodput_per_s", "goodput (packets/s)", 1, 1.0, False),
            ("mean_delay_s", "mean end-to-end delay (ms)", 1, 1e3, True),
            ("p95_delay_s", "p95 end-to-end delay (ms)", 1, 1e3, True),
            ("over_zero_load", "delay over the zero-load optimum of the same packet "
             "(delay / zero-load optimum - 1)", 2, 1.0, True)]
"""(column, title, digits, scale, lower is better) of the headline measures."""
DIAGNOSTIC = [("over_optimum", "diagnostic: delay over the instantaneous optimum (its "
               "denominator holds the sender's true queue, which the mode fills)", 2, 1.0),
              ("stranded", "stranded packets per run (no usable next hop past the source)",
               0, 1.0),
              ("looped_hops", "looped hops per run (a packet sent back to a UAV it had "
               "already visited: a forwarding loop)", 0, 1.0),
              ("control_per_s", "control messages per second", 0, 1.0),
              ("control_bytes_per_s", "control bytes per second (kB/s)", 1, 1e-3)]


def summarise_t(rows: Sequence[dict]) -> list[dict]:
    """Mean and Student-t 95 % interval over seeds of every :data:`VALUES` column per
    :data:`KEYS` group, as ``<value>_<stat>`` for :data:`STATS`."""
    groups: dict[tuple, list[dict]] = {}
    for row in rows:
        groups.setdefault(tuple(row[k] for k in KEYS), []).append(row)
    out = []
    for key, members in groups.items():
        summary = dict(zip(KEYS, key))
        for v in VALUES:
            iv = stats.t_interval([float(m[v]) for m in members])
            summary.update({f"{v}_mean": iv.mean, f"{v}_ci_lo": iv.lo, f"{v}_ci_hi": iv.hi,
                            f"{v}_n": iv.n})
        out.append(summary)
    return out


def paired(rows: Sequence[dict], value: str, mode: str, reference: str,
           cond: Condition) -> stats.Interval:
    """``mode`` - ``reference`` in ``value`` under ``cond``, paired by seed."""
    def by_seed(m):
        return {r["seed"]: float(r[value]) for r in rows
                if r["mode"] == m and condition_of(r) == cond}
    a, b = by_seed(mode), by_seed(reference)
    seeds = sorted(a.keys() & b.keys())
    return stats.paired_difference([a[k] for k in seeds], [b[k] for k in seeds])


def _cell(r: dict, value: str, digits: int = 2, scale: float = 1.0) -> str:
    mean = r[f"{value}_mean"]
    if math.isnan(mean):
        return "n/a"
    lo, hi = r[f"{value}_ci_lo"] * scale, r[f"{value}_ci_hi"] * scale
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return f"{mean * scale:.{digits}f}"
    return f"{mean * scale:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def condition_of(r: dict) -> Condition:
    return Condition(float(r["speed_mps"]), r["load"], r["loss"], r["attack"])


SHORT = {"shortest_path": "SP", "q_routing": "QR", "q_routing_zero_load": "QR-z",
         "link_state": "LS", "sarsa-lambda-paper": "SL-p", "sarsa-lambda-tuned": "SL-t",
         "sarsa-paper": "S-p", "sarsa-tuned": "S-t", "q-learning-paper": "QL-p",
         "q-learning-tuned": "QL-t", "service_model": "svc-m", "service_online": "svc-o",
         "service_model_paths1": "svc-m1"}
"""Column heads of the Markdown tables."""


def _table(title, grid, modes, cell_of) -> str:
    lines = [f"**{title}**", "", "| condition | " + " | ".join(SHORT.get(m, m) for m in modes)
             + " |", "| --- |" + " --- |" * len(modes)]
    for cond in grid:
        lines.append(f"| {cond.short(BASE)} | " + " | ".join(cell_of(cond, m) for m in modes)
                     + " |")
    return "\n".join(lines)


def _paired_cell(iv: stats.Interval, digits: int, scale: float, lower_is_better: bool,
                 show_n: bool = False) -> str:
    """``+mean [lo, hi] better|worse|no difference`` (n/a with fewer than 2 pairs), with the
    number of pairs when ``show_n``."""
    if iv.n < 2 or not math.isfinite(iv.mean):
        return "n/a"
    word = stats.verdict(iv, lower_is_better=lower_is_better)
    word = {"a better": "better", "b better": "worse"}.get(word, word)
    return f"{iv.format(digits, scale)} {word}" + (f" (n = {iv.n})" if show_n else "")


def markdown(summary: list[dict], grid: Sequence[Condition], modes: Sequence[str],
             rows: Sequence[dict] = (), reference: str = REFERENCE) -> str:
    """Tables per measure (a row per condition, a column per mode, mean [95 % t interval]
    over seeds), then each mode's paired difference from ``reference``, seed by seed."""
    cell = {(condition_of(r), r["mode"]): r for r in summary}
    seeds = sorted({r["seed"] for r in rows})
    parts = [f"Base: {BASE.label}. {len(seeds)} seeds, the same for every mode. Columns: "
             + "; ".join(f"{SHORT.get(m, m)} = {m}" for m in modes) + "."]

    def plain(value, digits, scale):
        return lambda c, m: (_cell(cell[c, m], value, digits, scale) if (c, m) in cell else "")

    for value, title, digits, scale, _ in HEADLINE:
        parts.append(_table(title, grid, modes, plain(value, digits, scale)))
    attacked = [c for c in grid if c.attack != "none"]
    if attacked:
        parts.append(_table("recovery in the data plane (s, mean over cut flows; unrecovered "
                            "cut flows per run in parentheses)", attacked, modes,
                            lambda c, m: "" if (c, m) not in cell else
                            f"{_cell(cell[c, m], 'recovery_data_s', 2)} "
                            f"({cell[c, m]['unrecovered_flows_mean']:.1f})"))
        parts.append(_table("packets lost in recovery (cut flows, per run)", attacked, modes,
                            plain("lost_in_recovery", 0, 1.0)))
    for value, title, digits, scale in DIAGNOSTIC:
        parts.append(_table(title, grid, modes, plain(value, digits, scale)))
    if rows and reference in modes and len(seeds) >= 2:
        others = [m for m in modes if m != reference]
        for value, title, digits, scale, lower in HEADLINE:
            def diff(c, m, value=value, digits=digits, scale=scale, lower=lower):
                return _paired_cell(paired(rows, value, m, reference, c), digits, scale, lower)
            parts.append(_table(f"paired difference from {reference} ({SHORT[reference]}): "
                                f"{title}, mode - {SHORT[reference]}, mean [95 % t interval] "
                                "over seeds", grid, others, diff))
        for value, title, digits in (
                ("recovery_data_s", "recovery in the data plane (s), over the seeds where "
                                    "both had a cut flow", 2),
                ("lost_in_recovery", "packets lost in recovery (0 without a cut flow)", 0)):
            if attacked:
                parts.append(_table(
                    f"paired difference from {reference} ({SHORT[reference]}): {title}, "
                    f"mode - {SHORT[reference]}",
                    attacked, others,
                    lambda c, m, value=value, digits=digits: _paired_cell(
                        paired(rows, value, m, reference, c), digits, 1.0, True,
                        show_n=value == "recovery_data_s")))
    pair = ("service_model", "service_model_paths1")
    if rows and all(m in modes for m in pair) and len(seeds) >= 2:
        parts.append(multipath_table(rows, grid, *pair))
    return "\n\n".join(parts) + "\n"


PAIR_MEASURES = [("delivery_ratio", "delivery", 3, 1.0, False),
                 ("goodput_per_s", "goodput/s", 1, 1.0, False),
                 ("mean_delay_s", "mean delay (ms)", 1, 1e3, True),
                 ("p95_delay_s", "p95 delay (ms)", 1, 1e3, True),
                 ("over_zero_load", "over zero-load", 2, 1.0, True),
                 ("stranded", "stranded", 0, 1.0, True),
                 ("control_per_s", "control msgs/s", 0, 1.0, True),
                 ("control_bytes_per_s", "control kB/s", 1, 1e-3, True)]
"""The measures of :func:`multipath_table`: (column, head, digits, scale, lower is better)."""


def multipath_table(rows: Sequence[dict], grid: Sequence[Condition], mode: str,
                    single: str) -> str:
    """``mode`` - ``single`` paired by seed, a row per condition, a column per measure of
    :data:`PAIR_MEASURES` (multipath against ``--paths 1`` in the same run)."""
    lines = [f"**paired difference {SHORT[mode]} - {SHORT[single]} ({mode} - {single}), mean "
             "[95 % t interval] over seeds**", "",
             "| condition | " + " | ".join(h for _, h, *_ in PAIR_MEASURES) + " |",
             "| --- |" + " --- |" * len(PAIR_MEASURES)]
    for cond in grid:
        cells = [_paired_cell(paired(rows, v, mode, single, cond), d, s, lower)
                 for v, _, d, s, lower in PAIR_MEASURES]
        lines.append(f"| {cond.short(BASE)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def style(mode: str) -> dict:
    """Colour and marker of ``mode`` (one of 20 colours, so eleven modes stay apart)."""
    from matplotlib import colormaps

    k = MODES.index(mode) if mode in MODES else len(MODES)
    return {"color": colormaps["tab20"](k % 20), "marker": "osD^vP*Xhp<>"[k % 12]}


def plot(summary: list[dict], modes: Sequence[str], path: Path) -> Path:
    """2 x 3: delivery and delay over optimum against speed and load; recovery; control."""
    fig, axes = new_figure(2, 3, width_in=4.6, height_in=3.4)
    loads = list(LOADS_PPS)

    def pick(m, **fixed):
        return [r for r in summary if r["mode"] == m and all(
            (r[k] == v) for k, v in fixed.items())]

    base = asdict(BASE)
    for m in modes:
        along_speed = sorted(pick(m, load=base["load"], loss=base["loss"], attack="none"),
                             key=lambda r: r["speed_mps"])
        along_load = sorted(pick(m, speed_mps=base["speed_mps"], loss=base["loss"],
                                 attack="none"), key=lambda r: loads.index(r["load"]))
        for col, (rows, x) in enumerate(((along_speed, [r["speed_mps"] for r in along_speed]),
                                         (along_load, [LOADS_PPS[r["load"]]
                                                       for r in along_load]))):
            for row, value in enumerate(("delivery_ratio", "over_zero_load")):
                mean = np.array([r[f"{value}_mean"] for r in rows])
                lo = np.array([r[f"{value}_ci_lo"] for r in rows])
                hi = np.array([r[f"{value}_ci_hi"] for r in rows])
                axes[row, col].errorbar(x, mean, yerr=[mean - lo, hi - mean], capsize=2,
                                        markersize=4, label=m, **style(m))
    for row, value in enumerate(("delivery ratio", "delay / zero-load optimum - 1")):
        axes[row, 0].set(xlabel="speed (m/s)", ylabel=f"{value}, 95 % CI")
        axes[row, 1].set(xlabel="offered load (packets/s)", ylabel=value, xscale="log")
    axes[1, 0].set_yscale("symlog", linthresh=0.1)
    axes[1, 1].set_yscale("symlog", linthresh=0.1)
    attacks = [a for a in ATTACKS if a != "none" and any(r["attack"] == a for r in summary)]
    width = 0.8 / max(1, len(modes))
    for k, m in enumerate(modes):
        for ax, value in ((axes[0, 2], "recovery_data_s"), (axes[1, 2], "control_per_s")):
            if value == "recovery_data_s":
                rows = [next(iter(pick(m, attack=a)), None) for a in attacks]
                xs = np.arange(len(attacks))
            else:
                rows = [next(iter(pick(m, **base)), None)]
                xs = np.arange(1)
            heights = [r[f"{value}_mean"] if r else np.nan for r in rows]
            ax.bar(xs + k * width, heights, width, label=m, color=style(m)["color"])
    axes[0, 2].set(xticks=np.arange(len(attacks)) + 0.4, xticklabels=attacks,
                   ylabel="data-plane recovery (s), mean over seeds")
    axes[1, 2].set(xticks=[], ylabel="control messages / s (base condition)", yscale="log")
    axes[0, 0].legend(fontsize="x-small", ncol=2)
    fig.suptitle(f"field world, N = {N_UAVS} UAVs, {FLOWS} flows; base: {BASE.label}",
                 fontsize="small")
    return save_figure(fig, path)


def select(names: str | None, choices: Sequence, label, what: str) -> list:
    """The items of ``choices`` named in the comma list ``names`` (all when None)."""
    if names is None:
        return list(choices)
    by_name = {label(c): c for c in choices}
    picked = []
    for name in (part.strip() for part in names.split(",")):
        if name not in by_name:
            raise UsageError(f"unknown {what} {name!r}; choose from "
                             f"{', '.join(by_name)}")
        picked.append(by_name[name])
    return list(dict.fromkeys(picked))


def condition_name(cond: Condition) -> str:
    """The label of ``cond`` in field.md without its packet rate: "base", "load light"."""
    return cond.short(BASE).split(" (")[0]


def run(config: RunConfig) -> list[Path]:
    """The grid x modes x seeds; writes the raw CSV, the summary, a Markdown table, a PNG."""
    full = bool(config.variant.get("full"))
    if config.quick:
        grid, timing, modes, n, flows = QUICK_GRID, QUICK_TIMING, QUICK_MODES, 10, 3
    else:
        grid, timing, n, flows = ((FULL_GRID, FULL_TIMING) if full else
                                  (DEFAULT_GRID, TIMING)) + (N_UAVS, FLOWS)
        modes = MODES
    if config.variant.get("conditions") is not None:
        grid = select(config.variant["conditions"], list(dict.fromkeys(FULL_GRID + grid)),
                      condition_name, "condition")
    modes = select(config.variant.get("modes"), modes, str, "mode")
    missing = [m for m in SERVICE_MODES if m in modes and m not in service_modes()]
    if missing:
        modes = tuple(m for m in modes if m not in missing)
        print(f"{NAME}: {', '.join(missing)} left out: this tree's service cannot run "
              f"{'it' if len(missing) == 1 else 'them'} (sim.service_mode, serve --learning)",
              file=sys.stderr)
    wait = config.variant.get("route_wait")
    extra = () if wait is None else (float(wait),)
    tasks = [(m, seed, asdict(c), asdict(timing), n, flows, *extra)
             for c in grid for m in modes for seed in range(config.seeds)]
    rows = config.map(run_one, tasks, desc=NAME)
    summary = summarise_t(rows)
    table = config.path(f"{NAME}.md")
    table.write_text(markdown(summary, grid, modes, rows))
    return [write_csv(config.path(f"{NAME}.csv"), rows, COLUMNS),
            write_csv(config.path(f"{NAME}_summary.csv"), summary,
                      summary_columns(KEYS, VALUES, STATS)),
            table, plot(summary, modes, config.path(f"{NAME}.png"))]
