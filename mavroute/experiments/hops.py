"""Fig. 4: (a) average steps and (b) average distance against the hop count of the optimal path.

Per preset and scenario seed (N = ``N_NODES``), ``FLOWS_PER_SEED`` random flows of the intact
swarm are routed by each learner with its stopping rule (``learn_route(episodes=None)``, at
most the preset's episode budget). Flows are grouped by the hop count of their Dijkstra
(least-delay) path. The paper does not define its two measures; here they are:

- (a) **steps to converge**, ``train_steps``: the packet hops the learner spent in training,
  summed over every episode until its stopping rule fired (or the budget ran out; column
  ``converged`` says which), including the ``repairs`` episodes of the certified stopping
  rule, which start elsewhere. ``steps_per_episode`` is ``train_steps / episodes``.
- (b) **distance**, ``distance_m``: the geometric length in metres of the learned path, the sum
  of its hop distances d_ij. ``optimal_distance_m`` is that of the Dijkstra path (the
  least-delay path, which need not be the shortest in metres).

The paper's claim: Sarsa(lambda) needs the fewest steps and the least distance.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .. import scenario
from .common import (RunConfig, new_figure, parallel_map, plot_band, random_flows, save_figure,
                     series, summarise, summary_columns, write_csv)
from .learners import ALGORITHMS, LABELS, STYLES, learn, score

NAME = "hops"
DESCRIPTION = "Fig. 4: steps to converge and path distance against optimal hop count"

N_NODES = 50
"""Large enough for optimal paths of 1 to 4 hops in the paper's 1 km square."""
FLOWS_PER_SEED = 8
QUICK = dict(n_nodes=12, flows_per_seed=3)

KEYS = ["preset", "optimal_hops", "algorithm"]
COLUMNS = ["preset", "n_nodes", "seed", "source", "destination", "algorithm", "optimal_hops",
           "hops", "episodes", "repairs", "converged", "train_steps", "steps_per_episode", "distance_m",
           "optimal_distance_m", "found", "optimal", "gap"]
VALUES = ["train_steps", "steps_per_episode", "episodes", "repairs", "converged", "distance_m",
          "optimal_distance_m", "found", "optimal", "gap"]
TABLE_KEYS = ["preset", "algorithm"]
TABLE_STATS = ("mean", "std", "max", "n")


def one_scenario(preset: str, n_nodes: int, flows_per_seed: int, seed: int,
                 reward: str) -> list[dict]:
    """Rows (``COLUMNS``) of every learner and flow of ``scenario.generate(n_nodes, seed)``."""
    topo = scenario.generate(n_nodes, seed).topology()
    # Distinct flows, in the order drawn.
    drawn = random_flows(topo.links, 4 * flows_per_seed, np.random.default_rng(seed))
    flows = list(dict.fromkeys(drawn))[:flows_per_seed]
    rows = []
    for k, (s, d) in enumerate(flows):
        for algorithm in ALGORITHMS:
            result = learn(topo, s, d, algorithm, preset, reward, 1000 * seed + k)
            sc = score(topo, s, d, result.path, result.delay_s)
            train_steps = int(np.sum(result.steps))
            rows.append({"preset": preset, "n_nodes": n_nodes, "seed": seed,
                         "source": topo.ids[s], "destination": topo.ids[d],
                         "algorithm": algorithm, "episodes": result.episodes,
                         "repairs": result.repairs,
                         "converged": int(result.converged), "train_steps": train_steps,
                         "steps_per_episode": train_steps / max(1, result.episodes),
                         **{key: sc[key] for key in ("optimal_hops", "hops", "distance_m",
                                                     "optimal_distance_m", "found", "optimal",
                                                     "gap")}})
    return rows


def plot(summary: list[dict], presets: tuple[str, ...], path: Path) -> Path:
    """Columns are presets; rows: (a) steps to converge (log scale), (b) path distance."""
    fig, axes = new_figure(2, len(presets), width_in=5.5)
    for col, preset in enumerate(presets):
        for row, (value, ylabel) in enumerate((("train_steps", "steps to converge"),
                                               ("distance_m", "path distance (m)"))):
            ax = axes[row, col]
            for algorithm in ALGORITHMS:
                x, mean, std = series(summary, "optimal_hops", value,
                                      lambda r: (r["preset"], r["algorithm"])
                                      == (preset, algorithm))
                plot_band(ax, x, mean, std, LABELS[algorithm], markersize=4,
                          **STYLES[algorithm])
            if value == "distance_m":
                x, mean, _ = series(summary, "optimal_hops", "optimal_distance_m",
                                    lambda r: (r["preset"], r["algorithm"])
                                    == (preset, ALGORITHMS[0]))
                ax.plot(x, mean, label=LABELS["dijkstra"], **STYLES["dijkstra"])
            else:
                ax.set_yscale("log")
            ax.set(title=f"Fig. 4({'ab'[row]}), {preset} parameters",
                   xlabel="hops of the optimal path", ylabel=ylabel)
            ax.xaxis.get_major_locator().set_params(integer=True)
            ax.grid(alpha=0.3)
            ax.legend(fontsize="small")
    return save_figure(fig, path)


def run(config: RunConfig) -> list[Path]:
    """Every preset x seed; raw rows, per-hop-count and overall summaries, one PNG."""
    size = QUICK if config.quick else dict(n_nodes=N_NODES, flows_per_seed=FLOWS_PER_SEED)
    tasks = [(preset, size["n_nodes"], size["flows_per_seed"], seed, config.reward)
             for preset in config.presets for seed in range(config.seeds)]
    rows = [row for per_task in parallel_map(one_scenario, tasks, config.jobs, desc=NAME)
            for row in per_task]
    by_hops = sorted(summarise(rows, KEYS, VALUES),
                     key=lambda r: (r["preset"], r["optimal_hops"]))
    overall = summarise(rows, TABLE_KEYS, VALUES, TABLE_STATS)
    return [write_csv(config.path(f"{NAME}.csv"), rows, COLUMNS),
            write_csv(config.path(f"{NAME}_by_hops.csv"), by_hops,
                      summary_columns(KEYS, VALUES)),
            write_csv(config.path(f"{NAME}_summary.csv"), overall,
                      summary_columns(TABLE_KEYS, VALUES, TABLE_STATS)),
            plot(by_hops, config.presets, config.path(f"{NAME}.png"))]
