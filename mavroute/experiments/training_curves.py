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

Statistics: the curves show the median over runs with the interquartile range (columns
``return_median``, ``return_q25``, ``return_q75`` and the same for steps); after the attack
they count only the runs whose flow the attack cut (column ``cut`` of ``<name>_runs.csv``,
:func:`~mavroute.experiments.learners.flow_cut`), and so do the ``after`` rows of the
summary. ``steps_cut_off_share`` is the share of runs whose episode ended on the step bound
without reaching the destination: its step count is a cut-off, not a route length.
``--attack relays`` destroys the top NIRM relays of the flow's Dijkstra path, which cuts
every flow; ``--epsilon`` and ``--gamma`` override the preset (the paper's open readings).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import scenario
from ..text import plural
from ..rl.mdp import REWARD_SCALE
from .common import (RunConfig, new_figure, plot_band, save_figure, summarise,
                     summary_columns, write_csv)
from .learners import ALGORITHMS, LABELS, STYLES, flow_cut, recover, routable_flows, score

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

RUN_KEYS = ["seed", "flow", "source", "destination", "attacked", "cut", "preset", "algorithm",
            "phase"]
RUN_VALUES = ["late_return", "late_steps_mean", "late_steps_std", "found", "gap", "optimal",
              "hops", "optimal_hops", "delay_s", "optimal_delay_s"]
TABLE_KEYS = ["preset", "algorithm", "phase"]
TABLE_VALUES = ["late_return", "late_steps_mean", "late_steps_std", "gap", "optimal", "found"]
TABLE_STATS = ("mean", "std", "max", "n")
CURVE_KEYS = ["preset", "algorithm", "episode", "phase"]
CURVE_COLUMNS = [*CURVE_KEYS, "runs", "return_mean", "return_median", "return_q25",
                 "return_q75", "steps_mean", "steps_median", "steps_q25", "steps_q75",
                 "steps_cut_off_share", "optimal_return_mean"]


@dataclass(frozen=True)
class Curves:
    """Everything one Fig. 2 experiment measured.

    ``returns[(preset, algorithm)]`` and ``steps[...]`` are (runs, 2 * episodes) arrays, the
    before-phase first; ``optimal_returns[preset]`` is (runs, 2 * episodes) too: the return of
    the Dijkstra path of the swarm in that phase (NaN under the paper's reward, whose optimum
    is not the least-delay path). ``cut[preset]`` says, per run, whether the attack cut its
    flow; ``cut_off[(preset, algorithm)]`` whether each episode ended on the step bound.
    ``runs`` holds one row per run and phase (``RUN_KEYS`` + ``RUN_VALUES``).
    """

    episodes: dict[str, int]
    returns: dict[tuple[str, str], np.ndarray]
    steps: dict[tuple[str, str], np.ndarray]
    optimal_returns: dict[str, np.ndarray]
    runs: list[dict]
    cut: dict[str, np.ndarray]
    cut_off: dict[tuple[str, str], np.ndarray]
    attack: str = "nirm"


def late_window(values: np.ndarray) -> np.ndarray:
    """The last :data:`LATE_FRACTION` of one phase's per-episode values (at least one)."""
    k = max(1, int(round(LATE_FRACTION * len(values))))
    return np.asarray(values[-k:], dtype=float)


def one_seed(seed: int, n_nodes: int, flows_per_seed: int, presets: tuple[str, ...],
             episodes: dict[str, int], reward: str, variant: dict | None = None) -> list[dict]:
    """Both phases of every learner and preset for the flows of scenario ``seed``.

    Returns one dict per (flow, preset, algorithm): the run's identity, its per-episode
    ``returns`` and ``steps`` (both phases, concatenated), the Dijkstra ``optimal_delay_s``
    of each phase, and a :func:`~mavroute.experiments.learners.score` per phase.
    """
    variant = variant or {}
    topo = scenario.generate(n_nodes, seed).topology()
    flows = routable_flows(topo, flows_per_seed, ATTACK_NODES, np.random.default_rng(seed),
                           attack=variant.get("attack", "nirm"))
    out = []
    for flow, (s, d, attacked) in enumerate(flows):
        after = topo.with_attacked(attacked)
        cut = int(flow_cut(topo, s, d, attacked))
        run_seed = 1000 * seed + flow
        for preset in presets:
            for algorithm in ALGORITHMS:
                run = recover(topo, s, d, attacked, algorithm, preset, reward, run_seed,
                              episodes=episodes[preset], variant=variant)
                first, second = run.original.learned, run.final.learned
                out.append({
                    "seed": seed, "flow": flow, "source": topo.ids[s],
                    "destination": topo.ids[d],
                    "attacked": " ".join(map(str, attacked)), "cut": cut, "preset": preset,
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
    """Run every seed (on ``config``'s backend, journaled) and collect the curves."""
    size = QUICK if config.quick else dict(n_nodes=N_NODES, flows_per_seed=FLOWS_PER_SEED,
                                           episodes=EPISODES)
    episodes = {p: size["episodes"][p] for p in config.presets}
    tasks = [(seed, size["n_nodes"], size["flows_per_seed"], config.presets, episodes,
              config.reward, dict(config.variant)) for seed in range(config.seeds)]
    runs = [run for per_seed in config.map(one_seed, tasks, desc=config.name)
            for run in per_seed]
    if not runs:
        raise RuntimeError("no flow stayed routable after its attack; try more seeds")
    returns, steps, optimal, rows, cut, cut_off = {}, {}, {}, [], {}, {}
    for preset in config.presets:
        e = episodes[preset]
        for algorithm in ALGORITHMS:
            mine = [r for r in runs if (r["preset"], r["algorithm"]) == (preset, algorithm)]
            returns[preset, algorithm] = np.stack([r["returns"] for r in mine])
            steps[preset, algorithm] = np.stack([r["steps"] for r in mine])
            # The step bound is N (max_steps None in both presets): an episode that used all
            # of it was cut off (or reached the destination on its very last allowed hop).
            cut_off[preset, algorithm] = steps[preset, algorithm] >= size["n_nodes"]
            for r in mine:
                rows += run_rows(r, e)
        # The optimum depends on the flow and phase only, not on the learner.
        mine = [r for r in runs if (r["preset"], r["algorithm"]) == (preset, ALGORITHMS[0])]
        optimal[preset] = np.stack([optimal_return_curve(r, e, config.reward) for r in mine])
        cut[preset] = np.array([bool(r["cut"]) for r in mine])
    return Curves(episodes, returns, steps, optimal, rows, cut, cut_off,
                  config.variant.get("attack", "nirm"))


def counted_runs(curves: Curves, preset: str, phase: str) -> np.ndarray:
    """Mask of the runs a statistic of ``phase`` counts: all before, the cut ones after."""
    cut = curves.cut[preset]
    return np.ones_like(cut) if phase == "before" else cut


def optimal_return_curve(run: dict, episodes: int, reward: str) -> np.ndarray:
    """Per-episode return of the Dijkstra path in each phase (NaN under the paper's reward)."""
    if reward != "objective":
        return np.full(2 * episodes, np.nan)
    return np.concatenate([np.full(episodes, -REWARD_SCALE * run["score"][p]["optimal_delay_s"])
                           for p in PHASES])


def curve_rows(curves: Curves) -> list[dict]:
    """Per-episode mean, median and quartiles over the counted runs (``CURVE_COLUMNS``)."""
    rows = []
    for (preset, algorithm), returns in curves.returns.items():
        steps = curves.steps[preset, algorithm]
        cut_off = curves.cut_off[preset, algorithm]
        e = curves.episodes[preset]
        for k in range(returns.shape[1]):
            phase = PHASES[k // e]
            keep = counted_runs(curves, preset, phase)
            row = {"preset": preset, "algorithm": algorithm, "episode": k + 1,
                   "phase": phase, "runs": int(keep.sum())}
            for name, data in (("return", returns), ("steps", steps)):
                x = data[keep, k].astype(float)
                q25, median, q75 = np.quantile(x, (0.25, 0.5, 0.75)) if x.size else [np.nan] * 3
                row.update({f"{name}_mean": x.mean() if x.size else np.nan,
                            f"{name}_median": median, f"{name}_q25": q25, f"{name}_q75": q75})
            row["steps_cut_off_share"] = cut_off[keep, k].mean() if keep.any() else np.nan
            best = curves.optimal_returns[preset][keep, k]
            row["optimal_return_mean"] = best.mean() if best.size else np.nan
            rows.append(row)
    return rows


def write_tables(curves: Curves, config: RunConfig) -> list[Path]:
    """``<name>_curve.csv`` (per episode), ``<name>_runs.csv`` (per run and phase) and
    ``<name>_summary.csv`` (per preset, learner and phase)."""
    name = config.name
    counted = [r for r in curves.runs if r["phase"] == "before" or r["cut"]]
    table = summarise(counted, TABLE_KEYS, TABLE_VALUES, TABLE_STATS)
    return [write_csv(config.path(f"{name}_curve.csv"), curve_rows(curves), CURVE_COLUMNS),
            write_csv(config.path(f"{name}_runs.csv"), curves.runs, RUN_KEYS + RUN_VALUES),
            write_csv(config.path(f"{name}_summary.csv"), table,
                      summary_columns(TABLE_KEYS, TABLE_VALUES, TABLE_STATS))]


def plot(curves: Curves, quantity: str, ylabel: str, path: Path, title: str) -> Path:
    """One column per preset: the median ``quantity`` ("returns" or "steps") of each learner
    per episode with its interquartile band over runs, and the attack marked by a vertical
    line. After the attack only runs whose flow the attack cut are counted.

    For returns under the objective reward a second row shows each run's return divided by
    the Dijkstra path's return, i.e. the delay the episode's packet accumulated over the least
    possible delay (1 is optimal). For steps a second row shows the share of runs whose
    episode was cut off at the step bound (those step counts are not route lengths).
    """
    presets = list(curves.episodes)
    with_ratio = quantity == "returns" and not any(
        np.isnan(curves.optimal_returns[p]).all() for p in presets)
    second_row = with_ratio or quantity == "steps"
    fig, axes = new_figure(2 if second_row else 1, len(presets), width_in=6.0)
    for col, preset in enumerate(presets):
        e = curves.episodes[preset]
        x = np.arange(1, 2 * e + 1)
        masks = [counted_runs(curves, preset, PHASES[k // e]) for k in range(2 * e)]
        panels = [(axes[0, col], lambda data: data, ylabel)]
        if with_ratio:
            optimal = curves.optimal_returns[preset]
            panels.append((axes[1, col], lambda data: data / optimal,
                           "delay / optimal delay (1 = Dijkstra)"))
        for row, (ax, transform, label) in enumerate(panels):
            for algorithm in ALGORITHMS:
                data = transform(getattr(curves, quantity)[preset, algorithm])
                q = np.array([np.quantile(data[m, k], (0.25, 0.5, 0.75)) if m.any()
                              else [np.nan] * 3 for k, m in enumerate(masks)])
                style = {k: v for k, v in STYLES[algorithm].items() if k != "marker"}
                plot_band(ax, x, q[:, 1], q[:, 0], q[:, 2], LABELS[algorithm],
                          linewidth=1.0, **style)
            if with_ratio and row == 0:
                best = np.array([np.median(curves.optimal_returns[preset][m, k])
                                 for k, m in enumerate(masks)])
                ax.plot(x, best, label=f"{LABELS['dijkstra']}, median",
                        color="black", linestyle="--", linewidth=1.0)
            if row == 1:
                ax.axhline(1.0, color="black", linestyle="--", linewidth=1.0)
                ax.set_ylim(0.9, None)
            ax.axvline(e + 0.5, color="grey", linestyle=":")
            target = "NIRM" if curves.attack == "nirm" else "top NIRM relays"
            ax.text(e + 0.5, 0.02, f" attack: {ATTACK_NODES} UAVs ({target})",
                    transform=ax.get_xaxis_transform(), fontsize="small", color="grey")
            ax.set(xlabel="episode", ylabel=f"{label}: median, IQR band")
            ax.grid(alpha=0.3)
        if quantity == "steps":
            ax = axes[1, col]
            for algorithm in ALGORITHMS:
                cut_off = curves.cut_off[preset, algorithm]
                share = [cut_off[m, k].mean() if m.any() else np.nan
                         for k, m in enumerate(masks)]
                style = {k: v for k, v in STYLES[algorithm].items() if k != "marker"}
                ax.plot(x, 100 * np.asarray(share), label=LABELS[algorithm], linewidth=1.0,
                        **style)
            ax.axvline(e + 0.5, color="grey", linestyle=":")
            ax.set(xlabel="episode", ylabel="episodes cut off at the step bound (%)",
                   ylim=(-2, 102))
            ax.grid(alpha=0.3)
        before, after = int(masks[0].sum()), int(masks[-1].sum())
        axes[0, col].set_title(f"{title}, {preset} parameters ({plural(before, 'run')}; "
                               f"after: {after} the attack cut)")
        axes[0, col].legend(fontsize="small")
    return save_figure(fig, path)
