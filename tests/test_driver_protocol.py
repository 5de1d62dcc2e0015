"""The drivers of the engine (serve, replay, the simulator's service mode and its online
traces, the HTTP view's server) use only :class:`~mavroute.control.engine.Engine`'s public members, never the router.

Checked from the source with :mod:`ast`, without importing anything: every ``X.name`` where
``X`` is an engine (a name ``engine``, an attribute ``.engine``, or a call ``self._engine()``)
must name a public member of the ``Engine`` class, no attribute ``.router`` is read, and no
module of the router's parts is imported. The one exception is ``RoutingService.router``, a
handle for tests that the service's own code never reads.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
ENGINE = ROOT / "mavroute" / "control" / "engine.py"
DRIVERS = ("mavroute/service.py", "mavroute/replay.py", "sim/service_mode.py",
           "sim/online_traces.py", "mavroute/http.py")
ROUTER_PARTS = ("router", "schedule", "plan", "install", "online_trigger", "preparing",
                "qstore", "persist", "flow_requests")
"""Modules of :mod:`mavroute.control` that only the router composes."""
EXEMPT = {("mavroute/service.py", "router")}
"""(driver, function name) whose body may read ``.router``: the tests' handle."""


def engine_api(source: str) -> set[str]:
    """The public members of ``class Engine`` in ``source``: its methods and properties, and
    the attributes its ``__init__`` sets on ``self``."""
    tree = ast.parse(source)
    cls = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "Engine")
    names = set()
    for node in cls.body:
        if isinstance(node, ast.FunctionDef):
            names.add(node.name)
            if node.name == "__init__":
                for sub in ast.walk(node):
                    if (isinstance(sub, ast.Attribute) and isinstance(sub.ctx, ast.Store)
                            and isinstance(sub.value, ast.Name) and sub.value.id == "self"):
                        names.add(sub.attr)
    return {n for n in names if not n.startswith("_")}


def _is_engine(node: ast.AST) -> bool:
    if isinstance(node, ast.Name):
        return node.id == "engine"
    if isinstance(node, ast.Attribute):
        return node.attr == "engine"
    if isinstance(node, ast.Call):
        return isinstance(node.func, ast.Attribute) and node.func.attr == "_engine"
    return False


def violations(source: str, name: str, api: set[str]) -> list[str]:
    """What in driver ``source`` (called ``name``) reaches past the engine's public API."""
    tree = ast.parse(source)
    exempt: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef) and (name, node.name) in EXEMPT:
            exempt.update(id(sub) for sub in ast.walk(node))
    found = []
    for node in ast.walk(tree):
        where = f"{name}:{getattr(node, 'lineno', '?')}"
        if isinstance(node, ast.Attribute) and id(node) not in exempt:
            if node.attr == "router":
                found.append(f"{where}: reads .router")
            elif _is_engine(node.value) and node.attr not in api:
                found.append(f"{where}: engine.{node.attr} is not Engine's public API")
        elif isinstance(node, ast.ImportFrom):
            module = "." * node.level + (node.module or "")
            parts = module.lstrip(".").split(".")
            imported = [a.name for a in node.names]
            if "control" in parts and (parts[-1] in ROUTER_PARTS or (
                    parts[-1] == "control" and set(imported) & set(ROUTER_PARTS))):
                found.append(f"{where}: imports the router's part {module}")
        elif isinstance(node, ast.Import):
            for alias in node.names:
                parts = alias.name.split(".")
                if "control" in parts and parts[-1] in ROUTER_PARTS:
                    found.append(f"{where}: imports the router's part {alias.name}")
    return found


def test_the_checker_finds_a_driver_reaching_past_the_engine():
    api = {"tick", "receive", "nodes"}
    bad = ("from mavroute.control.router import Router\n"
           "from .control import schedule\n"
           "def step(engine, self, now):\n"
           "    engine.tick(now)\n"
           "    engine.nodes.live_sysids(now)\n"
           "    if engine.router.due(now):\n"
           "        self.engine._deadline = None\n"
           "    self._engine().recompute_now(now)\n")
    assert sorted(violations(bad, "x.py", api)) == [
        "x.py:1: imports the router's part mavroute.control.router",
        "x.py:2: imports the router's part .control",
        "x.py:6: reads .router",
        "x.py:7: engine._deadline is not Engine's public API",
        "x.py:8: engine.recompute_now is not Engine's public API",
    ]
    assert violations("def f(engine, now):\n    return engine.tick(now)\n", "y.py", api) == []


def test_the_engine_api_is_read_from_its_class():
    api = engine_api(ENGINE.read_text())
    assert {"receive", "tick", "next_deadline_s", "start_recompute", "finish_recompute",
            "abandon", "nodes", "counters"} <= api
    assert "router" in api  # the engine owns it; the drivers may not read it
    assert not any(n.startswith("_") for n in api)


def test_no_driver_reaches_past_the_engine():
    api = engine_api(ENGINE.read_text())
    found = []
    for name in DRIVERS:
        found += violations((ROOT / name).read_text(), name, api)
    assert found == []


def test_the_tests_handle_is_the_only_router_in_the_service():
    source = (ROOT / "mavroute" / "service.py").read_text()
    reads = [n for n in ast.walk(ast.parse(source))
             if isinstance(n, ast.Attribute) and n.attr == "router"]
    assert len(reads) == 1  # ``return self.engine.router`` in the property
