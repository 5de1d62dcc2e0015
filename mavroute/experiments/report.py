"""Markdown tables of the experiments' summary CSVs, for docs/RESULTS-experiments.md.

Every number in that document comes from here, read from the files an experiment wrote:

    python -m mavroute.experiments.report out/        # out/<name>/ as written by default
    python -m mavroute.experiments.report out/ --write docs/RESULTS-experiments.md

The first prints every table; the second replaces, in the document, the text between each
pair of markers ``<!-- report:ID -->`` and ``<!-- /report:ID -->`` by the table of section ID
(:data:`SECTIONS`), and copies the PNGs to ``docs/figures/`` beside it. ``--only ID,ID,...``
renders only those sections (after rerunning only their experiments); the other tables of the
document are left as they are. Variants run by
``make figures`` live under ``out/variants/<variant>/<experiment>/``. A missing experiment is
reported with a note, so a partial run still reports.
"""

from __future__ import annotations

import csv
import re
import shutil
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from .common import bootstrap_mean_ci
from .learners import ALGORITHMS, LABELS


def read(path: Path) -> list[dict]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def table(header: Sequence[str], rows: Sequence[Sequence]) -> str:
    """A markdown table."""
    lines = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def pct(x: str) -> str:
    return "n/a" if x in ("", "nan") else f"{100 * float(x):.0f} %"


def num(x: str, digits: int = 3) -> str:
    return "n/a" if x in ("", "nan") else f"{float(x):.{digits}g}"


def gap_pct(x: str) -> str:
    """An optimality gap as a percentage of the optimal delay."""
    return "n/a" if x in ("", "nan") else f"{100 * float(x):.2f} %"


def fig2(out: Path) -> str:
    rows = read(out / "reward-episodes" / "reward-episodes_summary.csv")
    body = [(r["preset"], LABELS[r["algorithm"]], r["phase"], num(r["late_return_mean"]),
             num(r["late_steps_mean_mean"]), num(r["late_steps_std_mean"]),
             gap_pct(r["gap_mean"]), gap_pct(r["gap_max"]), pct(r["optimal_mean"]),
             pct(r["found_mean"]), r["late_return_n"]) for r in rows]
    return table(["preset", "learner", "phase", "late return", "late steps",
                  "late steps std", "mean gap", "max gap", "optimal", "found", "runs"], body)


def phase_speed(curve: list[dict]) -> tuple[float, int] | None:
    """(phase return / optimal, settling episode) of one learner's curve rows in one phase,
    as :func:`fig2_phase` defines them; None under the paper reward (no Dijkstra optimum)."""
    ret = np.array([float(r["return_mean"]) for r in curve])
    best = np.array([float(r["optimal_return_mean"]) for r in curve])
    if np.isnan(best).any():
        return None
    window = max(1, len(curve) // 40)
    smooth = np.convolve(ret, np.ones(window) / window)[:len(ret)]
    smooth[:window - 1] = ret[:window - 1]                # until the window fills
    outside = np.flatnonzero(smooth < 1.05 * best)      # returns are negative
    settle = 1 if outside.size == 0 else int(outside[-1]) + 2
    return float(ret.sum() / best.sum()), settle


def settle_text(settle: int, episodes: int) -> str:
    return str(settle) if settle <= episodes else f"> {episodes}"


def fig2_phase(out: Path) -> str:
    """How fast each learner gets there: the return summed over a whole phase, divided by the
    Dijkstra path's (1 = optimal from the first episode; objective reward only), and the first
    episode of the phase from which the mean return, smoothed by a trailing mean over 1/40 of
    the phase (50 episodes of 2000), stays within 5 % of the optimum's."""
    rows = read(out / "reward-episodes" / "reward-episodes_curve.csv")
    keys = list(dict.fromkeys((r["preset"], r["algorithm"], r["phase"]) for r in rows))
    body = []
    for preset, algorithm, phase in keys:
        mine = [r for r in rows if (r["preset"], r["algorithm"], r["phase"])
                == (preset, algorithm, phase)]
        speed = phase_speed(mine)
        if speed is None:
            return "(needs the objective reward: the paper reward's optimum is not Dijkstra's)"
        ratio, settle = speed
        body.append((preset, LABELS[algorithm], phase, f"{ratio:.3f}",
                     settle_text(settle, len(mine)), len(mine)))
    return table(["preset", "learner", "phase", "phase return / optimal",
                  "settles within 5 % at episode", "episodes in phase"], body)


def fig2_paired(out: Path) -> str:
    """Learners paired on the same runs (Fig. 2 setup): per preset and phase, the mean of the
    per-run difference of the late return (positive: the first learner's packets accumulated
    less delay) and of the final gap in points, each with its 95 % bootstrap CI. The after
    phase counts only the runs the attack cut."""
    import itertools

    rows = [r for r in read(out / "reward-episodes" / "reward-episodes_runs.csv")
            if r["phase"] == "before" or r["cut"] == "1"]
    by_run: dict[tuple, dict[str, dict]] = {}
    for r in rows:
        by_run.setdefault((r["preset"], r["phase"], r["seed"], r["flow"]), {})[
            r["algorithm"]] = r
    keys = list(dict.fromkeys((r["preset"], r["phase"]) for r in rows))
    body = []
    for preset, phase in keys:
        runs = [v for k, v in by_run.items() if k[:2] == (preset, phase)]
        for first, second in itertools.combinations(ALGORITHMS, 2):
            cells = []
            for value, scale, fmt in (("late_return", 1.0, "+.4f"), ("gap", 100.0, "+.2f")):
                d = np.array([scale * (float(v[first][value]) - float(v[second][value]))
                              for v in runs if v[first][value] not in ("", "nan")
                              and v[second][value] not in ("", "nan")])
                lo, hi = bootstrap_mean_ci(d)
                cells.append(f"{d.mean():{fmt}} [{lo:{fmt}}, {hi:{fmt}}]" if d.size else "n/a")
            body.append((preset, phase, f"{LABELS[first]} - {LABELS[second]}", *cells,
                         len(runs)))
    return table(["preset", "phase", "pair", "late return difference [95 % CI]",
                  "gap difference, points [95 % CI]", "runs"], body)


def fig3_overall(out: Path) -> str:
    rows = read(out / "delay-nodes" / "delay-nodes_summary.csv")
    body = [(r["preset"], LABELS[r["algorithm"]], r["phase"], gap_pct(r["gap_mean"]),
             gap_pct(r["gap_max"]), pct(r["optimal_mean"]), pct(r["found_mean"]),
             num(r["episodes_mean"]), num(r["repairs_mean"]), pct(r["converged_mean"]),
             r["optimal_n"]) for r in rows]
    return table(["preset", "learner", "phase", "mean gap", "max gap", "optimal", "found",
                  "episodes", "of which repairs", "stopping rule fired", "flows"], body)


def fig3_by_n(out: Path, preset: str, phase: str) -> str:
    """Mean delay by N with its 95 % bootstrap CI; recovered rows count only cut flows."""
    everything = read(out / "delay-nodes" / "delay-nodes_by_n.csv")
    sizes = sorted({int(r["n_nodes"]) for r in everything if r["preset"] == preset})
    rows = [r for r in everything if (r["preset"], r["phase"]) == (preset, phase)]

    def cell(n: int, a: str) -> dict | None:
        return next((r for r in rows if int(r["n_nodes"]) == n and r["algorithm"] == a), None)

    def us(r: dict, value: str) -> str:
        mean = r[f"{value}_mean"]
        if mean in ("", "nan"):
            return "n/a"
        lo, hi = (1e6 * float(r[f"{value}_{b}"]) for b in ("ci_lo", "ci_hi"))
        return f"{1e6 * float(mean):.4g} [{lo:.4g}, {hi:.4g}]"

    body = []
    for n in sizes:
        first = cell(n, ALGORITHMS[0])
        if first is None:
            body.append([n, 0, "no flow cut", *("n/a" for _ in ALGORITHMS)])
            continue
        line = [n, first["optimal_delay_s_n"], us(first, "optimal_delay_s")]
        for a in ALGORITHMS:
            r = cell(n, a)
            line.append(f"{us(r, 'delay_s')} ({pct(r['optimal_mean'])})" if r else "n/a")
        body.append(line)
    return table(["N", "flows", "Dijkstra µs [95 % CI]",
                  *(f"{LABELS[a]} µs [95 % CI] (optimal)" for a in ALGORITHMS)], body)


def fig3_budget(out: Path, preset: str) -> str:
    """Per N and learner, original paths: the share of flows whose stopping rule never fired,
    so the episode budget cut their training off (a censored time to converge, and a path
    taken as it stood), and the mean episodes used."""
    rows = [r for r in read(out / "delay-nodes" / "delay-nodes_by_n.csv")
            if (r["preset"], r["phase"]) == (preset, "original")]
    body = []
    for n in sorted({int(r["n_nodes"]) for r in rows}):
        line = [n]
        for a in ALGORITHMS:
            r = next(r for r in rows if int(r["n_nodes"]) == n and r["algorithm"] == a)
            line.append(f"{pct(str(1 - float(r['converged_mean'])))} ({num(r['episodes_mean'])})")
        line.append(next(r for r in rows if int(r["n_nodes"]) == n)["converged_n"])
        body.append(line)
    return table(["N", *(f"{LABELS[a]}: cut off by the budget (mean episodes)"
                         for a in ALGORITHMS), "flows"], body)


def fig3_cut(out: Path) -> str:
    """How many flows each attack cut, per preset and N."""
    rows = [r for r in read(out / "delay-nodes" / "delay-nodes.csv")
            if r["phase"] == "original" and r["algorithm"] == ALGORITHMS[0]]
    keys = sorted({(r["preset"], int(r["n_nodes"])) for r in rows})
    body = []
    for preset, n in keys:
        mine = [r for r in rows if (r["preset"], int(r["n_nodes"])) == (preset, n)]
        body.append((preset, n, len(mine), sum(int(r["cut"]) for r in mine)))
    return table(["preset", "N", "flows", "flows the attack cut"], body)


def ci_cell(r: dict, name: str, scale: float, fmt: str) -> str:
    """``mean [lo, hi]`` of columns ``<name>_mean``, ``_ci_lo``, ``_ci_hi`` times ``scale``."""
    if r[f"{name}_mean"] in ("", "nan"):
        return "n/a"
    mean, lo, hi = (scale * float(r[f"{name}_{b}"]) for b in ("mean", "ci_lo", "ci_hi"))
    return f"{mean:{fmt}} [{lo:{fmt}}, {hi:{fmt}}]"


def fig3_paired(out: Path) -> str:
    """Learners on the same flows, pooled over N: mean paired delay difference (µs) and gap
    difference (percentage points), each with its 95 % bootstrap CI."""
    rows = read(out / "delay-nodes" / "delay-nodes_paired.csv")
    body = [(r["preset"], r["phase"], f"{LABELS[r['first']]} - {LABELS[r['second']]}",
             ci_cell(r, "delay_diff_s", 1e6, "+.1f"), ci_cell(r, "gap_diff", 100.0, "+.2f"),
             r["first_better"], r["second_better"], r["flows"]) for r in rows]
    return table(["preset", "phase", "pair", "delay difference, µs [95 % CI]",
                  "gap difference, points [95 % CI]", "first better", "second better",
                  "flows"], body)


def fig3_paired_by_n(out: Path, preset: str, phase: str) -> str:
    """Learners on the same flows, per N: mean paired delay difference (µs) with its 95 %
    bootstrap CI and the flows where each was strictly better, one column per pair."""
    rows = [r for r in read(out / "delay-nodes" / "delay-nodes_paired_by_n.csv")
            if (r["preset"], r["phase"]) == (preset, phase)]
    pairs = list(dict.fromkeys((r["first"], r["second"]) for r in rows))
    body = []
    for n in sorted({int(r["n_nodes"]) for r in rows}):
        mine = {(r["first"], r["second"]): r for r in rows if int(r["n_nodes"]) == n}
        line = [n, mine[pairs[0]]["flows"]]
        for pair in pairs:
            r = mine[pair]
            line.append(f"{ci_cell(r, 'delay_diff_s', 1e6, '+.1f')} "
                        f"({r['first_better']}/{r['second_better']})")
        body.append(line)
    return table(["N", "flows", *(f"{LABELS[a]} - {LABELS[b]} µs [95 % CI] (better/worse)"
                                  for a, b in pairs)], body)


def fig3_trend(out: Path) -> str:
    """The Dijkstra delay of the original paths by N (all presets' flows of the first preset),
    the question of the variants: does the optimum grow with N?"""
    everything = read(out / "delay-nodes" / "delay-nodes_by_n.csv")
    preset = everything[0]["preset"]
    rows = [r for r in everything if (r["preset"], r["phase"], r["algorithm"])
            == (preset, "original", ALGORITHMS[0])]
    body = []
    for r in sorted(rows, key=lambda r: int(r["n_nodes"])):
        lo, hi = (1e6 * float(r[f"optimal_delay_s_{b}"]) for b in ("ci_lo", "ci_hi"))
        learners = []
        for a in ALGORITHMS:
            mine = next(x for x in everything if (x["preset"], x["phase"], x["algorithm"],
                                                   x["n_nodes"])
                        == (preset, "original", a, r["n_nodes"]))
            delay = mine["delay_s_mean"]
            learners.append(f"{1e6 * float(delay):.4g} ({pct(mine['optimal_mean'])})"
                            if delay not in ("", "nan") else "n/a")
        body.append([r["n_nodes"], r["optimal_delay_s_n"],
                     f"{1e6 * float(r['optimal_delay_s_mean']):.4g} [{lo:.4g}, {hi:.4g}]",
                     *learners])
    return table(["N", "flows", "Dijkstra µs [95 % CI]",
                  *(f"{LABELS[a]} µs (optimal)" for a in ALGORITHMS)], body)


def fig4(out: Path) -> str:
    rows = read(out / "hops" / "hops_by_hops.csv")
    body = [(r["preset"], r["optimal_hops"], LABELS[r["algorithm"]],
             num(r["train_steps_mean"]), num(r["episodes_mean"]), num(r["repairs_mean"]),
             num(r["distance_m_mean"], 4),
             num(r["optimal_distance_m_mean"], 4), pct(r["optimal_mean"]),
             pct(r["censored_mean"]), r["train_steps_n"]) for r in rows]
    return table(["preset", "optimal hops", "learner", "steps (mean, all flows)", "episodes",
                  "of which repairs", "distance (m)", "Dijkstra distance (m)", "optimal",
                  "cut off by the budget", "flows"], body)


def fig4_steps(out: Path) -> str:
    """Steps to converge of the converged flows, apart from those the budget cut off."""
    rows = read(out / "hops" / "hops_steps.csv")
    body = [(r["preset"], r["optimal_hops"], LABELS[r["algorithm"]],
             "cut off by the budget" if r["censored"] == "1" else "converged",
             num(r["train_steps_median"]), f"{num(r['train_steps_q25'])} - "
             f"{num(r['train_steps_q75'])}", r["train_steps_n"]) for r in rows]
    return table(["preset", "optimal hops", "learner", "flows counted", "median steps", "IQR",
                  "flows"], body)


def robustness(out: Path, fractions: Sequence[str] = ("0.3", "0.5")) -> str:
    rows = read(out / "robustness" / "robustness_summary.csv")
    picked = [r for r in rows if r["attacked_fraction"] in fractions]
    keys = sorted({(int(r["n_nodes"]), r["mode"], r["method"]) for r in picked},
                  key=lambda k: (k[0], k[1] != "static", k[2]))
    body = []
    for n, mode, method in keys:
        line = [n, mode, method]
        for f in fractions:
            r = next(r for r in picked if (int(r["n_nodes"]), r["mode"], r["method"],
                                           r["attacked_fraction"]) == (n, mode, method, f))
            line += [num(r["lcc_fraction_mean"], 2), num(r["flows_routable_fraction_mean"], 2),
                     num(r["alive_flows_routable_fraction_mean"], 2)]
        body.append(line)
    header = ["N", "ranking mode", "ranking"]
    for f in fractions:
        p = f"{100 * float(f):.0f} %"
        header += [f"LCC @{p}", f"flows @{p}", f"alive flows @{p}"]
    return table(header, body)


def robustness_index(out: Path) -> str:
    """R: the largest-component fraction averaged over the attacked fractions 0..50 %
    (Schneider et al., PNAS 2011, truncated at 50 %). Lower means a more damaging ranking."""
    rows = read(out / "robustness" / "robustness_summary.csv")
    sizes = sorted({int(r["n_nodes"]) for r in rows})
    methods = list(dict.fromkeys(r["method"] for r in rows))
    body = []
    for n in sizes:
        for mode in ("static", "sequential"):
            line = [n, mode]
            for method in methods:
                lcc = [float(r["lcc_fraction_mean"]) for r in rows
                       if (int(r["n_nodes"]), r["mode"], r["method"]) == (n, mode, method)]
                line.append(f"{sum(lcc) / len(lcc):.3f}")
            body.append(line)
    return table(["N", "ranking mode", *methods], body)


def robustness_paired(out: Path) -> str:
    """NIRM against each other ranking, paired by seed: the mean difference of R (negative:
    NIRM breaks the swarm more), its 95 % bootstrap CI, and the seeds where NIRM is lower."""
    rows = read(out / "robustness" / "robustness.csv")
    lcc: dict[tuple, list[float]] = {}
    for r in rows:
        key = (int(r["n_nodes"]), r["mode"], r["method"], int(r["seed"]))
        lcc.setdefault(key, []).append(float(r["lcc_fraction"]))
    r_index = {k: float(np.mean(v)) for k, v in lcc.items()}
    sizes = sorted({k[0] for k in r_index})
    seeds = sorted({k[3] for k in r_index})
    others = [m for m in dict.fromkeys(k[2] for k in r_index) if m != "nirm"]
    body = []
    for n in sizes:
        for mode in ("static", "sequential"):
            line = [n, mode]
            for other in others:
                d = np.array([r_index[n, mode, "nirm", s] - r_index[n, mode, other, s]
                              for s in seeds])
                lo, hi = bootstrap_mean_ci(d)
                line.append(f"{d.mean():+.3f} [{lo:+.3f}, {hi:+.3f}] ({int((d < 0).sum())}/"
                            f"{int((d > 0).sum())})")
            body.append(line)
    return table(["N", "ranking mode", *(f"NIRM - {m}" for m in others)], body)


def paired_variant(base: list[dict], other: list[dict], key: Sequence[str], value: str,
                   scale: float = 1.0) -> np.ndarray:
    """Per matching ``key``: ``scale`` times ``other``'s ``value`` minus ``base``'s (rows
    whose value is missing in either are left out)."""
    index = {tuple(r[k] for k in key): r for r in base}
    d = []
    for r in other:
        b = index.get(tuple(r[k] for k in key))
        if b is not None and r[value] not in ("", "nan") and b[value] not in ("", "nan"):
            d.append(scale * (float(r[value]) - float(b[value])))
    return np.array(d)


def diff_cell(d: np.ndarray, fmt: str) -> str:
    lo, hi = bootstrap_mean_ci(d)
    return f"{d.mean():{fmt}} [{lo:{fmt}}, {hi:{fmt}}]" if d.size else "n/a"


def traces_fig2(out: Path) -> str:
    """Sarsa(lambda) with replacing against accumulating traces on the same Fig. 2 runs
    (``variants/traces/reward-episodes`` against ``reward-episodes``): per preset and phase,
    the late return and final gap of each with the paired difference (replacing minus
    accumulating) and its 95 % bootstrap CI, the share optimal, and the speed of
    :func:`fig2_phase`. The after phase counts only the runs cut."""
    def runs(root: Path) -> list[dict]:
        return [r for r in read(root / "reward-episodes" / "reward-episodes_runs.csv")
                if r["algorithm"] == ALGORITHMS[0] and (r["phase"] == "before" or r["cut"] == "1")]

    def curves(root: Path) -> list[dict]:
        return [r for r in read(root / "reward-episodes" / "reward-episodes_curve.csv")
                if r["algorithm"] == ALGORITHMS[0]]

    base, other = runs(out), runs(out / "variants" / "traces")
    base_curve, other_curve = curves(out), curves(out / "variants" / "traces")
    key = ("preset", "phase", "seed", "flow")
    body = []
    for preset, phase in dict.fromkeys((r["preset"], r["phase"]) for r in base):
        b = [r for r in base if (r["preset"], r["phase"]) == (preset, phase)]
        o = [r for r in other if (r["preset"], r["phase"]) == (preset, phase)]
        if not o:
            continue
        speeds = []
        for curve in (base_curve, other_curve):
            mine = [r for r in curve if (r["preset"], r["phase"]) == (preset, phase)]
            speed = phase_speed(mine)
            speeds.append(("n/a", "n/a") if speed is None
                          else (f"{speed[0]:.3f}", settle_text(speed[1], len(mine))))

        def mean(rows, value, scale=1.0):
            x = [scale * float(r[value]) for r in rows if r[value] not in ("", "nan")]
            return float(np.mean(x)) if x else float("nan")

        body.append((preset, phase, f"{mean(b, 'late_return'):.4g}", f"{mean(o, 'late_return'):.4g}",
                     diff_cell(paired_variant(b, o, key, "late_return"), "+.4f"),
                     f"{mean(b, 'gap', 100):.2f} %", f"{mean(o, 'gap', 100):.2f} %",
                     diff_cell(paired_variant(b, o, key, "gap", 100.0), "+.2f"),
                     f"{mean(b, 'optimal', 100):.0f} % / {mean(o, 'optimal', 100):.0f} %",
                     f"{speeds[0][0]} / {speeds[1][0]}", f"{speeds[0][1]} / {speeds[1][1]}",
                     len(o)))
    return table(["preset", "phase", "late return, accumulating", "late return, replacing",
                  "replacing - accumulating [95 % CI]", "mean gap, accumulating",
                  "mean gap, replacing", "gap difference, points [95 % CI]",
                  "optimal (acc. / rep.)", "phase return / optimal (acc. / rep.)",
                  "settles within 5 % at episode (acc. / rep.)", "runs"], body)


def traces_fig4(out: Path) -> str:
    """Sarsa(lambda) with replacing against accumulating traces on the same Fig. 4 flows
    (``variants/traces/hops`` against ``hops``): per preset and optimal hop count, the mean
    steps to converge (the budget's cut-off steps included, with the share cut off), repairs,
    and the share optimal of each, and the paired step difference with its 95 % CI."""
    def flows(root: Path) -> list[dict]:
        return [r for r in read(root / "hops" / "hops.csv") if r["algorithm"] == ALGORITHMS[0]]

    base, other = flows(out), flows(out / "variants" / "traces")
    key = ("preset", "seed", "source", "destination")
    body = []
    groups = sorted({(r["preset"], int(r["optimal_hops"])) for r in other},
                    key=lambda g: (g[0] != "paper", g[1]))
    for preset, hops in groups:
        b = [r for r in base if (r["preset"], int(r["optimal_hops"])) == (preset, hops)]
        o = [r for r in other if (r["preset"], int(r["optimal_hops"])) == (preset, hops)]

        def mean(rows, value, scale=1.0):
            return scale * float(np.mean([float(r[value]) for r in rows]))

        body.append((preset, hops, f"{mean(b, 'train_steps'):.4g}",
                     f"{mean(o, 'train_steps'):.4g}",
                     diff_cell(paired_variant(b, o, key, "train_steps"), "+.4g"),
                     f"{mean(b, 'repairs'):.3g} / {mean(o, 'repairs'):.3g}",
                     f"{mean(b, 'censored', 100):.0f} % / {mean(o, 'censored', 100):.0f} %",
                     f"{mean(b, 'optimal', 100):.0f} % / {mean(o, 'optimal', 100):.0f} %",
                     len(o)))
    return table(["preset", "optimal hops", "steps, accumulating", "steps, replacing",
                  "replacing - accumulating [95 % CI]", "repairs (acc. / rep.)",
                  "cut off by the budget (acc. / rep.)", "optimal (acc. / rep.)", "flows"],
                 body)


def variant(name: str, render: Callable[[Path], str]) -> Callable[[Path], str]:
    """``render`` applied to ``out/variants/<name>`` instead of ``out``."""
    return lambda out: render(out / "variants" / name)


def field_tables(out: Path) -> str:
    """The tables ``mavroute experiment field`` wrote (``out/field/field.md``), as they are."""
    return (out / "field" / "field.md").read_text().strip()


SECTIONS: list[tuple[str, str, Callable[[Path], str]]] = [
    ("fig2", "Fig. 2 (reward-episodes, steps-episodes)", fig2),
    ("fig2-phase", "Fig. 2(a), speed of convergence (mean curve over runs)", fig2_phase),
    ("fig2-paired", "Fig. 2, learners paired on the same runs", fig2_paired),
    ("fig2-relays", "Fig. 2 with the attack on the flow's relays", variant("relays", fig2)),
    ("fig2-paper-reward", "Fig. 2 with reward (13) read literally",
     variant("paper-reward", fig2)),
    ("fig2-eps-0.1", "Fig. 2, paper parameters, epsilon 0.1 (1 - e_greedy)",
     variant("eps-0.1", fig2)),
    ("fig2-eps-0.1-paired", "Fig. 2, epsilon 0.1, learners paired",
     variant("eps-0.1", fig2_paired)),
    ("fig2-eps-0.3", "Fig. 2, paper parameters, epsilon 0.3", variant("eps-0.3", fig2)),
    ("fig2-eps-0.3-paired", "Fig. 2, epsilon 0.3, learners paired",
     variant("eps-0.3", fig2_paired)),
    ("fig3", "Fig. 3 (delay-nodes), all N pooled", fig3_overall),
    ("fig3-cut", "Fig. 3, flows the attack cut", fig3_cut),
    ("fig3-paired", "Fig. 3, learners paired on the same flows", fig3_paired),
    ("fig3-paper-budget", "Fig. 3, original paths, paper parameters: flows the budget cut off",
     lambda out: fig3_budget(out, "paper")),
    ("fig3-paired-paper-original", "Fig. 3, learners paired by N, original paths, paper "
     "parameters", lambda out: fig3_paired_by_n(out, "paper", "original")),
    ("fig3-paired-paper-recovered", "Fig. 3, learners paired by N, recovered paths, paper "
     "parameters", lambda out: fig3_paired_by_n(out, "paper", "recovered")),
    ("fig3-paper-recovered", "Fig. 3, recovered paths by N, paper parameters",
     lambda out: fig3_by_n(out, "paper", "recovered")),
    ("fig3-default-recovered", "Fig. 3, recovered paths by N, project default",
     lambda out: fig3_by_n(out, "default", "recovered")),
    ("fig3-paper-original", "Fig. 3, original paths by N, paper parameters",
     lambda out: fig3_by_n(out, "paper", "original")),
    ("fig3-default-original", "Fig. 3, original paths by N, project default",
     lambda out: fig3_by_n(out, "default", "original")),
    ("fig3-relays", "Fig. 3 with the attack on the flow's relays, recovered, project default",
     variant("relays", lambda out: fig3_by_n(out, "default", "recovered"))),
    ("fig3-density", "Fig. 3 variant: constant density", variant("density", fig3_trend)),
    ("fig3-queues", "Fig. 3 variant: queues that grow with N", variant("queues", fig3_trend)),
    ("fig3-budget", "Fig. 3 variant: a fixed training budget", variant("budget", fig3_trend)),
    ("fig3-tmax", "Fig. 3 variant: the per-hop bound (7b)", variant("tmax", fig3_trend)),
    ("fig4", "Fig. 4 (hops)", fig4),
    ("fig4-steps", "Fig. 4(a), converged and cut-off flows apart", fig4_steps),
    ("fig4-gamma", "Fig. 4, project default with gamma 0.9", variant("gamma-0.9", fig4)),
    ("traces-fig2", "Sarsa(lambda), replacing against accumulating traces, Fig. 2 runs",
     traces_fig2),
    ("traces-fig4", "Sarsa(lambda), replacing against accumulating traces, Fig. 4 flows",
     traces_fig4),
    ("robustness-index",
     "Robustness: R = mean largest-component fraction over 0..50 % attacked", robustness_index),
    ("robustness-paired", "Robustness: R of NIRM minus R of each ranking, paired by seed "
     "(mean [95 % bootstrap CI], seeds NIRM lower/higher)", robustness_paired),
    ("robustness", "Robustness at 30 % and 50 % attacked", robustness),
    ("field", "The field experiment (docs/FIELD.md)", field_tables),
]
"""(marker id, title, renderer) of every table."""


def render_all(out: Path, only: Sequence[str] | None = None) -> dict[str, str]:
    """Section id -> its markdown table, or a note when its experiment was not run; only the
    sections ``only`` names when given.

    Raises
    ------
    KeyError
        When ``only`` names a section that does not exist.
    """
    known = [ident for ident, _, _ in SECTIONS]
    unknown = sorted(set(only or ()) - set(known))
    if unknown:
        raise KeyError(f"unknown report sections {unknown}; choose from {', '.join(known)}")
    tables = {}
    for ident, _, render in SECTIONS:
        if only is not None and ident not in only:
            continue
        try:
            tables[ident] = render(out)
        except FileNotFoundError as exc:
            tables[ident] = f"(not run: {exc.filename} is missing)"
    return tables


def write_doc(doc: Path, tables: dict[str, str]) -> list[str]:
    """Replace each marked section of ``doc`` by its table. Returns the ids it replaced."""
    text = doc.read_text()
    done = []
    for ident, body in tables.items():
        pattern = re.compile(rf"(<!-- report:{re.escape(ident)} -->\n).*?(<!-- /report:"
                             rf"{re.escape(ident)} -->)", re.S)
        text, count = pattern.subn(lambda m: m.group(1) + body + "\n" + m.group(2), text)
        if count:
            done.append(ident)
    doc.write_text(text)
    return done


def copy_figures(out: Path, figures: Path) -> list[Path]:
    """Copy every PNG of ``out/<experiment>/`` to ``figures/``, and those of
    ``out/variants/<v>/<experiment>/`` as ``<v>-<name>.png``."""
    figures.mkdir(parents=True, exist_ok=True)
    copied = []
    for png in sorted(out.glob("*/*.png")):
        copied.append(Path(shutil.copy(png, figures / png.name)))
    for png in sorted(out.glob("variants/*/*/*.png")):
        copied.append(Path(shutil.copy(png, figures / f"{png.parent.parent.name}-{png.name}")))
    return copied


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else list(argv)
    doc = None
    if "--write" in args:
        k = args.index("--write")
        doc = Path(args[k + 1])
        del args[k:k + 2]
    only = None
    if "--only" in args:
        k = args.index("--only")
        only = args[k + 1].split(",")
        del args[k:k + 2]
    out = Path(args[0] if args else "out")
    tables = render_all(out, only)
    if doc is None:
        for ident, title, _ in SECTIONS:
            if ident not in tables:
                continue
            print(f"### {title}\n")
            print(tables[ident])
            print()
        return 0
    done = write_doc(doc, tables)
    copied = copy_figures(out, doc.parent / "figures")
    print(f"{doc}: {len(done)} tables replaced; {len(copied)} figures copied", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
