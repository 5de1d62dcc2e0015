"""Benchmark 7: learning time against N up to 2,000 UAVs, beside Dijkstra measured in the same run.

``python -m tools.bench --only scale`` (not in the default set: it takes minutes). For each N
and each area rule, a few seeded swarms from ``scenario.generate(N, seed, max_id=None)`` (past
one MAVLink network's 254 ids: an in-memory research swarm) and random connected flows on each:

- the learner: ``learn_route`` with the project default (certified Sarsa(lambda)), CPU time of
  the whole call, which includes building its MDP from the delay matrix;
- Dijkstra: scipy's search from the flow's source on a sparse graph built ONCE per swarm
  (the build is timed apart and not charged to any flow), CPU time of the search alone.

Both are timed side by side on the same flows; the row's ratio is median learner / median
Dijkstra at each N. Every learned path is also checked against Dijkstra's delay, and the
flows whose certified stopping rule fired within the episode budget are counted (the others
stopped at the budget, whatever their path). Two area
rules: the paper's 1 km square whatever N (density grows with N) and a constant density (the
paper's N = 250 per km^2, the side growing with sqrt(N)). The curve goes to ``scale.csv`` and
``scale.png`` in the output directory.
"""

from __future__ import annotations

import csv
import math
import time
from pathlib import Path

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components, dijkstra

from mavroute import scenario
from mavroute.rl import learn_route

from .learner import progress
from .report import Row, Section, fmt

AREAS = ("paper", "density")
"""``paper``: 1 km square at every N; ``density``: the paper's N = 250 per km^2."""
DENSITY_NODES = 250
COLUMNS = ("area", "N", "side_m", "swarms", "flows", "median_hops", "mean_degree",
           "optimal_flows", "certified_flows", "learn_ms_median", "learn_ms_p90", "episodes_median",
           "dijkstra_ms_median", "graph_build_ms_median", "ratio_learn_per_dijkstra")


def side_m(n_nodes: int, area: str) -> float:
    """Side of the square swarm area for ``n_nodes`` under an area rule of :data:`AREAS`."""
    if area == "paper":
        return 1000.0
    return 1000.0 * math.sqrt(n_nodes / DENSITY_NODES)


def sparse_graph(delay_s: np.ndarray) -> csr_matrix:
    """The delay matrix as scipy's sparse graph (``inf`` entries are absent edges)."""
    rows, cols = np.nonzero(np.isfinite(delay_s))
    return csr_matrix((delay_s[rows, cols], (rows, cols)), shape=delay_s.shape)


def measure(n_nodes: int, area: str, swarms: int, flows: int, seed: int) -> dict:
    """One point of the curve: ``swarms`` seeded swarms with ``flows`` connected flows each."""
    rng = np.random.default_rng([seed, n_nodes, AREAS.index(area)])
    learn_ms, dijkstra_ms, build_ms, episodes, hops, degrees = [], [], [], [], [], []
    optimal = certified = 0
    side = side_m(n_nodes, area)
    for _ in range(swarms):
        topo = scenario.generate(n_nodes, seed=int(rng.integers(2**31)), area_m=side,
                                 max_id=None).topology()
        delay = topo.delay_s
        degrees.append(float(topo.links.sum(axis=1).mean()))
        start = time.process_time()
        graph = sparse_graph(delay)                       # once per swarm, not per flow
        build_ms.append((time.process_time() - start) * 1e3)
        _, labels = connected_components(graph, directed=False)
        for _ in range(flows):
            s = int(rng.integers(n_nodes))
            peers = np.flatnonzero((labels == labels[s]) & (np.arange(n_nodes) != s))
            if peers.size == 0:
                continue
            d = int(peers[rng.integers(peers.size)])
            start = time.process_time()
            dist, _ = dijkstra(graph, directed=True, indices=s, return_predecessors=True)
            dijkstra_ms.append((time.process_time() - start) * 1e3)
            start = time.process_time()
            result = learn_route(delay, s, d)
            learn_ms.append((time.process_time() - start) * 1e3)
            episodes.append(result.episodes)
            hops.append(len(result.path) - 1 if result.path else 0)
            optimal += bool(result.path) and result.delay_s <= dist[d] * (1 + 1e-9)
            certified += result.converged
    learn_median = float(np.median(learn_ms))
    dijkstra_median = float(np.median(dijkstra_ms))
    return {"area": area, "N": n_nodes, "side_m": round(side, 1), "swarms": swarms,
            "flows": len(learn_ms), "median_hops": float(np.median(hops)),
            "mean_degree": round(float(np.mean(degrees)), 1), "optimal_flows": int(optimal),
            "certified_flows": int(certified),
            "learn_ms_median": learn_median,
            "learn_ms_p90": float(np.percentile(learn_ms, 90)),
            "episodes_median": float(np.median(episodes)),
            "dijkstra_ms_median": dijkstra_median,
            "graph_build_ms_median": float(np.median(build_ms)),
            "ratio_learn_per_dijkstra": learn_median / max(dijkstra_median, 1e-6)}


def write_csv(path: Path, points: list[dict]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=COLUMNS)
        writer.writeheader()
        for p in points:
            writer.writerow({k: round(p[k], 4) if isinstance(p[k], float) else p[k]
                             for k in COLUMNS})


def plot(path: Path, points: list[dict]) -> None:
    """Learner and Dijkstra CPU time against N (log-log), one line per area rule, and the
    ratio on a second panel."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (times, ratio) = plt.subplots(1, 2, figsize=(11, 4.2))
    for area, style in zip(AREAS, ("-", "--")):
        pts = [p for p in points if p["area"] == area]
        if not pts:
            continue
        n = [p["N"] for p in pts]
        label = "1 km square" if area == "paper" else f"{DENSITY_NODES} UAVs/km^2"
        times.plot(n, [p["learn_ms_median"] for p in pts], "o" + style, color="C0",
                   label=f"learn_route, {label}")
        times.plot(n, [p["dijkstra_ms_median"] for p in pts], "s" + style, color="C1",
                   label=f"Dijkstra search, {label}")
        ratio.plot(n, [p["ratio_learn_per_dijkstra"] for p in pts], "o" + style, color="C2",
                   label=label)
    times.set(xscale="log", yscale="log", xlabel="UAVs N", ylabel="median CPU ms per flow",
              title="Learning time vs Dijkstra (graph built once per swarm)")
    ratio.set(xscale="log", yscale="log", xlabel="UAVs N", ylabel="learner / Dijkstra",
              title="Ratio, same flows, same run")
    for ax in (times, ratio):
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def scale(nodes=(50, 100, 250, 500, 1000, 2000), swarms: int = 3, flows: int = 10,
          seed: int = 7, output_dir: Path | None = None) -> Section:
    """Benchmark 7: one row per (area rule, N); CSV and PNG in ``output_dir`` when given."""
    start = time.monotonic()
    points, rows = [], []
    for area in AREAS:
        for n in nodes:
            progress(f"scale N={n} ({area} area): {swarms} swarms x {flows} flows, "
                     f"learn_route vs Dijkstra")
            p = measure(n, area, swarms, flows, seed)
            points.append(p)
            rows.append(Row(
                f"scale N={n} ({area})",
                f"learn_route median {fmt(p['learn_ms_median'])} ms CPU (p90 "
                f"{fmt(p['learn_ms_p90'])}), {fmt(p['episodes_median'])} episodes, "
                f"{p['optimal_flows']}/{p['flows']} flows optimal, {p['certified_flows']} "
                f"certified within the budget; mean degree "
                f"{fmt(p['mean_degree'])}, median {fmt(p['median_hops'])} hops",
                "every learned path Dijkstra-optimal", p["optimal_flows"] == p["flows"],
                f"{fmt(p['ratio_learn_per_dijkstra'])}x Dijkstra's search "
                f"({fmt(p['dijkstra_ms_median'])} ms; graph build "
                f"{fmt(p['graph_build_ms_median'])} ms once per swarm)"))
    files = ""
    if output_dir is not None:
        write_csv(output_dir / "scale.csv", points)
        plot(output_dir / "scale.png", points)
        files = f" The curve: `{output_dir / 'scale.csv'}`, `{output_dir / 'scale.png'}`."
        progress(f"wrote {output_dir / 'scale.csv'} and scale.png")
    detail = (f"`tools.bench.scale` (seed {seed}): `learn_route` (certified Sarsa(lambda), the "
              f"default) against scipy's Dijkstra search on a sparse graph built once per swarm "
              f"(build time reported apart), CPU ms per flow, {swarms} swarms x {flows} random "
              f"connected flows per N. 'paper': 1 km square; 'density': {DENSITY_NODES} UAVs "
              f"per km^2." + files + "\n\n" + markdown(points))
    return Section("Scale", rows, detail, time.monotonic() - start)


def markdown(points: list[dict]) -> str:
    head = ("| area | N | side m | mean degree | flows | optimal | certified | median hops | "
            "learn ms | episodes | Dijkstra ms | learn / Dijkstra |")
    lines = [head, "|" + "---|" * 12]
    for p in points:
        lines.append(f"| {p['area']} | {p['N']} | {fmt(p['side_m'])} | {fmt(p['mean_degree'])} "
                     f"| {p['flows']} | {p['optimal_flows']} | {p['certified_flows']} | "
                     f"{fmt(p['median_hops'])} | "
                     f"{fmt(p['learn_ms_median'])} | {fmt(p['episodes_median'])} | "
                     f"{fmt(p['dijkstra_ms_median'])} | "
                     f"{fmt(p['ratio_learn_per_dijkstra'])} |")
    return "\n".join(lines)
