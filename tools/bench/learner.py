"""Benchmarks 1, 2 and 6: the learner against Dijkstra, its training time, and convergence.

The measurements are those of :mod:`tools.bench.levers`; this module only picks the counts,
times Dijkstra on the very same seeded flows (the baseline of each ratio) and turns the results
into rows.
"""

from __future__ import annotations

import math
import sys
import time

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from mavroute.optimum import optimal_route

from . import levers
from .report import Row, Section, fmt

MIN_FLOWS = 200
"""Held-out flows per N that the issue asks for."""
TRAIN_TARGET_MS = 50.0
WARM_TARGET_MS = 20.0
PAPER_FACTOR = 10.0
"""Default Sarsa(lambda) must need at least this many times fewer episodes than the paper's."""


def progress(message: str) -> None:
    print(f"[bench] {message}", file=sys.stderr, flush=True)


def dijkstra_ms(n_nodes: int, count: int, seed: int) -> dict[str, float]:
    """Median CPU ms of :func:`mavroute.optimum.optimal_route` on the flows of
    ``levers.optimality(n_nodes, count, seed=seed)``, on the intact and the attacked graph.

    The flows are drawn by the same seeded :func:`tools.bench.levers.flow_cases`, so these are
    the learner's flows. The time includes building scipy's sparse graph from the delay matrix,
    which any caller holding a delay matrix pays.
    """
    before, after, search = [], [], []
    for f in levers.flow_cases(n_nodes, count, seed):
        for delay_s, best_s, out in ((f.delay_s, f.best_s, before),
                                     (f.attacked_delay_s, f.attacked_best_s, after)):
            if math.isfinite(best_s):
                start = time.process_time()
                optimal_route(delay_s, f.source, f.destination)
                out.append((time.process_time() - start) * 1e3)
        if math.isfinite(f.best_s):
            search.append(_search_only_ms(f.delay_s, f.source))
    return {"before": float(np.median(before)), "after": float(np.median(after)),
            "search only": float(np.median(search))}


def _search_only_ms(delay_s: np.ndarray, source: int) -> float:
    """CPU ms of scipy's Dijkstra alone, on a sparse graph built outside the timer."""
    rows, cols = np.nonzero(np.isfinite(delay_s))
    graph = csr_matrix((delay_s[rows, cols], (rows, cols)), shape=delay_s.shape)
    start = time.process_time()
    dijkstra(graph, directed=True, indices=source, return_predecessors=True)
    return (time.process_time() - start) * 1e3


def optimality_row(r: dict) -> Row:
    """Row of one N from a ``levers.optimality`` result."""
    unreached, unreachable = (int(x) for x in r["unreachable reported"].split("/"))
    ok = (r["within 1 % before"] == 100 and r["within 1 % after"] == 100
          and unreached == unreachable and r["flows"] >= MIN_FLOWS)
    figure = (f"{fmt(r['within 1 % before'])} % of {r['reachable']} reachable flows within 1 % "
              f"before, {fmt(r['within 1 % after'])} % of {r['reachable after']} after; "
              f"{unreached}/{unreachable} unreachable reported unreachable "
              f"({r['flows']} flows, {fmt(r['exact'])} % exactly optimal)")
    return Row(f"optimality N={r['N']}", figure,
               f"100 % within 1 % before and after a 4 % NIRM attack, >= {MIN_FLOWS} flows",
               ok, f"worst delay / Dijkstra = {1 + r['worst gap %'] / 100:.4f}")


def training_rows(r: dict, dijkstra: dict[str, float]) -> list[Row]:
    """Training time per flow and warm-start recovery at one N, as ratios to Dijkstra."""
    n = r["N"]
    per_flow_ms = max(r["median ms"], r["median cpu ms"])
    train = Row(
        f"training N={n}",
        f"median {fmt(r['median cpu ms'])} ms CPU ({fmt(r['median ms'])} ms wall), "
        f"p90 {fmt(r['p90 cpu ms'])} ms CPU per flow, median {fmt(r['median episodes'])} "
        f"episodes ({r['reachable']} flows)",
        f"median <= {TRAIN_TARGET_MS:g} ms per flow", per_flow_ms <= TRAIN_TARGET_MS,
        f"{r['median cpu ms'] / dijkstra['search only']:.2f}x Dijkstra on a prebuilt graph "
        f"({fmt(dijkstra['search only'])} ms); {r['median cpu ms'] / dijkstra['before']:.2f}x "
        f"optimal_route, which builds the graph per call ({fmt(dijkstra['before'])} ms)")
    warm_ms = r["warm cpu ms"]
    cut = r["cut flows"]
    if cut:
        figure = (f"median {fmt(warm_ms)} ms CPU, {fmt(r['warm episodes'])} episodes over {cut} "
                  f"flows the attack cut (cold start: {fmt(r['cold cpu ms'])} ms, "
                  f"{fmt(r['cold episodes'])} episodes)")
        ratio = (f"{warm_ms / dijkstra['after']:.2f}x Dijkstra on the attacked graph "
                 f"({fmt(dijkstra['after'])} ms)")
    else:
        figure, ratio = "no flow's route was cut by the attack: nothing to recover", "n/a"
    warm = Row(f"warm recovery N={n}", figure, f"median <= {WARM_TARGET_MS:g} ms",
               bool(cut) and warm_ms <= WARM_TARGET_MS, ratio)
    return [train, warm]


def optimality_and_training(nodes=(20, 50, 100, 250), count: int = MIN_FLOWS, seed: int = 7,
                            training_n: int = 250, want=("optimality", "training")
                            ) -> list[Section]:
    """Benchmarks 1 and 2 from one ``levers.optimality`` call per N."""
    start = time.monotonic()
    opt_rows, train_rows, results, dijkstra_times = [], [], [], None
    for n in nodes:
        if "optimality" not in want and n != training_n:
            continue
        progress(f"optimality N={n}: {count} flows, default Sarsa(lambda) vs Dijkstra")
        r = levers.optimality(n, count, seed=seed)
        results.append(r)
        opt_rows.append(optimality_row(r))
        if n == training_n:
            dijkstra_times = dijkstra_ms(n, count, seed)
            train_rows = training_rows(r, dijkstra_times)
    detail = ("Default Sarsa(lambda) (`tools.bench.levers.optimality`, seed "
              f"{seed}) on held-out random flows, before and after a static NIRM attack of 4 % "
              "of the nodes (warm start). Times are per flow; `warm`/`cold` are the flows whose "
              "route the attack cut.\n\n" + levers.markdown(results))
    if dijkstra_times is not None:
        detail += (f"\n\nDijkstra on the same flows at N={training_n} (median CPU ms): "
                   f"`optimum.optimal_route` {fmt(dijkstra_times['before'])} before the attack, "
                   f"{fmt(dijkstra_times['after'])} after; of that, scipy's search alone (sparse "
                   f"graph built beforehand) {fmt(dijkstra_times['search only'])}. The training "
                   f"ratio leads with the search on a prebuilt graph (one topology serves "
                   f"many flows; see the Learner vs Dijkstra section); the warm recovery's "
                   f"ratio uses `optimal_route` on the attacked graph, built per call.")
    elapsed = time.monotonic() - start
    sections = []
    if "optimality" in want:
        sections.append(Section("Optimality", opt_rows, detail, elapsed))
    if "training" in want:
        sections.append(Section("Training time", train_rows,
                                "" if "optimality" in want else detail, elapsed))
    return sections


def _row_of(rows: list[dict], algorithm: str, preset: str) -> dict:
    return next(r for r in rows if r["algorithm"] == algorithm and r["preset"] == preset)


def _median(rows: list[dict], algorithm: str, preset: str) -> float:
    return _row_of(rows, algorithm, preset)["median episodes to optimal"]


def _ratio(rows: list[dict], slow: tuple[str, str], budget: int) -> tuple[float, str]:
    """Episodes of run ``slow`` per episode of our Sarsa(lambda), and how to write it.

    Medians, except when ours is 0 (the initial Q already points the optimal way on most
    flows): then means over the settled flows, a lower bound when the slow run left flows
    unsettled (they would only add episodes). A median that never settled gives the bound
    ``budget / ours``.
    """
    ours, other = _row_of(rows, "sarsa-lambda", "tuned"), _row_of(rows, *slow)
    key = "median episodes to optimal"
    if ours[key] == 0:
        key = "mean (settled)"
    fast, value = ours[key], other[key]
    bound = ">= " if key.startswith("mean") and other["settled %"] < 100 else ""
    if math.isinf(value) or math.isnan(value):
        x = budget / max(fast, 1.0)
        return math.inf, f">= {fmt(x)}x (median never settled within {budget} episodes)"
    if fast == 0:
        return math.inf, "inf (ours is optimal from episode 0 on every flow)"
    what = "" if key.startswith("median") else " (means: our median is 0)"
    return value / fast, f"{bound}{fmt(value / fast)}x{what}"


def fastest(rows: list[dict]) -> str:
    """Which runs have the lowest median episodes to optimal; ties broken by the mean over
    settled flows when every flow settled."""
    best = min(r["median episodes to optimal"] for r in rows)
    tied = [r for r in rows if r["median episodes to optimal"] == best]

    def names(group: list[dict]) -> str:
        return ", ".join(f"{r['algorithm']} ({r['preset']})" for r in group)

    text = f"{names(tied)} at a median of {fmt(best)} episodes"
    complete = [r for r in tied if r["settled %"] == 100]
    if len(tied) > 1 and complete:
        low = min(r["mean (settled)"] for r in complete)
        first = [r for r in complete if r["mean (settled)"] == low]
        if len(first) < len(complete):
            text += (f"; by mean, {names(first)} ({fmt(low)} episodes, the others up to "
                     f"{fmt(max(r['mean (settled)'] for r in complete))})")
        else:
            text += f"; tied by mean too ({fmt(low)} episodes)"
    return text


def convergence_row(n: int, rows: list[dict], budget: int) -> Row:
    """Row of one N: our Sarsa(lambda) against Q-routing and the paper's parameters."""
    ours = _median(rows, "sarsa-lambda", "tuned")
    q_routing = _median(rows, "q-routing", "Boyan-Littman")
    paper = _median(rows, "sarsa-lambda", "paper")
    paper_x, paper_text = _ratio(rows, ("sarsa-lambda", "paper"), budget)
    _, qr_text = _ratio(rows, ("q-routing", "Boyan-Littman"), budget)
    flows = rows[0]["flows"]
    figure = (f"median episodes to optimal: Sarsa(lambda) ours {fmt(ours)}, Q-routing "
              f"{fmt(q_routing)}, Sarsa(lambda) paper {fmt(paper)} ({flows} multi-hop flows); "
              f"fastest: {fastest(rows)}")
    # Q-routing runs in its published setting here, ours in the tuned one: the two are not
    # compared on matched settings (that is the "matched" benchmark), so no target rests on it.
    return Row(f"convergence N={n}", figure,
               f">= {PAPER_FACTOR:g}x fewer episodes than the paper's params",
               paper_x >= PAPER_FACTOR,
               f"paper/ours {paper_text}; Q-routing (published setting, not matched)/ours "
               f"{qr_text}")


def convergence(nodes=(20, 100, 250), count: int = 30, budget: int = 3000,
                seed: int = 7) -> Section:
    """Benchmark 6: ``levers.convergence`` at each N, every algorithm, paper and tuned presets."""
    start = time.monotonic()
    rows, all_rows = [], []
    for n in nodes:
        progress(f"convergence N={n}: {count} multi-hop flows x 8 runs, budget {budget}")
        result = levers.convergence(n, count, budget, seed)
        all_rows += result
        rows.append(convergence_row(n, result, budget))
    lines = [f"- N={r.name.split('=')[1]}: {r.figure.split('fastest: ')[1]}." for r in rows]
    detail = (f"`tools.bench.levers.convergence` (seed {seed}, budget {budget} episodes): "
              "episodes until the greedy path settles on Dijkstra's optimum and stays there, on "
              "multi-hop flows. `inf` is a median flow that never settled within the budget. "
              "'paper' is the paper's parameters (gamma 0.9, alpha 0.01, lambda 0.9, epsilon 0.001, Q = 0); "
              "'tuned' is the project default; Q-routing's own preset is Boyan & Littman's.\n\n"
              + levers.markdown(all_rows) + "\n\nFastest per N:\n\n"
              + "\n".join(lines))
    return Section("Convergence", rows, detail, time.monotonic() - start)
