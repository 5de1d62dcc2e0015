"""What a testbed run builds, sans-IO: names, addresses, links, rates, flows and targets.

Names carry a prefix and the run id (the testbed's process id in hex), so that a later start
can tell a dead run's leftovers (its process is gone) from a live run's:

* namespaces ``<prefix>-<run>-u<sysid>`` (one per UAV) and ``<prefix>-<run>-svc``;
* inside UAV ``a``'s namespace, the link to UAV ``b`` is ``v<b>`` and the control link ``ctl``;
  inside the service's, the bridge ``br0`` and one port ``c<sysid>`` per UAV.

With ``--speed`` the UAVs fly (:class:`Flight`): every veth pair that the O_min/O_max rule
links at some step of the run is built at the start (:attr:`TestbedPlan.pairs`), the ones
unlinked at the start held down, and each step brings pairs up and down and re-shapes them.

Addresses: the agent's address plan for the data network (UAV ``s`` is ``10.77.0.<s>``, on
``lo`` and as the local end of every ``v*`` link, whose peer is the neighbour's address), and
``10.78.0.<s>/16`` on the control network, where the service is ``10.78.1.1``.
"""

from __future__ import annotations

import random
from dataclasses import dataclass, field

import numpy as np

from ..channel import shannon_rate_bps
from ..importance import attack_targets
from ..scenario import Scenario
from ..topology import distance_matrix_m, geometric_links

DEFAULT_PREFIX = "mrtb"
DATA_PLAN = "10.77.0.0/24"
CONTROL_PREFIXLEN = 16
SERVICE_ADDRESS = "10.78.1.1"
SERVICE_PORT = 14550
FLOW_PORT_BASE = 15000


def data_address(sysid: int) -> str:
    return f"10.77.0.{sysid}"


def control_address(sysid: int) -> str:
    return f"10.78.0.{sysid}"


@dataclass(frozen=True)
class Link:
    """A linked pair ``a < b``, its length and its shaped rate (each direction)."""

    a: int
    b: int
    distance_m: float
    rate_bps: float


@dataclass(frozen=True)
class TestbedPlan:
    """Everything a run builds, named."""

    prefix: str
    run_id: str
    scenario: Scenario
    links: tuple[Link, ...]
    flows: tuple[tuple[int, int], ...]
    targets: tuple[int, ...]
    attack_at_s: float
    """Seconds after the measured traffic starts."""
    neighbours: dict = field(default_factory=dict, compare=False)
    target_on_path: bool = False
    """Destroy the first relay of the first flow's path as the kernels hold it just before
    the attack (``--attack-target path``), instead of :attr:`targets`."""
    speed_mps: float = 0.0
    """The UAVs' speed (``--speed``); 0: they keep their places."""
    pairs: tuple[Link, ...] = ()
    """Every pair built as a veth pair: :attr:`links` (up at the start) and, when the UAVs
    fly, every pair linked at some step of the run (down until then)."""
    seed: int = 0
    """The flows', the attack time's and the flight's seed."""
    rate_scale: float = 0.01

    @property
    def ids(self) -> list[int]:
        return self.scenario.ids

    def ns(self, sysid: int) -> str:
        return f"{self.prefix}-{self.run_id}-u{sysid}"

    @property
    def service_ns(self) -> str:
        return f"{self.prefix}-{self.run_id}-svc"

    def namespaces(self) -> list[str]:
        return [self.service_ns] + [self.ns(s) for s in self.ids]

    def flow_port(self, index: int) -> int:
        return FLOW_PORT_BASE + index


def shaped_rate_bps(distance_m: float, scenario: Scenario, rate_scale: float) -> float:
    """The pair's eq. (4) rate R = B log2(1 + SNR) times ``rate_scale``."""
    return float(shannon_rate_bps(distance_m, scenario.params.channel)) * rate_scale


def links_at(ids, positions_m, scenario: Scenario, rate_scale: float) -> dict:
    """The pairs the O_min/O_max rule links at ``positions_m`` ((n, 3) ENU metres, in the
    order of ``ids``), each with its distance and scaled eq. (4) rate: {(a, b): Link}, a < b."""
    params = scenario.params
    distance = distance_matrix_m(np.asarray(positions_m, dtype=float))
    linked = geometric_links(distance, params.o_min_m, params.o_max_m)
    out = {}
    for i, j in zip(*np.nonzero(np.triu(linked, 1))):
        a, b = sorted((int(ids[i]), int(ids[j])))
        d = float(distance[i, j])
        out[(a, b)] = Link(a, b, d, shaped_rate_bps(d, scenario, rate_scale))
    return out


MOBILITY_STEP_S = 1.0
"""The positions move and the links are re-made this often (``--speed``)."""


@dataclass(frozen=True)
class FlightStep:
    """Where the swarm is ``t_s`` after the routing started, and which pairs are linked."""

    t_s: float
    positions_m: dict
    """{sysid: (x, y, z)} ENU metres."""
    velocities_mps: dict
    """{sysid: (vx, vy, vz)} ENU m/s over the last step."""
    links: dict
    """{(a, b): Link} by the O_min/O_max rule, a < b."""


class Flight:
    """The swarm flying at ``speed_mps``: random waypoint (:class:`sim.mobility.RandomWaypoint`,
    waypoints in the paper's 1 km box at 130-140 m) from the scenario's places, seeded by
    ``seed``; :meth:`step` moves it ``step_s`` on and gives the positions and the links.

    Two flights with the same arguments fly the same way (the testbed builds its pairs from
    one and flies the other).
    """

    def __init__(self, scenario: Scenario, speed_mps: float, seed: int, rate_scale: float,
                 step_s: float = MOBILITY_STEP_S) -> None:
        from sim.mobility import RandomWaypoint

        if not speed_mps >= 0:
            raise ValueError(f"speed must be >= 0 m/s, got {speed_mps}")
        if speed_mps > 0 and scenario.links is not None:
            raise ValueError("the scenario lists its links: they cannot follow the UAVs "
                             "(--speed needs links by the O_min/O_max rule)")
        self.scenario, self.rate_scale, self.step_s = scenario, rate_scale, step_s
        self.ids = list(scenario.ids)
        rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(23,)))
        self._model = RandomWaypoint([[n.x, n.y, n.z] for n in scenario.nodes], speed_mps, rng)
        self.t_s = 0.0

    def now(self) -> FlightStep:
        """The swarm where it is (at the start: the scenario's places)."""
        pos, vel = self._model.positions_m, self._model.velocity_mps
        return FlightStep(
            round(self.t_s, 6),
            {s: tuple(float(v) for v in pos[i]) for i, s in enumerate(self.ids)},
            {s: tuple(float(v) for v in vel[i]) for i, s in enumerate(self.ids)},
            links_at(self.ids, pos, self.scenario, self.rate_scale))

    def step(self) -> FlightStep:
        """Fly ``step_s`` on; the swarm then."""
        self._model.step(self.step_s)
        self.t_s += self.step_s
        return self.now()


def flight_pairs(scenario: Scenario, speed_mps: float, seed: int, rate_scale: float,
                 horizon_s: float) -> dict:
    """Every pair that :class:`Flight` links at some step within ``horizon_s``: {(a, b): Link}
    at the first step that links it."""
    flight = Flight(scenario, speed_mps, seed, rate_scale)
    found = dict(flight.now().links)
    while speed_mps > 0 and flight.t_s < horizon_s:
        for key, link in flight.step().links.items():
            found.setdefault(key, link)
    return found


def make_plan(scenario: Scenario, *, run_id: str, prefix: str = DEFAULT_PREFIX,
              rate_scale: float = 0.01, flows=(), n_flows: int = 1, attack: int = 1,
              targets=None, seed: int = 0, attack_at_s: float = 10.0,
              attack_jitter_s: float = 5.0, speed_mps: float = 0.0,
              horizon_s: float = 0.0) -> TestbedPlan:
    """The plan of one run.

    Flows are ``flows`` when given, else ``n_flows`` picked as ``mavroute sim`` picks them
    (relayed pairs, the first cut by the attack). Targets are ``targets`` when given (``"path"``:
    :attr:`TestbedPlan.target_on_path`), else the top-``attack`` NIRM UAVs that are no flow
    endpoint (``mavroute rank``'s ranking). The attack falls at ``attack_at_s`` plus a
    seeded uniform draw in ``[0, attack_jitter_s)``. With ``speed_mps`` > 0 the UAVs fly
    (:class:`Flight`, seeded by ``seed``) and :attr:`TestbedPlan.pairs` holds every pair
    linked within ``horizon_s`` of the start; flows and targets are picked at the start.

    Raises ValueError for a flow or target that names no UAV, a swarm with no relayed pair,
    or ``speed_mps`` > 0 with a scenario that lists its links.
    """
    from sim.flows import pick_flows

    if not 0 < rate_scale:
        raise ValueError(f"rate scale must be > 0, got {rate_scale}")
    if len(prefix) > 6 or not prefix.isalnum():
        raise ValueError(f"prefix {prefix!r}: at most 6 letters or digits (names are short)")
    topology = scenario.topology()
    ids = set(topology.ids)
    if max(ids) > 253:
        raise ValueError("the testbed numbers UAVs 1..253 (10.78.1.1 is the service)")
    links = []
    for i, a in enumerate(topology.ids):
        for j, b in enumerate(topology.ids):
            if a < b and topology.base_links[i, j]:
                d = float(topology.distance_m[i, j])
                links.append(Link(a, b, d, shaped_rate_bps(d, scenario, rate_scale)))
    flows = tuple((int(s), int(d)) for s, d in flows)
    for s, d in flows:
        if s not in ids or d not in ids or s == d:
            raise ValueError(f"flow {s}:{d} must join two different UAVs of the swarm")
    if not flows:
        flows = tuple(pick_flows(topology, n_flows, attack, seed=seed))
        if not flows:
            raise ValueError("no two UAVs of this swarm need a relay: give --flow S:D")
    endpoints = {n for f in flows for n in f}
    on_path = targets == "path"
    if on_path:
        targets = ()
    elif targets is None:
        targets = attack_targets(topology, attack, protected=endpoints)
    targets = tuple(int(t) for t in targets)
    for t in targets:
        if t not in ids:
            raise ValueError(f"attack target {t} is not a UAV of the swarm")
        if t in endpoints:
            raise ValueError(f"attack target {t} is a flow endpoint")
    at = attack_at_s + random.Random(seed).uniform(0.0, attack_jitter_s)
    pairs = {(link.a, link.b): link for link in links}
    if speed_mps > 0:
        pairs = {**flight_pairs(scenario, speed_mps, seed, rate_scale, horizon_s), **pairs}
    else:
        Flight(scenario, speed_mps, seed, rate_scale)  # the same checks
    neighbours: dict[int, list[int]] = {s: [] for s in topology.ids}
    for a, b in sorted(pairs):
        neighbours[a].append(b)
        neighbours[b].append(a)
    return TestbedPlan(prefix, run_id, scenario, tuple(links), flows, targets, round(at, 3),
                       neighbours, on_path, float(speed_mps),
                       tuple(pairs[key] for key in sorted(pairs)), seed, rate_scale)
