"""Fig. 3: end-to-end delay of the original and the recovered path against the swarm size N.

Per preset, size N and scenario seed, ``FLOWS_PER_SEED`` random flows are routed by each
learner with its stopping rule (``learn_route(episodes=None)``, at most the preset's episode
budget). Then the ``ceil(ATTACK_FRACTION * N)`` top UAVs by NIRM are destroyed (static ranking,
never the flow's endpoints; ``--attack relays``: among the relays of the flow's Dijkstra path)
and the learner recovers, warm-started from its Q-table. Flows the attack disconnects are not
drawn (nothing to recover). Column ``cut`` says whether the attack cut the flow
(:func:`~mavroute.experiments.learners.flow_cut`); the recovered rows of the summaries and of
the figure count only the flows it cut. Each learned path is scored against the Dijkstra
optimum of the same swarm (:func:`~mavroute.experiments.learners.score`).

Bands are 95 % percentile-bootstrap confidence intervals of the mean over flows (columns
``<value>_ci_lo`` and ``<value>_ci_hi``). ``delay-nodes_paired.csv`` compares the learners on
the same flows, pooled over N: the mean per-flow difference of their delays and of their
gaps, each with its bootstrap CI; ``delay-nodes_paired_by_n.csv`` does the same per N.

Variants (``RunConfig.variant``, one flag each): ``density``, ``queues`` and ``t_max_us``
(:func:`~mavroute.experiments.learners.swarm`), ``budget`` (a fixed number of episodes per
phase instead of the stopping rule), ``epsilon`` and ``gamma``, ``nodes`` (the sizes) and
``flows`` (flows per seed).

The paper's claim: the delay grows with N and Sarsa(lambda) stays lowest. The paper's
parameters run to N = 100, the project default further (to 250 by default).
"""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np

from .common import (RunConfig, bootstrap_mean_ci, new_figure, plot_band, save_figure, series,
                     summarise, summary_columns, write_csv)
from .learners import (ALGORITHMS, LABELS, STYLES, flow_cut, recover, routable_flows, score,
                       swarm)

NAME = "delay-nodes"
DESCRIPTION = "Fig. 3: delay of original and recovered paths against N, learners vs Dijkstra"

NODES = {"paper": (10, 20, 40, 60, 80, 100),
         "default": (10, 20, 40, 60, 80, 100, 150, 200, 250)}
NODES_QUICK = {"paper": (8, 12), "default": (8, 12)}
QUICK_FLOWS = 2
FLOWS_PER_SEED = {"paper": 20, "default": 20}
"""Flows per swarm: with ``--seeds 10``, 200 flows per N for both presets (``--flows``
overrides). The flow count is part of every task's arguments, so it names the task in the
journal."""
ATTACK_FRACTION = 0.1
"""Share of the swarm the attacker destroys (rounded up, so at least one UAV)."""
PHASES = ("original", "recovered")

KEYS = ["preset", "n_nodes", "algorithm", "phase"]
COLUMNS = ["preset", "n_nodes", "seed", "flow", "source", "destination", "attacked", "cut",
           "algorithm", "phase", "episodes", "repairs", "converged", "train_s", "found", "optimal",
           "gap", "delay_s", "optimal_delay_s", "hops", "optimal_hops"]
VALUES = ["delay_s", "optimal_delay_s", "gap", "optimal", "found", "episodes", "repairs",
          "converged",
          "train_s"]
TABLE_KEYS = ["preset", "algorithm", "phase"]
TABLE_STATS = ("mean", "std", "max", "n")
BY_N_STATS = ("mean", "ci_lo", "ci_hi", "n")
"""Per N: the mean, its 95 % percentile-bootstrap CI, and the count."""
PAIRED_KEYS = ["preset", "phase", "first", "second"]
PAIRED_COLUMNS = [*PAIRED_KEYS, "flows", "delay_diff_s_mean", "delay_diff_s_ci_lo",
                  "delay_diff_s_ci_hi", "gap_diff_mean", "gap_diff_ci_lo", "gap_diff_ci_hi",
                  "first_better", "second_better"]
PAIRED_BY_N_COLUMNS = ["preset", "n_nodes", *PAIRED_COLUMNS[1:]]


def attack_nodes(n_nodes: int) -> int:
    """How many UAVs the attacker destroys in a swarm of ``n_nodes``."""
    return max(1, math.ceil(ATTACK_FRACTION * n_nodes))


def one_scenario(preset: str, n_nodes: int, seed: int, reward: str,
                 variant: dict | None = None) -> list[dict]:
    """Rows (``COLUMNS``) of every learner, flow and phase for swarm ``(n_nodes, seed)``."""
    variant = variant or {}
    topo = swarm(n_nodes, seed, variant)
    flows = routable_flows(topo, variant.get("flows") or FLOWS_PER_SEED[preset],
                           attack_nodes(n_nodes),
                           np.random.default_rng(seed), attack=variant.get("attack", "nirm"))
    rows = []
    for flow, (s, d, attacked) in enumerate(flows):
        after = topo.with_attacked(attacked)
        ident = {"preset": preset, "n_nodes": n_nodes, "seed": seed, "flow": flow,
                 "source": topo.ids[s], "destination": topo.ids[d],
                 "attacked": " ".join(map(str, attacked)),
                 "cut": int(flow_cut(topo, s, d, attacked))}
        run_seed = 1000 * seed + flow
        for algorithm in ALGORITHMS:
            run = recover(topo, s, d, attacked, algorithm, preset, reward, run_seed,
                          episodes=variant.get("budget"), variant=variant)
            first, second = run.original.learned, run.final.learned
            for phase, graph, result in (("original", topo, first), ("recovered", after, second)):
                rows.append({**ident, "algorithm": algorithm, "phase": phase,
                             "episodes": result.episodes, "repairs": result.repairs,
                             "converged": int(result.converged),
                             "train_s": result.train_s,
                             **score(graph, s, d, result.path, result.delay_s)})
    return rows


def plot(summary: list[dict], presets: tuple[str, ...], path: Path) -> Path:
    """Columns are presets; rows: original delay, recovered delay (flows the attack cut), and
    % optimal against N. Bands: 95 % bootstrap CI of the mean."""
    fig, axes = new_figure(3, len(presets), width_in=5.5)
    for col, preset in enumerate(presets):
        for row, phase in enumerate(PHASES):
            ax = axes[row, col]
            for algorithm in ALGORITHMS:
                x, mean, lo, hi = series(summary, "n_nodes", "delay_s",
                                         lambda r: (r["preset"], r["algorithm"], r["phase"])
                                         == (preset, algorithm, phase))
                plot_band(ax, x, 1e6 * mean, 1e6 * lo, 1e6 * hi, LABELS[algorithm],
                          markersize=4, **STYLES[algorithm])
            x, mean, lo, hi = series(summary, "n_nodes", "optimal_delay_s",
                                     lambda r: (r["preset"], r["algorithm"], r["phase"])
                                     == (preset, ALGORITHMS[0], phase))
            plot_band(ax, x, 1e6 * mean, 1e6 * lo, 1e6 * hi, LABELS["dijkstra"],
                      **STYLES["dijkstra"])
            what = "flows the attack cut" if phase == "recovered" else "all flows"
            ax.set(title=f"{phase} path, {preset} parameters ({what})", xlabel="UAVs N",
                   ylabel="mean delay (µs), 95 % bootstrap CI")
            ax.set_ylim(bottom=0)
            ax.grid(alpha=0.3)
        ax = axes[2, col]
        for algorithm in ALGORITHMS:
            for phase, linestyle in zip(PHASES, ("--", "-")):
                x, mean, _, _ = series(summary, "n_nodes", "optimal",
                                       lambda r: (r["preset"], r["algorithm"], r["phase"])
                                       == (preset, algorithm, phase))
                ax.plot(x, 100 * mean, linestyle=linestyle, markersize=4,
                        label=f"{LABELS[algorithm]}, {phase}",
                        **{k: v for k, v in STYLES[algorithm].items() if k != "linestyle"})
        ax.set(title=f"Dijkstra-optimal paths, {preset} parameters", xlabel="UAVs N",
               ylabel="flows with the optimal path (%)", ylim=(-5, 105))
        ax.grid(alpha=0.3)
        ax.legend(fontsize="x-small", ncol=2)
        axes[0, col].legend(fontsize="small")
    return save_figure(fig, path)


def counted(rows: list[dict]) -> list[dict]:
    """The rows a summary counts: every original path, and recovered paths of cut flows."""
    return [r for r in rows if r["phase"] == "original" or r["cut"]]


def paired(rows: list[dict], by_n: bool = False) -> list[dict]:
    """Each pair of learners on the same flows (``PAIRED_COLUMNS``, with ``n_nodes`` after
    ``preset`` when ``by_n``): over the flows both found, the mean of first's delay minus
    second's (``delay_diff_s``, seconds) and of first's gap minus second's (``gap_diff``;
    negative: first closer to the optimum), each with its 95 % percentile-bootstrap CI, and
    the flows where each was strictly better. Pooled over N unless ``by_n``."""
    flows: dict[tuple, dict[str, tuple[float, float]]] = {}
    for r in counted(rows):
        flow = (r["preset"], r["phase"], r["n_nodes"], r["seed"], r["flow"])
        flows.setdefault(flow, {})[r["algorithm"]] = (r["delay_s"], r["gap"])
    presets = list(dict.fromkeys(r["preset"] for r in rows))
    groups = []
    for preset in presets:
        sizes = sorted({r["n_nodes"] for r in rows if r["preset"] == preset}) if by_n else [None]
        groups += [(preset, n, phase) for n in sizes for phase in PHASES]
    out = []
    for preset, n, phase in groups:
        mine = [f for (p, ph, size, *_), f in flows.items()
                if (p, ph) == (preset, phase) and (n is None or size == n)]
        for first, second in itertools.combinations(ALGORITHMS, 2):
            both = [(f[first], f[second]) for f in mine if first in f and second in f
                    and not (math.isnan(f[first][1]) or math.isnan(f[second][1]))]
            delay = np.array([a[0] - b[0] for a, b in both])
            gap = np.array([a[1] - b[1] for a, b in both])
            row = {"preset": preset, **({"n_nodes": n} if by_n else {}), "phase": phase,
                   "first": first, "second": second, "flows": int(gap.size)}
            for name, d in (("delay_diff_s", delay), ("gap_diff", gap)):
                lo, hi = bootstrap_mean_ci(d)
                row.update({f"{name}_mean": float(d.mean()) if d.size else math.nan,
                            f"{name}_ci_lo": lo, f"{name}_ci_hi": hi})
            row.update({"first_better": int((gap < -1e-9).sum()),
                        "second_better": int((gap > 1e-9).sum())})
            out.append(row)
    return out


def sizes_for(config: RunConfig) -> dict[str, tuple[int, ...]]:
    """N per preset: ``variant["nodes"]`` for every preset when given, else the defaults."""
    if config.variant.get("nodes"):
        return {p: tuple(config.variant["nodes"]) for p in config.presets}
    return NODES_QUICK if config.quick else NODES


def run(config: RunConfig) -> list[Path]:
    """Every preset x size x seed; raw rows, per-N, overall and paired summaries, one PNG."""
    sizes = sizes_for(config)
    variant = dict(config.variant)
    variant.pop("nodes", None)

    def of(preset: str) -> dict:
        """The preset's variant with its flow count, which names the task in the journal."""
        flows = variant.get("flows") or (QUICK_FLOWS if config.quick else FLOWS_PER_SEED[preset])
        return {**variant, "flows": flows}

    # Largest swarms first, so the slowest tasks do not trail at the end of a parallel run.
    tasks = sorted(((preset, n, seed, config.reward, of(preset)) for preset in config.presets
                    for n in sizes[preset] for seed in range(config.seeds)),
                   key=lambda t: -t[1])
    rows = [row for per_task in config.map(one_scenario, tasks, desc=NAME)
            for row in per_task]
    rows.sort(key=lambda r: (config.presets.index(r["preset"]), r["n_nodes"], r["seed"],
                             r["flow"], ALGORITHMS.index(r["algorithm"]),
                             PHASES.index(r["phase"])))
    by_n = summarise(counted(rows), KEYS, VALUES, BY_N_STATS)
    overall = summarise(counted(rows), TABLE_KEYS, VALUES, TABLE_STATS)
    return [write_csv(config.path(f"{NAME}.csv"), rows, COLUMNS),
            write_csv(config.path(f"{NAME}_by_n.csv"), by_n,
                      summary_columns(KEYS, VALUES, BY_N_STATS)),
            write_csv(config.path(f"{NAME}_summary.csv"), overall,
                      summary_columns(TABLE_KEYS, VALUES, TABLE_STATS)),
            write_csv(config.path(f"{NAME}_paired.csv"), paired(rows), PAIRED_COLUMNS),
            write_csv(config.path(f"{NAME}_paired_by_n.csv"), paired(rows, by_n=True),
                      PAIRED_BY_N_COLUMNS),
            plot(by_n, config.presets, config.path(f"{NAME}.png"))]
