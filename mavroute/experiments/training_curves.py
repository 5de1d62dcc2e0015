"""Fig. 2: learning curves before and after an attack, shared by ``reward-episodes`` (Fig. 2(a))
and ``steps-episodes`` (Fig. 2(b)).

Setup, per scenario seed (N = 20 UAVs, the paper's size):

1. draw ``FLOWS_PER_SEED`` random flows that stay routable after their attack;
2. train each learner for ``EPISODES[preset]`` episodes on the intact swarm (Q starts from the
   preset's initial value);
3. destroy the ``ATTACK_NODES`` top UAVs by NIRM (static ranking, never the flow's endpoints);
4. keep training for as many episodes on the attacked swarm, warm-started from the Q-table of
   step 2 (as the service does).

Every episode's return (the sum of rewards (13)) and step count are kept. The learners train a
fixed number of episodes (no stopping rule), so every run has curves of the same length.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import scenario
from ..text import plural
from ..rl.mdp import REWARD_SCALE
from .common import (RunConfig, new_figure, parallel_map, plot_band, save_figure, summarise,
                     summary_columns, write_csv)
from .learners import ALGORITHMS, LABELS, STYLES, recover, routable_flows, score

N_NODES = 20
ATTACK_NODES = 3
FLOWS_PER_SEED = 5
EPISODES = {"paper": 2000, "default": 100}
"""Episodes per phase (before, then after the attack). The paper's alpha = 0.01 needs on the
order of 10^3 episodes at N = 20; the project default converges within tens."""
QUICK = dict(n_nodes=10, flows_per_seed=1, episodes={"paper": 40, "default": 10})
LATE_FRACTION = 0.2
"""The "late episodes" of a phase: its last 20 %, where the learner should have converged."""
PHASES = ("before", "after")

RUN_KEYS = ["seed", "flow", "source", "destination", "attacked", "preset", "algorithm",
            "phase"]
RUN_VALUES = ["late_return", "late_steps_mean", "late_steps_std", "found", "gap", "optimal",
              "hops", "optimal_hops", "delay_s", "optimal_delay_s"]
TABLE_KEYS = ["preset", "algorithm", "phase"]
TABLE_VALUES = ["late_return", "late_steps_mean", "late_steps_std", "gap", "optimal", "found"]
TABLE_STATS = ("mean", "std", "max", "n")
CURVE_KEYS = ["preset", "algorithm", "episode", "phase"]
CURVE_COLUMNS = [*CURVE_KEYS, "runs", "return_mean", "return_std", "steps_mean", "steps_std",
                 "optimal_return_mean"]


@dataclass(frozen=True)
class Curves:
    """Everything one Fig. 2 experiment measured.

    ``returns[(preset, algorithm)]`` and ``steps[...]`` are (runs, 2 * episodes) arrays, the
    before-phase first; ``optimal_returns[preset]`` is (runs, 2 * episodes) too: the return of
    the Dijkstra path of the swarm in that phase (NaN under the paper's reward, whose optimum
    is not the least-delay path). ``runs`` holds one row per run and phase (``RUN_KEYS`` +
    ``RUN_VALUES``).
    """

    episodes: dict[str, int]
    returns: dict[tuple[str, str], np.ndarray]
    steps: dict[tuple[str, str], np.ndarray]
    optimal_returns: dict[str, np.ndarray]
    runs: list[dict]


def late_window(values: np.ndarray) -> np.ndarray:
    """The last :data:`LATE_FRACTION` of one phase's per-episode values (at least one)."""
    k = max(1, int(round(LATE_FRACTION * len(values))))
    return np.asarray(values[-k:], dtype=float)


def one_seed(seed: int, n_nodes: int, flows_per_seed: int, presets: tuple[str, ...],
             episodes: dict[str, int], reward: str) -> list[dict]:
    """Both phases of every learner and preset for the flows of scenario ``seed``.

    Returns one dict per (flow, preset, algorithm): the run's identity, its per-episode
    ``returns`` and ``steps`` (both phases, concatenated), the Dijkstra ``optimal_delay_s``
    of each phase, and a :func:`~mavroute.experiments.learners.score` per phase.
    """
    topo = scenario.generate(n_nodes, seed).topology()
    flows = routable_flows(topo, flows_per_seed, ATTACK_NODES, np.random.default_rng(seed))
    out = []
    for flow, (s, d, attacked) in enumerate(flows):
        after = topo.with_attacked(attacked)
        run_seed = 1000 * seed + flow
        for preset in presets:
            for algorithm in ALGORITHMS:
                run = recover(topo, s, d, attacked, algorithm, preset, reward, run_seed,
                              episodes=episodes[preset])
                first, second = run.original.learned, run.final.learned
                out.append({
                    "seed": seed, "flow": flow, "source": topo.ids[s],
                    "destination": topo.ids[d],
                    "attacked": " ".join(map(str, attacked)), "preset": preset,
                    "algorithm": algorithm,
                    "returns": np.array(first.rewards + second.rewards),
                    "steps": np.array(first.steps + second.steps),
                    "score": {"before": score(topo, s, d, first.path, first.delay_s),
                              "after": score(after, s, d, second.path, second.delay_s)},
                })
    return out


def run_rows(run: dict, episodes: int) -> list[dict]:
    """The two per-phase rows (``RUN_KEYS`` + ``RUN_VALUES``) of one run."""
    rows = []
    for k, phase in enumerate(PHASES):
        window = slice(k * episodes, (k + 1) * episodes)
        returns, steps = late_window(run["returns"][window]), late_window(run["steps"][window])
        sc = run["score"][phase]
        rows.append({**{key: run[key] for key in RUN_KEYS if key != "phase"}, "phase": phase,
                     "late_return": float(returns.mean()),
                     "late_steps_mean": float(steps.mean()),
                     "late_steps_std": float(steps.std()),
                     **{key: sc[key] for key in RUN_VALUES if key in sc}})
    return rows


def measure(config: RunConfig) -> Curves:
    """Run every seed (in parallel when ``config.jobs`` > 1) and collect the curves."""
    size = QUICK if config.quick else dict(n_nodes=N_NODES, flows_per_seed=FLOWS_PER_SEED,
                                           episodes=EPISODES)
    episodes = {p: size["episodes"][p] for p in config.presets}
    tasks = [(seed, size["n_nodes"], size["flows_per_seed"], config.presets, episodes,
              config.reward) for seed in range(config.seeds)]
    runs = [run for per_seed in parallel_map(one_seed, tasks, config.jobs, desc=config.name)
            for run in per_seed]
    if not runs:
        raise RuntimeError("no flow stayed routable after its attack; try more seeds")
    returns, steps, optimal, rows = {}, {}, {}, []
    for preset in config.presets:
        e = episodes[preset]
        for algorithm in ALGORITHMS:
            mine = [r for r in runs if (r["preset"], r["algorithm"]) == (preset, algorithm)]
            returns[preset, algorithm] = np.stack([r["returns"] for r in mine])
            steps[preset, algorithm] = np.stack([r["steps"] for r in mine])
            for r in mine:
                rows += run_rows(r, e)
        # The optimum depends on the flow and phase only, not on the learner.
        mine = [r for r in runs if (r["preset"], r["algorithm"]) == (preset, ALGORITHMS[0])]
        optimal[preset] = np.stack([optimal_return_curve(r, e, config.reward) for r in mine])
    return Curves(episodes, returns, steps, optimal, rows)


def optimal_return_curve(run: dict, episodes: int, reward: str) -> np.ndarray:
    """Per-episode return of the Dijkstra path in each phase (NaN under the paper's reward)."""
    if reward != "objective":
        return np.full(2 * episodes, np.nan)
    return np.concatenate([np.full(episodes, -REWARD_SCALE * run["score"][p]["optimal_delay_s"])
                           for p in PHASES])


def curve_rows(curves: Curves) -> list[dict]:
    """Per-episode mean and std over runs (``CURVE_COLUMNS``)."""
    rows = []
    for (preset, algorithm), returns in curves.returns.items():
        steps = curves.steps[preset, algorithm]
        optimal = curves.optimal_returns[preset].mean(axis=0)
        e = curves.episodes[preset]
        for k in range(returns.shape[1]):
            rows.append({"preset": preset, "algorithm": algorithm, "episode": k + 1,
                         "phase": PHASES[k // e], "runs": returns.shape[0],
                         "return_mean": returns[:, k].mean(), "return_std": returns[:, k].std(),
                         "steps_mean": steps[:, k].mean(), "steps_std": steps[:, k].std(),
                         "optimal_return_mean": optimal[k]})
    return rows


def write_tables(curves: Curves, config: RunConfig) -> list[Path]:
    """``<name>_curve.csv`` (per episode), ``<name>_runs.csv`` (per run and phase) and
    ``<name>_summary.csv`` (per preset, learner and phase)."""
    name = config.name
    table = summarise(curves.runs, TABLE_KEYS, TABLE_VALUES, TABLE_STATS)
    return [write_csv(config.path(f"{name}_curve.csv"), curve_rows(curves), CURVE_COLUMNS),
            write_csv(config.path(f"{name}_runs.csv"), curves.runs, RUN_KEYS + RUN_VALUES),
            write_csv(config.path(f"{name}_summary.csv"), table,
                      summary_columns(TABLE_KEYS, TABLE_VALUES, TABLE_STATS))]


def plot(curves: Curves, quantity: str, ylabel: str, path: Path, title: str) -> Path:
    """One column per preset: the mean ``quantity`` ("returns" or "steps") of each learner per
    episode, a mean +/- std band over runs, and the attack marked by a vertical line.

    For returns under the objective reward a second row shows each run's return divided by
    the Dijkstra path's return, i.e. the delay the episode's packet accumulated over the least
    possible delay (1 is optimal). It removes the spread between flows of different length that
    dominates the band of the raw return.
    """
    presets = list(curves.episodes)
    with_ratio = quantity == "returns" and not any(
        np.isnan(curves.optimal_returns[p]).all() for p in presets)
    fig, axes = new_figure(2 if with_ratio else 1, len(presets), width_in=6.0)
    for col, preset in enumerate(presets):
        e = curves.episodes[preset]
        x = np.arange(1, 2 * e + 1)
        panels = [(axes[0, col], lambda data: data, ylabel)]
        if with_ratio:
            optimal = curves.optimal_returns[preset]
            panels.append((axes[1, col], lambda data: data / optimal,
                           "delay / optimal delay (1 = Dijkstra)"))
        for row, (ax, transform, label) in enumerate(panels):
            for algorithm in ALGORITHMS:
                data = transform(getattr(curves, quantity)[preset, algorithm])
                style = {k: v for k, v in STYLES[algorithm].items() if k != "marker"}
                plot_band(ax, x, data.mean(axis=0), data.std(axis=0), LABELS[algorithm],
                          linewidth=1.0, **style)
            if with_ratio and row == 0:
                ax.plot(x, curves.optimal_returns[preset].mean(axis=0),
                        label=LABELS["dijkstra"], color="black", linestyle="--", linewidth=1.0)
            if row == 1:
                ax.axhline(1.0, color="black", linestyle="--", linewidth=1.0)
                ax.set_ylim(0.9, None)
            ax.axvline(e + 0.5, color="grey", linestyle=":")
            ax.text(e + 0.5, 0.02, f" attack: {ATTACK_NODES} UAVs (NIRM)",
                    transform=ax.get_xaxis_transform(), fontsize="small", color="grey")
            ax.set(xlabel="episode", ylabel=label)
            ax.grid(alpha=0.3)
        runs = data.shape[0]
        axes[0, col].set_title(f"{title}, {preset} parameters ({plural(runs, 'run')})")
        axes[0, col].legend(fontsize="small")
    return save_figure(fig, path)
