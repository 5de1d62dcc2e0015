"""The import graph of mavroute/ and sim/: no cycles, and imports only go down the layers.

The graph is built from the source with :mod:`ast`, without importing anything. It counts
every ``import`` and ``from ... import`` of a module inside the project, at module level and
inside functions and methods alike (a lazy import is still a dependency), with relative
imports resolved. Imports of the standard library and third-party packages are ignored, as
are imports under ``if TYPE_CHECKING:`` (they never run) and dynamic imports through
:mod:`importlib` (ast cannot see them).

``from pkg import name`` depends on the module ``pkg.name`` when that is a module of the
project, and on ``pkg`` (its ``__init__``) otherwise. The cycle check counts the edge to
``a.b.c`` only; the layering check also knows that importing ``a.b.c`` runs the ``__init__``
of ``a`` and ``a.b`` first, so a package's module-level imports must suit the lowest layer of
the modules inside it (``mavroute.link`` must not import the codec eagerly, since
``mavroute.link.events`` lies below it).

To adjust the layering, edit :data:`LAYERS`: one entry per layer, lowest first, each with the
module names or package prefixes that belong to it. A module belongs to the entry with the
longest prefix that matches it, so a module not listed yet (the tree is being moved) takes
the layer of its package (``mavroute.link._framing`` is in "link"). A module that no entry
covers (a new ``mavroute/foo.py``) takes :data:`UNLISTED_LAYER`, and violation messages say
when a layer came from that default.

A third check keeps the core sans-IO: no module below the "io" layer (nor mavroute.replay)
imports asyncio, socket or selectors, directly or through the modules it imports.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("mavroute", "sim")

LAYERS: list[tuple[str, tuple[str, ...]]] = [
    ("model", (
        "mavroute:",  # the package __init__ only (see layer_of)
        "mavroute.ids",
        "mavroute.text",
        "mavroute.argtypes",
        "mavroute.config_file",
        "mavroute.settings",  # how a config's fields declare their flags and checks
        "mavroute.logutil",
        "mavroute.logsetup",
        "mavroute.geo",
        "mavroute.channel",
        "mavroute.delay",
        "mavroute.topology",
        "mavroute.importance",
        "mavroute.optimum",
        "mavroute.scenario",
        "mavroute.testbed.metrics",  # what a testbed's packets say
        "mavroute.stats",  # paired intervals over seeds: numpy and scipy only
    )),
    ("rl", (
        "mavroute.rl",
        "mavroute.rl.online",  # learns from measured hop delays; no control
    )),
    ("link.events", (
        "mavroute.link.events",
    )),
    ("link", (
        "mavroute.link",  # the package, codec and its private modules, dialect, tlog
    )),
    ("control", (
        "mavroute.control",
        "mavroute.control.measured",  # ROUTE_HOP_REPORT's estimates
        "mavroute.agent",  # the UAV side's sans-IO core: address plan, probes, routes
    )),
    ("recovery/experiments", (
        "mavroute.recovery",
        "mavroute.experiments",
    )),
    ("io", (
        "mavroute.link.transport",
        "mavroute.state",
        "mavroute.service",
        "mavroute.replay",
        "mavroute.sendlog",
        "mavroute.client",
        "mavroute.logdump",
        "mavroute.http",
        "mavroute.agent.run",
        "mavroute.agent.kernel",
    )),
    ("sim", (
        "sim",
        "sim.service_mode",  # the service's engine as a field-world mode
        "sim.online_traces",
    )),
    ("field experiment", (
        "mavroute.experiments.field",  # runs the field world of sim/ (loaded by name)
        "mavroute.experiments.field_union",  # the field tables of several subset runs
    )),
    ("demo/cli", (
        "mavroute.demo",
        "mavroute.ops_cli",
        "mavroute.cli",
        "mavroute.__main__",
        "mavroute.agent.cli",
        "mavroute.testbed",
    )),
]
"""Layers, lowest first. A module may import modules of its own layer or of a lower one.
Each entry is a module name, which covers the modules below it too, or a name ending in
``:``, which covers that one module only."""

UNLISTED_LAYER = "demo/cli"
"""The layer of a module no entry covers (a new top-level ``mavroute`` module): the top, so
it may import anything, and a lower module that imports it is reported until it is listed."""

def module_files() -> dict[str, Path]:
    """Every module of :data:`PACKAGES`: dotted name -> file (a package is its __init__)."""
    modules = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            modules[".".join(parts)] = path
    return modules


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _imports(tree: ast.AST):
    """(node, at_module_level) for every Import and ImportFrom that can run (not under
    ``if TYPE_CHECKING:``); imports inside a function or lambda are not at module level."""
    stack = [(tree, True)]
    while stack:
        node, top = stack.pop()
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            stack.extend((child, top) for child in node.orelse)
            continue
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node, top
        inner = top and not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
        stack.extend((child, inner) for child in ast.iter_child_nodes(node))


def _known(name: str, modules) -> str | None:
    """``name`` if it is a project module, else its longest project ancestor (None: none)."""
    parts = name.split(".")
    while parts:
        candidate = ".".join(parts)
        if candidate in modules:
            return candidate
        parts.pop()
    return None


def imports_of(module: str, path: Path, modules, module_level_only: bool = False) -> set[str]:
    """The project modules that ``module`` (in ``path``) imports; with ``module_level_only``,
    only those imported when the module itself is imported (not inside functions)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    is_package = path.name == "__init__.py"
    found: set[str] = set()
    for node, top in _imports(tree):
        if module_level_only and not top:
            continue
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        else:
            if node.level:
                base = module.split(".")
                if not is_package:
                    base = base[:-1]
                base = base[:len(base) - (node.level - 1)]
                prefix = ".".join(base + ([node.module] if node.module else []))
            else:
                prefix = node.module or ""
            targets = []
            for alias in node.names:
                full = f"{prefix}.{alias.name}"
                targets.append(full if full in modules else prefix)
        for target in targets:
            known = _known(target, modules)
            if known is not None and known != module:
                found.add(known)
    return found


def stdlib_imports_of(path: Path) -> set[str]:
    """Top-level names of every absolute import in ``path`` (``asyncio``, ``numpy``, ...)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    names = set()
    for node, _ in _imports(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif not node.level and node.module:
            names.add(node.module.split(".")[0])
    return names


def import_graph(module_level_only: bool = False) -> dict[str, set[str]]:
    """module -> the project modules it imports (see :func:`imports_of`)."""
    modules = module_files()
    return {name: imports_of(name, path, modules, module_level_only)
            for name, path in modules.items()}


def layer_of(module: str) -> tuple[int, str, bool]:
    """(layer index, layer name, whether the layer is :data:`UNLISTED_LAYER`'s default)."""
    best: tuple[int, int, str] | None = None  # (prefix length, index, name)
    for index, (name, prefixes) in enumerate(LAYERS):
        for prefix in prefixes:
            exact = prefix.endswith(":")
            prefix = prefix.rstrip(":")
            if module == prefix or (not exact and module.startswith(prefix + ".")):
                if best is None or len(prefix) > best[0]:
                    best = (len(prefix), index, name)
    if best is None:
        index = [name for name, _ in LAYERS].index(UNLISTED_LAYER)
        return index, UNLISTED_LAYER, True
    return best[1], best[2], False


def find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One cycle (a list of modules, first repeated last) per strongly connected component
    of more than one module (Tarjan's algorithm, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    components: list[list[str]] = []
    counter = 0
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph.get(child, ())))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                parent = work[-1][0]
                low[parent] = min(low[parent], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.append(member)
                    if member == node:
                        break
                if len(component) > 1:
                    components.append(sorted(component))
    return [_cycle_in(graph, set(c)) for c in components]


def _cycle_in(graph: dict[str, set[str]], component: set[str]) -> list[str]:
    """A shortest cycle through the smallest module of ``component`` (breadth-first)."""
    start = min(component)
    previous: dict[str, str] = {}
    frontier = [start]
    while frontier:
        nxt = []
        for node in frontier:
            for child in sorted(graph[node] & component):
                if child == start:
                    path = [node]
                    while path[-1] != start:
                        path.append(previous[path[-1]])
                    return [*reversed(path), start]
                if child not in previous:
                    previous[child] = node
                    nxt.append(child)
        frontier = nxt
    raise AssertionError(f"no cycle found in component {sorted(component)}")


def upward_imports(graph: dict[str, set[str]], eager: dict[str, set[str]]) -> list[str]:
    """One line per import from a lower layer to a higher one.

    ``graph`` holds every import; ``eager`` only the module-level ones. Importing a module
    first runs the ``__init__`` of each package above it, so a package's module-level
    imports count as imports of every module inside it.
    """
    lines = []
    for module in sorted(graph):
        mine, my_name, my_default = layer_of(module)
        for target in sorted(graph[module]):
            theirs, their_name, their_default = layer_of(target)
            if theirs > mine:
                note = f" (not in LAYERS: {UNLISTED_LAYER} by default)" \
                    if my_default or their_default else ""
                lines.append(f"{module} [{my_name}] imports {target} [{their_name}]{note}")
        parts = module.split(".")
        for k in range(1, len(parts)):
            package = ".".join(parts[:k])
            for target in sorted(eager.get(package, ())):
                theirs, their_name, _ = layer_of(target)
                if theirs > mine:
                    lines.append(f"{module} [{my_name}] runs its package {package}, which "
                                 f"imports {target} [{their_name}] at module level")
    return lines


IO_MODULES = frozenset({"asyncio", "socket", "selectors"})
"""Standard-library modules that only the I/O layers may import."""
SANS_IO_EXTRA = ("mavroute.replay",)
"""Modules outside the layers below "io" that must stay sans-IO too (issue 8: replay
drives the same engine as the service and never imports asyncio)."""


def io_reaches() -> list[str]:
    """One line per sans-IO module that imports an I/O module, directly or through others."""
    modules = module_files()
    graph = import_graph()
    first_io = {name: sorted(stdlib_imports_of(path) & IO_MODULES)
                for name, path in modules.items()}
    io = [name for name, _ in LAYERS].index("io")
    sans_io = [m for m in sorted(modules) if layer_of(m)[0] < io or m in SANS_IO_EXTRA]
    lines = []
    for module in sans_io:
        previous: dict[str, str] = {module: ""}
        frontier = [module]
        while frontier:  # breadth-first: report the shortest chain to each I/O import
            nxt = []
            for node in frontier:
                if first_io[node]:
                    chain = [node]
                    while previous[chain[-1]]:
                        chain.append(previous[chain[-1]])
                    names = ", ".join(first_io[node])
                    how = (f"imports {names}" if node == module else
                           f"reaches {names} through {' -> '.join(reversed(chain))}")
                    lines.append(f"{module} [{layer_of(module)[1]}] {how}")
                    nxt = []
                    break
                for child in sorted(graph[node]):
                    if child not in previous:
                        previous[child] = node
                        nxt.append(child)
            frontier = nxt
    return lines


# --- the checker itself ----------------------------------------------------------------------

def test_cycle_finder_reports_a_cycle_and_only_cycles():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": set()}
    assert find_cycles(graph) == [["a", "b", "c", "a"]]
    assert find_cycles({"a": {"b"}, "b": set()}) == []
    assert find_cycles({"a": {"b"}, "b": {"a"}}) == [["a", "b", "a"]]


def test_relative_imports_resolve_and_lazy_imports_count(tmp_path):
    source = ("from . import dialect\n"
              "from .events import X\n"
              "from ..ids import slot\n"
              "import numpy\n"
              "def f():\n"
              "    from ..rl import learn_route\n"
              "if TYPE_CHECKING:\n"
              "    from ..service import ServiceConfig\n")
    path = tmp_path / "codec.py"
    path.write_text(source)
    modules = {"mavroute", "mavroute.ids", "mavroute.rl", "mavroute.service", "mavroute.link",
               "mavroute.link.codec", "mavroute.link.dialect", "mavroute.link.events"}
    assert imports_of("mavroute.link.codec", path, modules) == {
        "mavroute.link.dialect", "mavroute.link.events", "mavroute.ids", "mavroute.rl"}


def test_layers_classify_the_target_tree():
    assert layer_of("mavroute.link.events")[1] == "link.events"
    assert layer_of("mavroute.link._framing")[1] == "link"
    assert layer_of("mavroute.link.transport")[1] == "io"
    assert layer_of("mavroute.control.notices")[1] == "control"
    assert layer_of("mavroute.rl.certified")[1] == "rl"
    assert layer_of("sim.swarm")[1] == "sim"
    assert layer_of("mavroute.cli")[1] == "demo/cli"
    assert layer_of("mavroute") == (0, "model", False)
    assert layer_of("mavroute.newthing") == (len(LAYERS) - 1, "demo/cli", True)


def test_a_package_init_counts_for_every_module_inside_it():
    graph = {"mavroute.link": {"mavroute.link.codec"}, "mavroute.link.codec": set(),
             "mavroute.link.events": set(), "mavroute.control.router": {"mavroute.cli"},
             "mavroute.cli": set()}
    eager = {**graph, "mavroute.control.router": set()}
    assert upward_imports(graph, eager) == [
        "mavroute.control.router [control] imports mavroute.cli [demo/cli]",
        "mavroute.link.events [link.events] runs its package mavroute.link, which imports "
        "mavroute.link.codec [link] at module level"]


# --- the tree ------------------------------------------------------------------------------

def test_no_import_cycle():
    cycles = find_cycles(import_graph())
    assert not cycles, "import cycles (each module imports the next):\n" + "\n".join(
        " -> ".join(cycle) for cycle in cycles)


def test_no_module_imports_a_higher_layer():
    violations = upward_imports(import_graph(), import_graph(True))
    order = " < ".join(name for name, _ in LAYERS)
    assert not violations, (f"imports must go down the layers ({order}; see LAYERS in "
                            "tests/test_layers.py):\n" + "\n".join(violations))


def test_sans_io_modules_never_reach_asyncio_or_sockets():
    violations = io_reaches()
    assert not violations, ("only the layers from \"io\" up may use asyncio or sockets "
                            "(and mavroute.replay may not):\n" + "\n".join(violations))
