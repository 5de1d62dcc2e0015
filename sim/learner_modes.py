"""The paper's learners as field-world routing modes: plan on the ground station's picture, sans-IO.

:class:`LearnerMode` does what the service does with a learner, inside the field world of
:mod:`sim.world`: every ``interval_s`` the ground station builds its model of the swarm from
what it was told, and learns each flow's route on that model with Sarsa(lambda), Sarsa or
Q-learning (:func:`mavroute.rl.learn_route`); it pushes the next hops that changed to the UAVs
on the route, and the UAVs forward by the table they were pushed.

The model is the picture the service has, not the world:

- positions: the last fix received of each UAV (:attr:`sim.world.FieldWorld.reported_positions_m`:
  GPS noise, lost fixes, latency); a UAV silent for more than ``node_timeout_s`` (the
  service's node timeout) or named by an attack notice is left out;
- links: the O_min/O_max rule of the model on those positions (the true links may differ);
- queues: each UAV's QUEUE_STATUS every ``queue_period_s`` (0.5 s, as the service's mode
  gets it), over the world's control channel (:mod:`sim.control`: late, lossy); the last one
  received is kept;
- per-hop cost: eq. (5) with ``eta`` = the reported queue + 1 (the packet itself), so a hop
  costs ``d / c + (eta + 1) 8 l_p / R`` on the reported distance, the cost the world charges
  when the reports are exact.

An attack notice (:meth:`LearnerMode.on_attack`, called by the experiment as the attacker's
ROUTE_ATTACK reaches the service) removes the victims from the model and replans at once, as
the service's recompute does.

A plan takes simulated time: the CPU time it really took (measured), after which its pushes
leave; each ROUTE_NEXT_HOP crosses the control channel and is re-sent ``repeats`` times
``repeat_interval_s`` apart (the service's defaults), and a UAV keeps the newest version it
received.

Control messages counted (:attr:`~sim.modes.RoutingMode.control_messages`): every fix sent
(received or lost), and every message on the control channel: QUEUE_STATUS, ROUTE_NEXT_HOP
(one per UAV whose next hop for a destination changed, and its repeats), attack notices and
their ACKs. The learning work is counted too:
episodes and environment interactions (hops taken in episodes, :attr:`LearnerMode.interactions`).

The UAVs do exactly what they were pushed: a packet whose pushed next hop is out of range, or
that reaches a UAV with no entry for its destination, is dropped by the world (``link_down``,
``no_route``), as a real UAV without a fallback would.
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Sequence

import numpy as np

from mavroute.rl import PAPER, PAPER_ALGORITHMS, TUNED, LearnerParams, learn_route
from mavroute.topology import (NetworkParams, clear_attacked, delay_matrix_s, distance_matrix_m,
                               geometric_links)

from .control import mavlink_bytes
from .modes import RoutingMode

ALGORITHMS = PAPER_ALGORITHMS
"""The paper's learners (Q-routing runs distributed, :mod:`sim.qrouting`)."""
PRESETS = {"paper": PAPER, "tuned": TUNED}
"""Parameter presets by name: the paper's values and the project's matched ones."""
NODE_TIMEOUT_S = 5.0
"""A UAV whose last fix is older than this is taken as gone (the service's default)."""
QUEUE_PERIOD_S = 0.5
"""QUEUE_STATUS period of each UAV (the same as the service mode's)."""
REPEATS = 2
REPEAT_INTERVAL_S = 0.15
"""Re-sends of each push and their spacing (``serve``'s defaults)."""


class LearnerMode(RoutingMode):
    """Routes planned every ``interval_s`` by one of the paper's learners on the reported picture.

    Parameters
    ----------
    flows : sequence of (source, destination)
        The flows the ground station routes (node indices).
    algorithm : {"sarsa-lambda", "sarsa", "q-learning"}
    preset : {"paper", "tuned"}
        :data:`mavroute.rl.PAPER` or :data:`mavroute.rl.TUNED`.
    interval_s : float
        Time between two plans.
    network : NetworkParams
        The model's link rule, radio and packet size (use the world's).
    episode_budget : int, optional
        Episodes a plan may use per flow (the stopping rule ends it sooner); None keeps the
        preset's.
    first_plan_s : float, optional
        Time of the first plan (default ``interval_s``: after the first fixes have arrived).
    node_timeout_s : float
    queue_period_s : float
        QUEUE_STATUS period.
    repeats, repeat_interval_s : int, float
        Re-sends of each push.

    Examples
    --------
    >>> from sim.mobility import RandomWaypoint
    >>> from sim.world import FieldConfig, FieldWorld, RadioLinks
    >>> from sim.loss import LossModel
    >>> m = RandomWaypoint([[0, 0, 130], [300, 0, 130], [600, 0, 130]], 0.0,
    ...                    np.random.default_rng(0))
    >>> mode = LearnerMode([(0, 2)], "sarsa-lambda", "tuned", interval_s=1.0)
    >>> world = FieldWorld(RadioLinks(m, loss=LossModel(enabled=False)), mode,
    ...                    FieldConfig(telemetry_period_s=0.5))
    >>> world.run_until(1.5)                 # the plan at 1.0 pushes after its CPU time
    >>> mode.next_hop(0, 2, 1.5), mode.next_hop(1, 2, 1.5)
    (1, 2)
    """

    def __init__(self, flows: Sequence[tuple[int, int]], algorithm: str = "sarsa-lambda",
                 preset: str = "tuned", interval_s: float = 1.0,
                 network: NetworkParams = NetworkParams(), episode_budget: int | None = None,
                 first_plan_s: float | None = None, node_timeout_s: float = NODE_TIMEOUT_S,
                 queue_period_s: float = QUEUE_PERIOD_S, repeats: int = REPEATS,
                 repeat_interval_s: float = REPEAT_INTERVAL_S):
        super().__init__()
        if algorithm not in ALGORITHMS:
            raise ValueError(f"algorithm must be one of {ALGORITHMS}, got {algorithm!r}")
        if preset not in PRESETS:
            raise ValueError(f"preset must be one of {tuple(PRESETS)}, got {preset!r}")
        if interval_s <= 0 or node_timeout_s <= 0 or queue_period_s <= 0:
            raise ValueError("interval_s, node_timeout_s and queue_period_s must be > 0")
        if repeats < 0 or repeat_interval_s <= 0:
            raise ValueError("repeats must be >= 0 and repeat_interval_s > 0")
        self.queue_period_s = float(queue_period_s)
        self.repeats = int(repeats)
        self.repeat_interval_s = float(repeat_interval_s)
        self.flows = [(int(s), int(d)) for s, d in flows]
        if not self.flows or any(s == d for s, d in self.flows):
            raise ValueError("need at least one flow, each with two distinct ends")
        self.algorithm = algorithm
        self.preset = preset
        params: LearnerParams = PRESETS[preset]
        if episode_budget is not None:
            params = params.with_(episode_budget=episode_budget)
        self.params = params
        self.interval_s = float(interval_s)
        self.network = network
        self.first_plan_s = first_plan_s
        self.node_timeout_s = float(node_timeout_s)
        self.name = f"{algorithm}-{preset}"
        self.table: dict[tuple[int, int], int] = {}
        """(uav, destination) -> the next hop ``uav`` holds (the newest push it received)."""
        self.pushed: dict[tuple[int, int], int] = {}
        """(uav, destination) -> the next hop the ground station last pushed to ``uav``."""
        self._version: dict[tuple[int, int], int] = {}
        self._held_version: dict[tuple[int, int], int] = {}
        self._pushes = 0
        self.attacked: set[int] = set()
        """UAVs the ground station was told are destroyed."""
        self.episodes = 0
        self.interactions = 0
        """Environment interactions: hops taken in all episodes of all plans."""
        self.plans = 0
        self.unrouted_plans = 0
        """Flow plans that ended without a loop-free greedy path (the old entries stay)."""
        self.plan_cpu_s = 0.0
        self._q: dict[tuple[int, int], object] = {}
        self._queue_packets: np.ndarray | None = None

    @property
    def control_messages(self) -> int:
        """Fixes sent (received or lost) and every control-channel message so far."""
        if self.world is None:
            return self._messages
        return (self._messages + self.world.counters["telemetry_lost"]
                + self.world.control.messages)

    @control_messages.setter
    def control_messages(self, value: int) -> None:
        self._messages = value

    @property
    def control_bytes(self) -> int:
        """The fixes' bytes (GLOBAL_POSITION_INT frames) and the control channel's."""
        if self.world is None:
            return 0
        fixes = self.world.counters["telemetry_lost"] + self.world.counters["telemetry_received"]
        return fixes * mavlink_bytes("fix") + self.world.control.total_bytes

    def attach(self, world) -> None:
        super().attach(world)
        n = world.n
        for s, d in self.flows:
            if not (0 <= s < n and 0 <= d < n):
                raise ValueError(f"flow ({s}, {d}) is outside 0..{n - 1}")
        self._queue_packets = np.zeros(n)
        start = self.interval_s if self.first_plan_s is None else self.first_plan_s
        world.every(self.interval_s, self._plan, start_s=start)
        world.every(self.queue_period_s, self._send_queues)

    # ------------------------------------------------------------ what the ground station hears
    def on_fix(self, fix, now_s: float) -> None:
        self._messages += 1

    def on_attack(self, victims: Iterable[int], now_s: float) -> None:
        """An attack notice naming ``victims`` reached the ground station: replan now, unless
        it names none it did not know (a repeated notice)."""
        new = {int(v) for v in victims} - self.attacked
        if new:
            self.attacked.update(new)
            self._plan(now_s)

    def _send_queues(self, now_s: float) -> None:
        world = self.world
        for uav in range(world.n):
            if uav in world.links.down:
                continue
            packets = world.queue_packets(uav)
            world.control.send("queue", lambda t, u=uav, q=packets: self._heard_queue(u, q),
                               size_bytes=mavlink_bytes("queue"))

    def _heard_queue(self, uav: int, packets: int) -> None:
        self._queue_packets[uav] = packets

    # ------------------------------------------------------------ planning
    def model_delay_s(self, now_s: float) -> np.ndarray:
        """The ground station's delay matrix now (module docstring), ``inf`` where no link.

        On a world without positions (:class:`sim.world.FixedLinks`, a wired grid) the links
        and their transmission times are known and fixed: a hop costs (the reported queue + 1)
        times its transmission time, plus its propagation, and only attack notices remove UAVs.
        """
        world = self.world
        if world.links.positions_m is None:
            lp = world.config.packet_bytes
            hop_s = clear_attacked(world.links.transmission_matrix_s(lp).copy(), self.attacked, np.inf)
            tx_s = np.array([[world.links.transmission_s(i, j, lp) for j in range(world.n)]
                             for i in range(world.n)]) if np.isfinite(hop_s).any() else 0.0
            return hop_s + self._queue_packets[:, None] * tx_s
        seen = world.reported_at_s
        alive = np.isfinite(seen) & (now_s - np.nan_to_num(seen, nan=-np.inf)
                                     <= self.node_timeout_s)
        alive[list(self.attacked)] = False
        positions = np.nan_to_num(world.reported_positions_m)
        distance = distance_matrix_m(positions)
        links = geometric_links(distance, self.network.o_min_m, self.network.o_max_m)
        links &= alive[:, None] & alive[None, :]
        return delay_matrix_s(distance, links, self._queue_packets + 1, self.network)

    def _plan(self, now_s: float) -> None:
        start = time.process_time()
        changed = []
        delay_s = self.model_delay_s(now_s)
        for flow in self.flows:
            source, destination = flow
            result = learn_route(delay_s, source, destination, self.algorithm, self.params,
                                 seed=int(self.world.mode_rng.integers(2**31)),
                                 warm_start=self._q.get(flow))
            self.plans += 1
            if not result.reachable:
                continue
            self._q[flow] = result.q_table
            self.episodes += result.episodes
            self.interactions += int(sum(result.steps))
            if result.path is None:
                self.unrouted_plans += 1
                continue
            for uav, hop in zip(result.path, result.path[1:]):
                if self.pushed.get((uav, destination)) != hop:
                    self.pushed[uav, destination] = hop
                    version = self._version[uav, destination] = \
                        self._version.get((uav, destination), 0) + 1
                    changed.append(((uav, destination), hop, version))
        cpu_s = time.process_time() - start
        self.plan_cpu_s += cpu_s
        if changed:
            for k in range(self.repeats + 1):
                self.world.call_at(now_s + cpu_s + k * self.repeat_interval_s,
                                   lambda t: self._push(changed))

    def _push(self, entries) -> None:
        """Send one copy of each ROUTE_NEXT_HOP of ``entries`` over the control channel."""
        for key, hop, version in entries:
            self.world.control.send("push", lambda t, k=key, h=hop, v=version:
                                    self._received(k, h, v), size_bytes=mavlink_bytes("push"))

    def _received(self, key: tuple[int, int], hop: int, version: int) -> None:
        """A UAV received a push: it keeps the newest version."""
        if version >= self._held_version.get(key, 0):
            self._held_version[key] = version
            self.table[key] = hop

    def next_hop(self, uav: int, destination: int, now_s: float) -> int | None:
        return self.table.get((uav, destination))


# ---------------------------------------------------------------------------- Boyan-Littman grid

def grid_learner(algorithm: str = "sarsa-lambda", preset: str = "tuned",
                 interval_s: float = 10.0) -> LearnerMode:
    """A learner mode for Boyan and Littman's 6x6 grid (:mod:`sim.boyan_littman`): every
    ordered pair of its 36 nodes is a flow (their traffic is uniform), planned every
    ``interval_s`` time units (link state's hello interval there) on the reported queues."""
    from .boyan_littman import COLS, ROWS

    n = ROWS * COLS
    return LearnerMode([(s, d) for s in range(n) for d in range(n) if s != d], algorithm,
                       preset, interval_s=interval_s, first_plan_s=0.0)


def main(argv=None) -> int:
    """``python -m sim.learner_modes``: the learner modes on Boyan and Littman's grid, beside
    that module's modes, same seeds and loads (``--help``)."""
    import argparse
    import sys

    from . import boyan_littman as bl

    parser = argparse.ArgumentParser(prog="python -m sim.learner_modes",
                                     description=main.__doc__.split("\n")[0])
    parser.add_argument("--loads", default="1,1.5,2,2.5")
    parser.add_argument("--seeds", default="0")
    parser.add_argument("--modes", default="shortest_path,q_routing,link_state,"
                                           "sarsa-lambda-tuned")
    parser.add_argument("--interval", type=float, default=10.0,
                        help="plan interval of the learner modes, time units (default 10)")
    parser.add_argument("--warmup-packets", type=int, default=2000)
    parser.add_argument("--packets", type=int, default=1000)
    args = parser.parse_args(argv)
    loads = [float(x) for x in args.loads.split(",")]
    seeds = [int(x) for x in args.seeds.split(",")]
    modes = args.modes.split(",")
    for name in modes:
        if name in bl.MODES:
            continue
        algorithm, _, preset = name.rpartition("-")
        if algorithm not in ALGORITHMS or preset not in PRESETS:
            parser.error(f"unknown mode {name!r}")
        bl.MODES[name] = (lambda a=algorithm, p=preset: grid_learner(a, p, args.interval))
    rows = []
    runs = [(m, x, s) for x in loads for m in modes for s in seeds]
    for k, (m, x, s) in enumerate(runs, 1):
        print(f"\r[{k}/{len(runs)}] {m} load {x:g} seed {s}", end="", file=sys.stderr,
              flush=True)
        rows.append(bl.run_one(m, x, s, args.warmup_packets, args.packets))
    print(file=sys.stderr)
    print(bl.markdown(bl.table(rows)))
    for r in rows:
        print(f"- {r['mode']} load {r['load']:g} seed {r['seed']}: delivered "
              f"{r['delivery_ratio']:.3f}, mean hops {r['mean_hops']:.2f}, control "
              f"{r['control_per_packet']:.1f} per packet, backlog {r['backlog_at_end']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
