"""The known result as a check on the forwarding plane: Boyan and Littman's 6x6 irregular grid.

J. A. Boyan and M. L. Littman (NIPS 6, 1994) report that on their "6x6 irregular grid" (their
Fig. 1) Q-routing delivers packets faster than shortest-path routing under high load, while
shortest paths win at low load. This module rebuilds the setting on :class:`sim.world.FieldWorld`
and measures the mean delivery time per offered load for each routing mode:

    python -m sim.boyan_littman --out DIR [--loads 0.5,1,...] [--seeds 0,1,2] [--quick]

writes ``DIR/boyan_littman.csv`` (one row per mode, load and seed) and ``DIR/boyan_littman.png``
(mean over seeds with the 95 % interval).

The grid, as built here (:func:`irregular_grid_edges`): our reading of their Fig. 1, not a copy
of it (the exact edge list is not in the text). Nodes are ``6 row + col``, row 0 at the top. A
full 6x6 grid is cut into a left half (columns 0-2) and a right half (columns 3-5): every link
between column 2 and column 3 is removed except two bridges, one on row 0 (the top edge) and one
on row 2 (the middle). Traffic between the halves must cross a bridge, and the hop-count shortest
path of almost every such pair runs over the middle bridge, which is what makes shortest paths
congest at high load while another route stays idle.

The setting: every node has one FIFO queue and one transmitter; each hop takes 1 time unit
(seconds here) on the air and no propagation; packets arrive as a Poisson process of ``load``
packets per time unit over the whole network, between two distinct nodes drawn uniformly;
queues are unbounded. The first packets (the warm-up, while Q-routing learns) are not
measured; after the last arrival the world runs until every packet has been delivered or
dropped, so a saturated mode's backlog shows up in its delay instead of being left out.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .linkstate import LinkState
from .modes import ShortestPath
from .qrouting import QRouting, QRoutingConfig
from .world import FieldConfig, FieldWorld, FixedLinks

ROWS = COLS = 6
BRIDGE_ROWS = (0, 2)
"""Rows whose column-2 to column-3 link is kept."""

MODES = {
    "shortest_path": lambda: ShortestPath(metric="hops"),
    "q_routing": lambda: QRouting(),
    "q_routing_zero_load": lambda: QRouting(QRoutingConfig(initial="zero_load")),
    "link_state": lambda: LinkState(hello_interval_s=10.0, metric="delay", first_hello_s=0.0,
                                    max_jitter_s=0.0),
}
"""Mode name -> factory. ``q_routing`` is as published (eta 0.5, Q starts at 0);
``q_routing_zero_load`` is ours (Q starts at the zero-load delays); link state routes on
queue-aware Dijkstra from hellos every 10 time units."""

SATURATED_BACKLOG = 500
"""A mean backlog above this many packets when arrivals stop marks a saturated mode."""

DEFAULT_LOADS = (0.5, 1.0, 1.5, 1.75, 2.0, 2.25, 2.5, 3.0)
FIELDS = ("mode", "load", "seed", "created", "delivered", "delivery_ratio", "mean_delay_s",
          "p95_delay_s", "mean_hops", "over_optimum", "control_per_packet", "dropped_ttl",
          "backlog_at_end")


def node(row: int, col: int) -> int:
    """Index of the node at ``row``, ``col``."""
    return ROWS * row + col


def irregular_grid_edges() -> list[tuple[int, int]]:
    """The links of the 6x6 irregular grid as built here (module docstring).

    Examples
    --------
    >>> edges = irregular_grid_edges()
    >>> len(edges)                        # 60 of a full grid, less 4 cut between the halves
    56
    >>> (node(0, 2), node(0, 3)) in edges, (node(1, 2), node(1, 3)) in edges
    (True, False)
    """
    edges = []
    for r in range(ROWS):
        for c in range(COLS):
            if c + 1 < COLS and (c != 2 or r in BRIDGE_ROWS):
                edges.append((node(r, c), node(r, c + 1)))
            if r + 1 < ROWS:
                edges.append((node(r, c), node(r + 1, c)))
    return edges


def run_one(mode: str, load: float, seed: int, warmup_packets: int = 20_000,
            packets: int = 10_000, ttl_hops: int = 64, decide_at: str = "head") -> dict:
    """One run: ``mode`` on the grid at ``load`` packets per time unit; the measured row.

    Arrivals last ``(warmup_packets + packets) / load`` time units; the packets created after
    the first ``warmup_packets / load`` are measured. ``backlog_at_end`` is the number of
    packets in the network when the arrivals stop: a few for a stable mode, thousands (and
    growing with the run) for a saturated one, whose mean delay then depends on the run length.
    """
    links = FixedLinks(ROWS * COLS, irregular_grid_edges(), transmission_s=1.0)
    world = FieldWorld(links, MODES[mode](), FieldConfig(ttl_hops=ttl_hops, decide_at=decide_at),
                       seed=seed)
    duration_s = (warmup_packets + packets) / load
    warmup_s = warmup_packets / load
    world.poisson_traffic(load, until_s=duration_s)
    world.run_until(duration_s)
    backlog = world.in_flight()
    control_at_end = world.mode.control_messages
    drain_s = duration_s
    while world.in_flight() and drain_s < 50 * duration_s:
        drain_s += duration_s
        world.run_until(drain_s)
    s = world.summary(since_s=warmup_s)
    window = [d for d in world.deliveries if warmup_s <= d.created_s <= duration_s]
    delays = np.array([d.delay_s for d in window])
    return {"mode": mode, "load": load, "seed": seed, "created": s["created"],
            "delivered": s["delivered"], "delivery_ratio": s["delivery_ratio"],
            "mean_delay_s": float(delays.mean()) if len(delays) else math.nan,
            "p95_delay_s": float(np.percentile(delays, 95)) if len(delays) else math.nan,
            "mean_hops": s["mean_hops"], "over_optimum": s["over_optimum"],
            "control_per_packet": control_at_end / max(1, world.counters["created"]),
            "dropped_ttl": s["dropped"]["ttl"], "backlog_at_end": backlog}


def mean_ci95(values: Sequence[float]) -> tuple[float, float]:
    """Mean and the half-width of its 95 % t interval (nan half-width for one value)."""
    from scipy import stats

    v = np.asarray(values, dtype=float)
    if len(v) < 2:
        return float(v.mean()), math.nan
    return float(v.mean()), float(stats.t.ppf(0.975, len(v) - 1) * v.std(ddof=1)
                                  / math.sqrt(len(v)))


def table(rows: list[dict]) -> list[dict]:
    """Mean delivery time (and interval) per mode and load over seeds."""
    out = []
    for mode in dict.fromkeys(r["mode"] for r in rows):
        for load in sorted({r["load"] for r in rows if r["mode"] == mode}):
            sel = [r for r in rows if r["mode"] == mode and r["load"] == load]
            mean, half = mean_ci95([r["mean_delay_s"] for r in sel])
            out.append({"mode": mode, "load": load, "seeds": len(sel), "mean_delay_s": mean,
                        "ci95_s": half,
                        "delivery_ratio": float(np.mean([r["delivery_ratio"] for r in sel])),
                        "backlog_at_end": float(np.mean([r["backlog_at_end"] for r in sel])),
                        "mean_hops": float(np.mean([r["mean_hops"] for r in sel]))})
    return out


def markdown(summary: list[dict]) -> str:
    """The table of :func:`table` as Markdown: one row per load, one column per mode."""
    modes = list(dict.fromkeys(r["mode"] for r in summary))
    loads = sorted({r["load"] for r in summary})
    cell = {(r["mode"], r["load"]): r for r in summary}
    lines = ["| load (packets/unit) | " + " | ".join(modes) + " |",
             "| --- |" + " --- |" * len(modes)]
    for load in loads:
        parts = []
        for m in modes:
            r = cell.get((m, load))
            if r is None:
                parts.append("")
                continue
            flag = " (saturated)" if r["backlog_at_end"] > SATURATED_BACKLOG else ""
            parts.append(f"{r['mean_delay_s']:.1f} ± {r['ci95_s']:.1f}{flag}")
        lines.append(f"| {load:g} | " + " | ".join(parts) + " |")
    return "\n".join(lines)


def plot(summary: list[dict], path: Path) -> None:
    """Mean delivery time against load, one line per mode, 95 % intervals as error bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for mode in dict.fromkeys(r["mode"] for r in summary):
        sel = [r for r in summary if r["mode"] == mode]
        ax.errorbar([r["load"] for r in sel], [r["mean_delay_s"] for r in sel],
                    yerr=[0 if math.isnan(r["ci95_s"]) else r["ci95_s"] for r in sel],
                    marker="o", capsize=3, label=mode)
    ax.set_xlabel("offered load (packets per time unit)")
    ax.set_ylabel("mean delivery time (time units)")
    ax.set_yscale("log")
    ax.set_title("6x6 irregular grid (Boyan and Littman), our queueing model")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sim.boyan_littman",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, required=True, help="directory for the CSV and PNG")
    parser.add_argument("--loads", default=",".join(f"{x:g}" for x in DEFAULT_LOADS),
                        help="offered loads, packets per time unit, comma-separated")
    parser.add_argument("--seeds", default="0,1,2", help="seeds, comma-separated")
    parser.add_argument("--modes", default=",".join(MODES), help="modes, comma-separated")
    parser.add_argument("--warmup-packets", type=int, default=20_000,
                        help="packets sent before measuring (default 20000)")
    parser.add_argument("--packets", type=int, default=10_000,
                        help="packets measured after the warm-up (default 10000)")
    parser.add_argument("--decide-at", choices=("head", "arrival"), default="head",
                        help="when a node picks a packet's next hop (default head, as published)")
    parser.add_argument("--quick", action="store_true",
                        help="a short run (2000 + 1000 packets, one seed)")
    args = parser.parse_args(argv)
    try:
        loads = [float(x) for x in args.loads.split(",")]
        seeds = [int(x) for x in args.seeds.split(",")]
    except ValueError as exc:
        parser.error(f"bad --loads or --seeds: {exc}")
    modes = args.modes.split(",")
    unknown = [m for m in modes if m not in MODES]
    if unknown:
        parser.error(f"unknown mode(s) {unknown}; choose from {list(MODES)}")
    if any(x <= 0 for x in loads):
        parser.error("loads must be > 0")
    warmup, packets = args.warmup_packets, args.packets
    if args.quick:
        warmup, packets, seeds = 2000, 1000, seeds[:1]
    if warmup < 0 or packets < 1:
        parser.error("need --warmup-packets >= 0 and --packets >= 1")
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    runs = [(m, x, s) for x in loads for m in modes for s in seeds]
    for k, (m, x, s) in enumerate(runs, 1):
        rows.append(run_one(m, x, s, warmup, packets, decide_at=args.decide_at))
        print(f"\r[{k}/{len(runs)}] {m} load {x:g} seed {s}", end="", file=sys.stderr,
              flush=True)
    print(file=sys.stderr)
    with open(args.out / "boyan_littman.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=FIELDS)
        writer.writeheader()
        writer.writerows(rows)
    summary = table(rows)
    plot(summary, args.out / "boyan_littman.png")
    print(markdown(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
