"""Does NIRM break the swarm faster than the baseline rankings? (Sec. III-A)

For each scenario seed and swarm size N, each ranking of :data:`mavroute.importance.METHODS`
and each attack mode (static: ranked once on the intact graph; sequential: re-ranked after
every removal), destroy the top ``round(f * N)`` UAVs for attacked fractions f = 0, 5 %, ..,
50 % and measure:

- ``lcc_fraction``: nodes in the largest connected component, over N;
- ``flows_routable_fraction``: of ``FLOWS`` random flows (pairs connected before the attack),
  the fraction still connected: both endpoints alive and a path between them;
- ``alive_flows_routable_fraction``: the same among flows whose two endpoints survived, so that
  it measures partitioning alone (every ranking destroys the same number of nodes, and random
  endpoints die at about the same rate under any of them).

Bands are 95 % percentile-bootstrap confidence intervals of the mean over seeds (summary
columns ``<value>_ci_lo`` and ``<value>_ci_hi``). The attacker here hits the network, not one
flow, so no node is protected. No learner runs, so
``--preset`` does not apply.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .. import importance, scenario
from .common import (RunConfig, components, new_figure, plot_band, random_flows,
                     save_figure, series, summarise, summary_columns, write_csv)

NAME = "robustness"
DESCRIPTION = "largest component and routable flows against attacked fraction, per ranking"

ATTACKED_FRACTIONS = tuple(round(0.05 * k, 2) for k in range(11))
"""0, 5 %, .., 50 % of the swarm destroyed."""
MODES = {"static": False, "sequential": True}
MARKERS = {"nirm": "o", "degree": "s", "closeness": "^", "betweenness": "D", "random": "x"}
"""One marker per ranking, so that overlapping curves stay distinguishable."""
FLOWS = 200
"""Random flows per scenario."""
NODES = (20, 50, 100)
NODES_QUICK = (12,)

KEYS = ["n_nodes", "method", "mode", "attacked_fraction"]
VALUES = ["lcc_fraction", "flows_routable_fraction", "alive_flows_routable_fraction"]
COLUMNS = ["seed", *KEYS, "attacked_nodes", *VALUES]
STATS = ("mean", "ci_lo", "ci_hi", "n")
"""Per group: the mean over seeds, its 95 % percentile-bootstrap CI, the count."""


def attack_metrics(links: np.ndarray, attacked_idx: list[int],
                   flows: list[tuple[int, int]]) -> dict[str, float]:
    """The three measures of the module docstring after destroying ``attacked_idx``."""
    n = len(links)
    alive = np.ones(n, dtype=bool)
    alive[attacked_idx] = False
    after = links & alive[:, None] & alive[None, :]
    labels = components(after)
    sizes = np.bincount(labels[alive], minlength=labels.max() + 1) if alive.any() else [0]
    routable = [alive[s] and alive[d] and labels[s] == labels[d] for s, d in flows]
    alive_flows = [ok for (s, d), ok in zip(flows, routable) if alive[s] and alive[d]]
    return {
        "lcc_fraction": float(np.max(sizes)) / n,
        "flows_routable_fraction": float(np.mean(routable)) if flows else float("nan"),
        "alive_flows_routable_fraction":
            float(np.mean(alive_flows)) if alive_flows else float("nan"),
    }


def one_scenario(n_nodes: int, seed: int) -> list[dict]:
    """Every (method, mode, fraction) row for the swarm ``scenario.generate(n_nodes, seed)``."""
    topo = scenario.generate(n_nodes, seed).topology()
    graph = topo.graph()
    flows = random_flows(topo.links, FLOWS, np.random.default_rng(seed))
    k_max = round(max(ATTACKED_FRACTIONS) * n_nodes)
    rows = []
    for method in importance.METHODS:
        for mode, sequential in MODES.items():
            # The first k targets of a sequential order do not depend on how many follow, so
            # one order of length k_max serves every fraction.
            order = importance.attack_order(graph, k_max, method, sequential, seed=seed)
            for fraction in ATTACKED_FRACTIONS:
                k = round(fraction * n_nodes)
                rows.append({"seed": seed, "n_nodes": n_nodes, "method": method, "mode": mode,
                             "attacked_fraction": fraction, "attacked_nodes": k,
                             **attack_metrics(topo.links, topo.indices(order[:k]), flows)})
    return rows


def plot(summary: list[dict], n_nodes: int, path: Path) -> Path:
    """2 x 2 grid: rows are LCC and routable flows, columns the static and sequential modes."""
    fig, axes = new_figure(2, 2)
    for col, mode in enumerate(MODES):
        for row, (value, label) in enumerate((("lcc_fraction", "largest component / N"),
                                              ("flows_routable_fraction", "flows routable"))):
            ax = axes[row, col]
            for method in importance.METHODS:
                x, mean, lo, hi = series(summary, "attacked_fraction", value,
                                         lambda r: (r["n_nodes"], r["mode"], r["method"])
                                         == (n_nodes, mode, method))
                plot_band(ax, 100 * x, mean, lo, hi, method, marker=MARKERS[method],
                          markersize=4)
            ax.set(title=f"N = {n_nodes}, {mode} ranking", xlabel="attacked UAVs (%)",
                   ylabel=f"{label}: mean, 95 % CI", ylim=(0, 1.05))
            ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize="small")
    return save_figure(fig, path)


def run(config: RunConfig) -> list[Path]:
    """All sizes x seeds; writes the raw CSV, a per-group summary and one PNG per N."""
    sizes = NODES_QUICK if config.quick else NODES
    tasks = [(n, seed) for n in sizes for seed in range(config.seeds)]
    rows = [row for per_task in config.map(one_scenario, tasks, desc=NAME)
            for row in per_task]
    summary = summarise(rows, KEYS, VALUES, STATS)
    written = [write_csv(config.path(f"{NAME}.csv"), rows, COLUMNS),
               write_csv(config.path(f"{NAME}_summary.csv"), summary,
                         summary_columns(KEYS, VALUES, STATS))]
    written += [plot(summary, n, config.path(f"{NAME}_n{n}.png")) for n in sizes]
    return written
