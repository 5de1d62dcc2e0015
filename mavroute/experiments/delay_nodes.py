"""Fig. 3: end-to-end delay of the original and the recovered path against the swarm size N.

Per preset, size N and scenario seed, ``FLOWS_PER_SEED`` random flows are routed by each
learner with its stopping rule (``learn_route(episodes=None)``, at most the preset's episode
budget). Then the ``ceil(ATTACK_FRACTION * N)`` top UAVs by NIRM are destroyed (static ranking,
never the flow's endpoints) and the learner recovers, warm-started from its Q-table. Flows the
attack disconnects are not drawn (nothing to recover). Each learned path is scored against the
Dijkstra optimum of the same swarm (:func:`~mavroute.experiments.learners.score`).

The paper's claim: the delay grows with N and Sarsa(lambda) stays lowest. The paper's
parameters run to N = 100, the project default further (to 250; MAVLink sysids stop at 254).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .. import scenario
from .common import (RunConfig, new_figure, parallel_map, plot_band, save_figure, series,
                     summarise, summary_columns, write_csv)
from .learners import ALGORITHMS, LABELS, STYLES, recover, routable_flows, score

NAME = "delay-nodes"
DESCRIPTION = "Fig. 3: delay of original and recovered paths against N, learners vs Dijkstra"

NODES = {"paper": (10, 20, 40, 60, 80, 100),
         "default": (10, 20, 40, 60, 80, 100, 150, 200, 250)}
NODES_QUICK = {"paper": (8, 12), "default": (8, 12)}
FLOWS_PER_SEED = 2
ATTACK_FRACTION = 0.1
"""Share of the swarm the attacker destroys (rounded up, so at least one UAV)."""
PHASES = ("original", "recovered")

KEYS = ["preset", "n_nodes", "algorithm", "phase"]
COLUMNS = ["preset", "n_nodes", "seed", "flow", "source", "destination", "attacked",
           "algorithm", "phase", "episodes", "repairs", "converged", "train_s", "found", "optimal",
           "gap", "delay_s", "optimal_delay_s", "hops", "optimal_hops"]
VALUES = ["delay_s", "optimal_delay_s", "gap", "optimal", "found", "episodes", "repairs",
          "converged",
          "train_s"]
TABLE_KEYS = ["preset", "algorithm", "phase"]
TABLE_STATS = ("mean", "std", "max", "n")


def attack_nodes(n_nodes: int) -> int:
    """How many UAVs the attacker destroys in a swarm of ``n_nodes``."""
    return max(1, math.ceil(ATTACK_FRACTION * n_nodes))


def one_scenario(preset: str, n_nodes: int, seed: int, reward: str) -> list[dict]:
    """Rows (``COLUMNS``) of every learner, flow and phase for ``scenario.generate(n, seed)``."""
    topo = scenario.generate(n_nodes, seed).topology()
    flows = routable_flows(topo, FLOWS_PER_SEED, attack_nodes(n_nodes),
                           np.random.default_rng(seed))
    rows = []
    for flow, (s, d, attacked) in enumerate(flows):
        after = topo.with_attacked(attacked)
        ident = {"preset": preset, "n_nodes": n_nodes, "seed": seed, "flow": flow,
                 "source": topo.ids[s], "destination": topo.ids[d],
                 "attacked": " ".join(map(str, attacked))}
        run_seed = 1000 * seed + flow
        for algorithm in ALGORITHMS:
            run = recover(topo, s, d, attacked, algorithm, preset, reward, run_seed)
            first, second = run.original.learned, run.final.learned
            for phase, swarm, result in (("original", topo, first), ("recovered", after, second)):
                rows.append({**ident, "algorithm": algorithm, "phase": phase,
                             "episodes": result.episodes, "repairs": result.repairs,
                             "converged": int(result.converged),
                             "train_s": result.train_s,
                             **score(swarm, s, d, result.path, result.delay_s)})
    return rows


def plot(summary: list[dict], presets: tuple[str, ...], path: Path) -> Path:
    """Columns are presets; rows: original delay, recovered delay, and % optimal against N."""
    fig, axes = new_figure(3, len(presets), width_in=5.5)
    for col, preset in enumerate(presets):
        for row, phase in enumerate(PHASES):
            ax = axes[row, col]
            for algorithm in ALGORITHMS:
                x, mean, std = series(summary, "n_nodes", "delay_s",
                                      lambda r: (r["preset"], r["algorithm"], r["phase"])
                                      == (preset, algorithm, phase))
                plot_band(ax, x, 1e6 * mean, 1e6 * std, LABELS[algorithm], markersize=4,
                          **STYLES[algorithm])
            x, mean, _ = series(summary, "n_nodes", "optimal_delay_s",
                                lambda r: (r["preset"], r["algorithm"], r["phase"])
                                == (preset, ALGORITHMS[0], phase))
            ax.plot(x, 1e6 * mean, label=LABELS["dijkstra"], **STYLES["dijkstra"])
            ax.set(title=f"{phase} path, {preset} parameters", xlabel="UAVs N",
                   ylabel="end-to-end delay (µs), found paths")
            ax.grid(alpha=0.3)
        ax = axes[2, col]
        for algorithm in ALGORITHMS:
            for phase, linestyle in zip(PHASES, ("--", "-")):
                x, mean, _ = series(summary, "n_nodes", "optimal",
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


def run(config: RunConfig) -> list[Path]:
    """Every preset x size x seed; raw rows, per-N and overall summaries, one PNG."""
    sizes = NODES_QUICK if config.quick else NODES
    # Largest swarms first, so the slowest tasks do not trail at the end of a parallel run.
    tasks = sorted(((preset, n, seed, config.reward) for preset in config.presets
                    for n in sizes[preset] for seed in range(config.seeds)),
                   key=lambda t: -t[1])
    rows = [row for per_task in parallel_map(one_scenario, tasks, config.jobs, desc=NAME)
            for row in per_task]
    rows.sort(key=lambda r: (config.presets.index(r["preset"]), r["n_nodes"], r["seed"],
                             r["flow"], ALGORITHMS.index(r["algorithm"]),
                             PHASES.index(r["phase"])))
    by_n = summarise(rows, KEYS, VALUES)
    overall = summarise(rows, TABLE_KEYS, VALUES, TABLE_STATS)
    return [write_csv(config.path(f"{NAME}.csv"), rows, COLUMNS),
            write_csv(config.path(f"{NAME}_by_n.csv"), by_n, summary_columns(KEYS, VALUES)),
            write_csv(config.path(f"{NAME}_summary.csv"), overall,
                      summary_columns(TABLE_KEYS, VALUES, TABLE_STATS)),
            plot(by_n, config.presets, config.path(f"{NAME}.png"))]
