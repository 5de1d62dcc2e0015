"""Markdown tables of the experiments' summary CSVs, for docs/RESULTS-experiments.md.

Every number in that document comes from here, read from the files an experiment wrote:

    python -m mavroute.experiments.report out/        # out/<name>/ as written by default

A missing experiment is skipped with a note, so a partial run still reports.
"""

from __future__ import annotations

import csv
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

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
        ret = np.array([float(r["return_mean"]) for r in mine])
        best = np.array([float(r["optimal_return_mean"]) for r in mine])
        if np.isnan(best).any():
            return "(needs the objective reward: the paper reward's optimum is not Dijkstra's)"
        window = max(1, len(mine) // 40)
        smooth = np.convolve(ret, np.ones(window) / window)[:len(ret)]
        smooth[:window - 1] = ret[:window - 1]                # until the window fills
        outside = np.flatnonzero(smooth < 1.05 * best)      # returns are negative
        settle = 1 if outside.size == 0 else int(outside[-1]) + 2
        body.append((preset, LABELS[algorithm], phase, f"{ret.sum() / best.sum():.3f}",
                     settle if settle <= len(mine) else f"> {len(mine)}", len(mine)))
    return table(["preset", "learner", "phase", "phase return / optimal",
                  "settles within 5 % at episode", "episodes in phase"], body)


def fig3_overall(out: Path) -> str:
    rows = read(out / "delay-nodes" / "delay-nodes_summary.csv")
    body = [(r["preset"], LABELS[r["algorithm"]], r["phase"], gap_pct(r["gap_mean"]),
             gap_pct(r["gap_max"]), pct(r["optimal_mean"]), pct(r["found_mean"]),
             num(r["episodes_mean"]), num(r["repairs_mean"]), pct(r["converged_mean"]),
             r["optimal_n"]) for r in rows]
    return table(["preset", "learner", "phase", "mean gap", "max gap", "optimal", "found",
                  "episodes", "of which repairs", "stopping rule fired", "flows"], body)


def fig3_by_n(out: Path, preset: str, phase: str) -> str:
    rows = [r for r in read(out / "delay-nodes" / "delay-nodes_by_n.csv")
            if (r["preset"], r["phase"]) == (preset, phase)]
    sizes = sorted({int(r["n_nodes"]) for r in rows})
    cell: Callable[[int, str], dict] = lambda n, a: next(
        r for r in rows if int(r["n_nodes"]) == n and r["algorithm"] == a)
    body = []
    for n in sizes:
        line = [n, num(f"{1e6 * float(cell(n, ALGORITHMS[0])['optimal_delay_s_mean'])}", 4)]
        for a in ALGORITHMS:
            r = cell(n, a)
            delay = r["delay_s_mean"]
            line.append(f"{num(f'{1e6 * float(delay)}', 4)} ({pct(r['optimal_mean'])})"
                        if delay not in ("", "nan") else "n/a")
        body.append(line)
    return table(["N", "Dijkstra (µs)", *(f"{LABELS[a]} µs (optimal)" for a in ALGORITHMS)],
                 body)


def fig4(out: Path) -> str:
    rows = read(out / "hops" / "hops_by_hops.csv")
    body = [(r["preset"], r["optimal_hops"], LABELS[r["algorithm"]],
             num(r["train_steps_mean"]), num(r["episodes_mean"]), num(r["repairs_mean"]),
             num(r["distance_m_mean"], 4),
             num(r["optimal_distance_m_mean"], 4), pct(r["optimal_mean"]),
             pct(r["converged_mean"]), r["train_steps_n"]) for r in rows]
    return table(["preset", "optimal hops", "learner", "steps to converge", "episodes",
                  "of which repairs", "distance (m)", "Dijkstra distance (m)", "optimal", "stopping rule fired",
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
    NIRM breaks the swarm more), its standard error, and the seeds where NIRM is lower."""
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
                sem = d.std(ddof=1) / np.sqrt(d.size) if d.size > 1 else float("nan")
                line.append(f"{d.mean():+.3f} ± {sem:.3f} ({int((d < 0).sum())}/"
                            f"{int((d > 0).sum())})")
            body.append(line)
    return table(["N", "ranking mode", *(f"NIRM - {m}" for m in others)], body)


SECTIONS: list[tuple[str, Callable[[Path], str]]] = [
    ("Fig. 2 (reward-episodes, steps-episodes)", fig2),
    ("Fig. 2(a), speed of convergence (mean curve over runs)", fig2_phase),
    ("Fig. 3 (delay-nodes), all N pooled", fig3_overall),
    ("Fig. 3, recovered paths by N, paper parameters",
     lambda out: fig3_by_n(out, "paper", "recovered")),
    ("Fig. 3, recovered paths by N, project default",
     lambda out: fig3_by_n(out, "default", "recovered")),
    ("Fig. 3, original paths by N, paper parameters",
     lambda out: fig3_by_n(out, "paper", "original")),
    ("Fig. 4 (hops)", fig4),
    ("Robustness: R = mean largest-component fraction over 0..50 % attacked", robustness_index),
    ("Robustness: R of NIRM minus R of each ranking, paired by seed "
     "(mean ± s.e.m., seeds NIRM lower/higher)", robustness_paired),
    ("Robustness at 30 % and 50 % attacked", robustness),
]


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    out = Path(args[0] if args else "out")
    for title, render in SECTIONS:
        print(f"### {title}\n")
        try:
            print(render(out))
        except FileNotFoundError as exc:
            print(f"(not run: {exc.filename} is missing)")
        print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
