"""What a testbed run builds, sans-IO: names, addresses, links, rates, flows and targets.

Names carry a prefix and the run id (the testbed's process id in hex), so that a later start
can tell a dead run's leftovers (its process is gone) from a live run's:

* namespaces ``<prefix>-<run>-u<sysid>`` (one per UAV) and ``<prefix>-<run>-svc``;
* inside UAV ``a``'s namespace, the link to UAV ``b`` is ``v<b>`` and the control link ``ctl``;
  inside the service's, the bridge ``br0`` and one port ``c<sysid>`` per UAV.

Addresses: the agent's address plan for the data network (UAV ``s`` is ``10.77.0.<s>``, on
``lo`` and as the local end of every ``v*`` link, whose peer is the neighbour's address), and
``10.78.0.<s>/16`` on the control network, where the service is ``10.78.1.1``.
"""

from __future__ import annotations

import random
from dataclasses import dataclass, field

from ..channel import shannon_rate_bps
from ..importance import attack_targets
from ..scenario import Scenario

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


def make_plan(scenario: Scenario, *, run_id: str, prefix: str = DEFAULT_PREFIX,
              rate_scale: float = 0.01, flows=(), n_flows: int = 1, attack: int = 1,
              targets=None, seed: int = 0, attack_at_s: float = 10.0,
              attack_jitter_s: float = 5.0) -> TestbedPlan:
    """The plan of one run.

    Flows are ``flows`` when given, else ``n_flows`` picked as ``mavroute sim`` picks them
    (relayed pairs, the first cut by the attack). Targets are ``targets`` when given (``"path"``:
    :attr:`TestbedPlan.target_on_path`), else the top-``attack`` NIRM UAVs that are no flow
    endpoint (``mavroute rank``'s ranking). The attack falls at ``attack_at_s`` plus a
    seeded uniform draw in ``[0, attack_jitter_s)``.

    Raises ValueError for a flow or target that names no UAV, or a swarm with no relayed pair.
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
    neighbours: dict[int, list[int]] = {s: [] for s in topology.ids}
    for link in links:
        neighbours[link.a].append(link.b)
        neighbours[link.b].append(link.a)
    return TestbedPlan(prefix, run_id, scenario, tuple(links), flows, targets, round(at, 3),
                       neighbours, on_path)
