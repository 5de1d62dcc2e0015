"""Scenario files (JSON, docs/FORMATS.md): load, validate, save and generate.

A scenario is a swarm snapshot: parameters, nodes with ENU positions and queues, optional
explicit links and an optional attacked set. Every validation error names the file and field.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np

from .ids import MAX_UAV_SYSID
from .topology import COST_MODELS, NetworkParams, Topology, build_topology

PARAM_KEYS = {f.name for f in fields(NetworkParams)}


class ScenarioError(ValueError):
    """A scenario file is malformed. The message names the file and the field."""


@dataclass(frozen=True)
class Node:
    id: int
    x: float
    y: float
    z: float
    queue: int


@dataclass(frozen=True)
class Scenario:
    """A parsed, validated scenario."""

    params: NetworkParams
    nodes: tuple[Node, ...]
    links: tuple[tuple[int, int], ...] | None = None
    attacked: tuple[int, ...] = ()

    @property
    def ids(self) -> list[int]:
        return [n.id for n in self.nodes]

    def topology(self, extra_attacked=()) -> Topology:
        """The swarm this scenario describes, with ``extra_attacked`` ids destroyed too."""
        return build_topology(
            self.ids,
            [[n.x, n.y, n.z] for n in self.nodes],
            [n.queue for n in self.nodes],
            self.params,
            links=self.links,
            attacked=set(self.attacked) | set(extra_attacked),
        )

    def to_json(self) -> dict:
        doc = {"params": asdict(self.params),
               "nodes": [asdict(n) for n in self.nodes]}
        if self.links is not None:
            doc["links"] = [list(link) for link in self.links]
        if self.attacked:
            doc["attacked"] = list(self.attacked)
        return doc


def generate(n_nodes: int, seed: int, params: NetworkParams = NetworkParams(),
             area_m: float = 1000.0, altitude_m: tuple[float, float] = (130.0, 140.0),
             queue_range: tuple[int, int] = (1, 5),
             max_id: int | None = MAX_UAV_SYSID) -> Scenario:
    """A random swarm with the paper's setup (Sec. IV-A).

    Positions are uniform in an ``area_m`` square at an altitude uniform in ``altitude_m``;
    eta is a uniform integer in ``queue_range`` (inclusive). Ids are 1..n.

    ``max_id`` bounds n: by default one MAVLink network's UAV sysids (1..254), which is what a
    scenario file and the service accept. ``max_id=None`` lifts the bound for in-memory
    research swarms (experiments, benchmarks at N = 1,000 or more); such a scenario cannot be
    saved (:func:`save` refuses ids past 254). docs/SCALE.md says how a real swarm that large
    splits into several MAVLink networks.

    Raises
    ------
    ValueError
        When ``n_nodes`` is below 1 or above ``max_id``.

    Examples
    --------
    >>> s = generate(20, seed=1)
    >>> len(s.nodes), s.nodes[0].id
    (20, 1)
    >>> generate(1000, seed=1, max_id=None).nodes[-1].id
    1000
    """
    if n_nodes < 1 or (max_id is not None and n_nodes > max_id):
        if max_id is None:
            raise ValueError(f"nodes must be at least 1, got {n_nodes}")
        why = " (MAVLink sysids)" if max_id == MAX_UAV_SYSID else ""
        raise ValueError(f"nodes must be in 1..{max_id}{why}, got {n_nodes}")
    rng = np.random.default_rng(seed)
    xy = rng.uniform(0.0, area_m, size=(n_nodes, 2))
    z = rng.uniform(*altitude_m, size=n_nodes)
    queue = rng.integers(queue_range[0], queue_range[1] + 1, size=n_nodes)
    nodes = tuple(Node(i + 1, round(float(xy[i, 0]), 3), round(float(xy[i, 1]), 3),
                       round(float(z[i]), 3), int(queue[i])) for i in range(n_nodes))
    return Scenario(params, nodes)


def save(scenario: Scenario, path: str | Path) -> None:
    """Write ``scenario`` as JSON.

    Raises
    ------
    ValueError
        When a node id lies outside 1..254: a scenario file holds MAVLink sysids (an in-memory
        swarm from ``generate(n, seed, max_id=None)`` with n > 254 has no file form).
    """
    bad = [n.id for n in scenario.nodes if not 1 <= n.id <= MAX_UAV_SYSID]
    if bad:
        raise ValueError(f"cannot save node id {bad[0]}: scenario files hold MAVLink sysids "
                         f"1..{MAX_UAV_SYSID}")
    Path(path).write_text(json.dumps(scenario.to_json(), indent=1) + "\n")


def load(path: str | Path) -> Scenario:
    """Read and validate a scenario file.

    Raises
    ------
    ScenarioError
        With the file and the bad field in the message: unreadable or non-JSON file, missing
        key, wrong type, NaN or infinite number, id outside 1..254, duplicate id, link or
        attacked id naming an unknown node, unknown parameter.
    """
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"{path}: cannot read: {exc}") from None
    except json.JSONDecodeError as exc:
        raise ScenarioError(f"{path}: not JSON: {exc}") from None
    except RecursionError:
        raise ScenarioError(f"{path}: not a scenario: JSON nested too deeply") from None
    return parse(doc, source=str(path))


def parse(doc, source: str = "<scenario>") -> Scenario:
    """Validate a decoded JSON document; see :func:`load`."""
    def fail(field: str, why: str):
        raise ScenarioError(f"{source}: field {field}: {why}")

    if not isinstance(doc, dict):
        fail("<root>", "must be a JSON object")
    unknown_top = set(doc) - {"params", "nodes", "links", "attacked"}
    if unknown_top:
        fail(min(map(str, unknown_top)), "unknown key")
    params = _parse_params(doc.get("params", {}), fail)
    if "nodes" not in doc:
        fail("nodes", "missing")
    if not isinstance(doc["nodes"], list) or not doc["nodes"]:
        fail("nodes", "must be a non-empty list")
    nodes, seen = [], set()
    for k, raw in enumerate(doc["nodes"]):
        node = _parse_node(raw, f"nodes[{k}]", fail)
        if node.id in seen:
            fail(f"nodes[{k}].id", f"duplicate id {node.id}")
        seen.add(node.id)
        nodes.append(node)
    links = None
    if "links" in doc:
        if not isinstance(doc["links"], list):
            fail("links", "must be a list of [id, id] pairs")
        links = []
        for k, link in enumerate(doc["links"]):
            if (not isinstance(link, list) or len(link) != 2
                    or not all(_is_int(v) for v in link)):
                fail(f"links[{k}]", "must be a pair of integer ids")
            for v in link:
                if v not in seen:
                    fail(f"links[{k}]", f"unknown node {v}")
            links.append((int(link[0]), int(link[1])))
        links = tuple(links)
    attacked = doc.get("attacked", [])
    if not isinstance(attacked, list):
        fail("attacked", "must be a list of ids")
    for k, v in enumerate(attacked):
        if not _is_int(v) or v not in seen:
            fail(f"attacked[{k}]", f"unknown node {v!r}")
    return Scenario(params, tuple(nodes), links, tuple(int(v) for v in attacked))


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v) -> bool:
    """A finite JSON number that fits a float (a 400-digit integer does not)."""
    if not isinstance(v, (int, float)) or isinstance(v, bool):
        return False
    try:
        return math.isfinite(float(v))
    except OverflowError:
        return False


def _parse_params(raw, fail) -> NetworkParams:
    if not isinstance(raw, dict):
        fail("params", "must be an object")
    for key, value in raw.items():
        if key not in PARAM_KEYS:
            fail(f"params.{key}", "unknown parameter")
        if key == "cost_model":
            if value not in COST_MODELS:
                fail(f"params.{key}", f"must be one of {', '.join(COST_MODELS)}, got {value!r}")
            continue
        if not _is_number(value):
            fail(f"params.{key}", f"must be a finite number, got {value!r}")
        if value <= 0 and key not in ("o_min_m", "link_hysteresis_m"):
            fail(f"params.{key}", f"must be positive, got {value!r}")
        if value < 0:
            fail(f"params.{key}", f"must not be negative, got {value!r}")
    try:
        params = NetworkParams(**raw)
    except ValueError as exc:   # e.g. a hysteresis of half the O_min..O_max band or more
        fail("params", str(exc))
    if params.o_min_m > params.o_max_m:
        fail("params.o_min_m", f"exceeds o_max_m ({params.o_min_m} > {params.o_max_m})")
    if not _is_int(raw.get("packet_bytes", 512)):
        fail("params.packet_bytes", "must be an integer")
    return params


def _parse_node(raw, where: str, fail) -> Node:
    if not isinstance(raw, dict):
        fail(where, "must be an object")
    for key in ("id", "x", "y", "z", "queue"):
        if key not in raw:
            fail(f"{where}.{key}", "missing")
    extra = set(raw) - {"id", "x", "y", "z", "queue"}
    if extra:
        fail(f"{where}.{min(map(str, extra))}", "unknown key")
    if not _is_int(raw["id"]) or not 1 <= raw["id"] <= MAX_UAV_SYSID:
        fail(f"{where}.id", f"must be an integer in 1..{MAX_UAV_SYSID}, got {raw['id']!r}")
    for key in ("x", "y", "z"):
        if not _is_number(raw[key]):
            fail(f"{where}.{key}", f"must be a finite number, got {raw[key]!r}")
    if not _is_int(raw["queue"]) or raw["queue"] < 0:
        fail(f"{where}.queue", f"must be a non-negative integer, got {raw['queue']!r}")
    return Node(raw["id"], float(raw["x"]), float(raw["y"]), float(raw["z"]), raw["queue"])
