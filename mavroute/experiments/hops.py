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

A flow whose stopping rule did not fire used the whole episode budget: its step count is cut
off (censored) by the budget, not a time to converge. Column ``censored`` marks it; the figure
draws the steps of converged flows (median, interquartile band) and, apart, hollow markers for
the median of the censored ones. Distances are means with a 95 % percentile-bootstrap CI.

The paper's claim: Sarsa(lambda) needs the fewest steps and the least distance.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .common import (RunConfig, new_figure, plot_band, random_flows, save_figure,
                     series, summarise, summary_columns, write_csv)
from .learners import ALGORITHMS, LABELS, STYLES, learn, score, swarm

NAME = "hops"
DESCRIPTION = "Fig. 4: steps to converge and path distance against optimal hop count"

N_NODES = 50
"""Large enough for optimal paths of 1 to 4 hops in the paper's 1 km square."""
FLOWS_PER_SEED = 8
QUICK = dict(n_nodes=12, flows_per_seed=3)

KEYS = ["preset", "optimal_hops", "algorithm"]
COLUMNS = ["preset", "n_nodes", "seed", "source", "destination", "algorithm", "optimal_hops",
           "hops", "episodes", "repairs", "converged", "censored", "train_steps", "steps_per_episode", "distance_m",
           "optimal_distance_m", "found", "optimal", "gap"]
VALUES = ["train_steps", "steps_per_episode", "episodes", "repairs", "converged", "censored",
          "distance_m", "optimal_distance_m", "found", "optimal", "gap"]
BY_HOPS_STATS = ("mean", "ci_lo", "ci_hi", "median", "q25", "q75", "n")
"""Per hop count: mean and its 95 % bootstrap CI, median and quartiles, count."""
STEPS_KEYS = ["preset", "optimal_hops", "algorithm", "censored"]
TABLE_KEYS = ["preset", "algorithm"]
TABLE_STATS = ("mean", "std", "max", "n")


def one_scenario(preset: str, n_nodes: int, flows_per_seed: int, seed: int,
                 reward: str, variant: dict | None = None) -> list[dict]:
    """Rows (``COLUMNS``) of every learner and flow of swarm ``(n_nodes, seed)``."""
    variant = variant or {}
    topo = swarm(n_nodes, seed, variant)
    # Distinct flows, in the order drawn.
    drawn = random_flows(topo.links, 4 * flows_per_seed, np.random.default_rng(seed))
    flows = list(dict.fromkeys(drawn))[:flows_per_seed]
    rows = []
    for k, (s, d) in enumerate(flows):
        for algorithm in ALGORITHMS:
            result = learn(topo, s, d, algorithm, preset, reward, 1000 * seed + k,
                           episodes=variant.get("budget"), variant=variant)
            sc = score(topo, s, d, result.path, result.delay_s)
            train_steps = int(np.sum(result.steps))
            rows.append({"preset": preset, "n_nodes": n_nodes, "seed": seed,
                         "source": topo.ids[s], "destination": topo.ids[d],
                         "algorithm": algorithm, "episodes": result.episodes,
                         "repairs": result.repairs,
                         "converged": int(result.converged),
                         "censored": int(not result.converged), "train_steps": train_steps,
                         "steps_per_episode": train_steps / max(1, result.episodes),
                         **{key: sc[key] for key in ("optimal_hops", "hops", "distance_m",
                                                     "optimal_distance_m", "found", "optimal",
                                                     "gap")}})
    return rows


def plot(summary: list[dict], steps: list[dict], presets: tuple[str, ...], path: Path) -> Path:
    """Columns are presets; rows: (a) steps to converge (log scale; converged flows: median and
    IQR band; flows cut off by the budget: hollow markers at their median), (b) path distance
    (mean, 95 % bootstrap CI)."""
    fig, axes = new_figure(2, len(presets), width_in=5.5)
    for col, preset in enumerate(presets):
        ax = axes[0, col]
        for algorithm in ALGORITHMS:
            x, median, q25, q75 = series(steps, "optimal_hops", "train_steps",
                                         lambda r: (r["preset"], r["algorithm"], r["censored"])
                                         == (preset, algorithm, 0),
                                         band=("median", "q25", "q75"))
            line = plot_band(ax, x, median, q25, q75, f"{LABELS[algorithm]}, converged",
                             markersize=4, **STYLES[algorithm])
            x, median, _, _ = series(steps, "optimal_hops", "train_steps",
                                     lambda r: (r["preset"], r["algorithm"], r["censored"])
                                     == (preset, algorithm, 1),
                                     band=("median", "q25", "q75"))
            if x.size:
                ax.plot(x, median, linestyle="none", marker=STYLES[algorithm]["marker"],
                        markerfacecolor="none", markersize=8, color=line.get_color(),
                        label=f"{LABELS[algorithm]}, cut off by the budget")
        ax.set_yscale("log")
        ax.set(title=f"Fig. 4(a), {preset} parameters", xlabel="hops of the optimal path",
               ylabel="steps to converge: median, IQR")
        ax = axes[1, col]
        for algorithm in ALGORITHMS:
            x, mean, lo, hi = series(summary, "optimal_hops", "distance_m",
                                     lambda r: (r["preset"], r["algorithm"])
                                     == (preset, algorithm))
            plot_band(ax, x, mean, lo, hi, LABELS[algorithm], markersize=4, **STYLES[algorithm])
        x, mean, _, _ = series(summary, "optimal_hops", "optimal_distance_m",
                               lambda r: (r["preset"], r["algorithm"]) == (preset, ALGORITHMS[0]))
        ax.plot(x, mean, label=LABELS["dijkstra"], **STYLES["dijkstra"])
        ax.set(title=f"Fig. 4(b), {preset} parameters", xlabel="hops of the optimal path",
               ylabel="path distance (m): mean, 95 % CI")
        ax.set_ylim(bottom=0)
        for ax in axes[:, col]:
            ax.xaxis.get_major_locator().set_params(integer=True)
            ax.grid(alpha=0.3)
            ax.legend(fontsize="x-small")
    return save_figure(fig, path)


def run(config: RunConfig) -> list[Path]:
    """Every preset x seed; raw rows, per-hop-count and overall summaries, one PNG."""
    size = QUICK if config.quick else dict(n_nodes=N_NODES, flows_per_seed=FLOWS_PER_SEED)
    tasks = [(preset, size["n_nodes"], size["flows_per_seed"], seed, config.reward,
              dict(config.variant)) for preset in config.presets for seed in range(config.seeds)]
    rows = [row for per_task in config.map(one_scenario, tasks, desc=NAME)
            for row in per_task]
    by_hops = sorted(summarise(rows, KEYS, VALUES, BY_HOPS_STATS),
                     key=lambda r: (r["preset"], r["optimal_hops"]))
    steps = sorted(summarise(rows, STEPS_KEYS, ["train_steps"], BY_HOPS_STATS),
                   key=lambda r: (r["preset"], r["optimal_hops"], r["censored"]))
    overall = summarise(rows, TABLE_KEYS, VALUES, TABLE_STATS)
    return [write_csv(config.path(f"{NAME}.csv"), rows, COLUMNS),
            write_csv(config.path(f"{NAME}_by_hops.csv"), by_hops,
                      summary_columns(KEYS, VALUES, BY_HOPS_STATS)),
            write_csv(config.path(f"{NAME}_steps.csv"), steps,
                      summary_columns(STEPS_KEYS, ["train_steps"], BY_HOPS_STATS)),
            write_csv(config.path(f"{NAME}_summary.csv"), overall,
                      summary_columns(TABLE_KEYS, VALUES, TABLE_STATS)),
            plot(by_hops, steps, config.presets, config.path(f"{NAME}.png"))]
