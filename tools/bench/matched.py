"""Benchmarks 8 and 9: learners under matched settings; the learner against a prebuilt Dijkstra.

``matched`` (``python -m tools.bench --only matched``): Sarsa(lambda), Sarsa, Q-learning and
Q-routing (:mod:`mavroute.rl.q_routing`) on the same multi-hop flows, under three settings:

- ``paper``: each learner's published setting, not matched: :data:`mavroute.rl.PAPER` for the
  three of the paper, :data:`mavroute.rl.Q_ROUTING` (Boyan and Littman) for Q-routing;
- ``matched B-L``: all four with Boyan and Littman's setting: initial Q 0, step size 0.5,
  epsilon 0.1, gamma 1, the stable-greedy-path stopping rule without the certificate
  (lambda 0.2 for Sarsa(lambda), its only own parameter);
- ``matched tuned``: all four with :data:`mavroute.rl.TUNED`: the hop-bound initial Q, step
  size 1, epsilon 0, gamma 1, the certified stopping rule (lambda 0.2).

For each flow it counts episodes and environment interactions (hops taken, repair episodes
included) until the greedy path settles on Dijkstra's optimum for good, and until the stopping
rule ends training (:func:`mavroute.rl.evaluate.measure_convergence`).

``dijkstra`` (``--only dijkstra``): per flow, the CPU time of the default learner
(:func:`mavroute.rl.learn_route`, certified Sarsa(lambda), building its MDP from the delay matrix)
against Dijkstra on a graph built once per topology (:class:`mavroute.optimum.DelayGraph`: the
build is timed apart, once per topology of ten flows, and not charged to the queries), and
against :func:`mavroute.optimum.optimal_route`, which builds scipy's graph on every call. All
three are timed side by side on the same flows, Dijkstra's averaged over repeated calls.
"""

from __future__ import annotations

import math
import time

import numpy as np

from mavroute.optimum import DelayGraph, optimal_route
from mavroute.rl import PAPER, Q_ROUTING, TUNED, learn_route, measure_convergence

from . import levers
from .learner import TRAIN_TARGET_MS, progress
from .report import Row, Section, fmt

ALGORITHMS = ("sarsa-lambda", "sarsa", "q-learning", "q-routing")
BOYAN_LITTMAN = Q_ROUTING.with_(lam=0.2)
"""Q-routing's published setting for every learner (lambda is Sarsa(lambda)'s alone)."""
SETTINGS = {
    "paper": {"sarsa-lambda": PAPER, "sarsa": PAPER, "q-learning": PAPER,
              "q-routing": Q_ROUTING},
    "matched B-L": dict.fromkeys(ALGORITHMS, BOYAN_LITTMAN),
    "matched tuned": dict.fromkeys(ALGORITHMS, TUNED),
}
"""Setting name -> algorithm -> parameters."""
DIJKSTRA_REPEATS = 20
"""Dijkstra calls per flow whose mean is its time (one call is tens of microseconds)."""


def _median(values) -> float:
    return float(np.median(values)) if len(values) else math.nan


def convergence_table(n_nodes: int, count: int, budget: int, seed: int) -> list[dict]:
    """One row per (setting, algorithm) on ``count`` multi-hop flows of ``n_nodes``."""
    flows = [f for f in levers.flow_cases(n_nodes, 4 * count, seed) if f.hops >= 2][:count]
    rows = []
    for setting, by_algorithm in SETTINGS.items():
        for algorithm in ALGORITHMS:
            params = by_algorithm[algorithm]
            to_opt_ep, to_opt_hops, stop_ep, stop_hops = [], [], [], []
            start = time.process_time()
            for f in flows:
                k, log = measure_convergence(f.delay_s, f.source, f.destination, algorithm,
                                             params, budget=budget)
                to_opt_ep.append(math.inf if k is None else k)
                to_opt_hops.append(math.inf if k is None else int(sum(log.steps[:k])))
                stop_ep.append(len(log.rewards))
                stop_hops.append(int(sum(log.steps)))
            settled = np.isfinite(to_opt_ep)
            hops = np.array(to_opt_hops, dtype=float)
            rows.append({
                "N": n_nodes, "setting": setting, "algorithm": algorithm, "flows": len(flows),
                "settled %": 100 * float(settled.mean()),
                "median episodes to optimal": _median(to_opt_ep),
                "median hops to optimal": _median(to_opt_hops),
                "mean hops to optimal (settled)": float(hops[settled].mean())
                if settled.any() else math.nan,
                "median episodes to stop": _median(stop_ep),
                "median hops to stop": _median(stop_hops),
                "cpu s": time.process_time() - start})
    return rows


def _cell(rows: list[dict], setting: str, algorithm: str, key: str) -> float:
    return next(r[key] for r in rows if r["setting"] == setting and r["algorithm"] == algorithm)


def convergence_row(n: int, rows: list[dict]) -> Row:
    """Row of one N: hops to optimal of every learner under both matched settings."""
    parts = []
    for setting in ("matched B-L", "matched tuned"):
        cells = ", ".join(
            f"{a} {fmt(_cell(rows, setting, a, 'median hops to optimal'))} "
            f"({fmt(_cell(rows, setting, a, 'median episodes to optimal'))} ep)"
            for a in ALGORITHMS)
        parts.append(f"{setting}: {cells}")
    # What the project requires: with the service's setting every learner ends on the optimum.
    # Which learner needs fewer hops is a finding, reported in the ratio column, not a target.
    ok = all(_cell(rows, "matched tuned", a, "settled %") == 100.0 for a in ALGORITHMS)
    ratios = []
    for setting in ("matched B-L", "matched tuned"):
        ours = _cell(rows, setting, "sarsa-lambda", "median hops to optimal")
        theirs = _cell(rows, setting, "q-routing", "median hops to optimal")
        if math.isinf(ours) and not math.isinf(theirs):
            ratios.append(f"{setting} < 1 (Sarsa(lambda)'s median never settled)")
        elif ours and not math.isinf(ours):
            ratios.append(f"{setting} {fmt(theirs / ours)}x")
        else:
            ratios.append(f"{setting} n/a (median {fmt(ours)} hops)")
    return Row(f"matched convergence N={n}",
               "median hops to optimal (episodes): " + "; ".join(parts)
               + f" ({rows[0]['flows']} multi-hop flows)",
               "matched tuned: every learner settles on the optimum of every flow",
               ok, "Q-routing / Sarsa(lambda) hops: " + ", ".join(ratios))


def matched(nodes=(20, 100, 250), count: int = 30, budget: int = 3000, seed: int = 7
            ) -> Section:
    """Benchmark 8: :func:`convergence_table` at each N."""
    start = time.monotonic()
    rows, table = [], []
    for n in nodes:
        progress(f"matched N={n}: {count} multi-hop flows x {len(SETTINGS) * 4} runs, "
                 f"budget {budget}")
        result = convergence_table(n, count, budget, seed)
        table += result
        rows.append(convergence_row(n, result))
    detail = (f"`tools.bench.matched.convergence_table` (seed {seed}, budget {budget} episodes, "
              "the flows of `tools.bench.levers.convergence`): episodes and hops (environment "
              "interactions, repair episodes included) until the greedy path settles on "
              "Dijkstra's optimum for good, and until the stopping rule ends training. `inf`: "
              "the median flow never settled within the budget. 'paper' is each learner's "
              "published setting (not matched); 'matched B-L' gives all four Boyan and "
              "Littman's (Q = 0, step 0.5, epsilon 0.1, gamma 1, stable-path rule, lambda 0.2); "
              "'matched tuned' gives all four `TUNED` (hop-bound Q, step 1, epsilon 0, gamma 1, "
              "certified rule, lambda 0.2).\n\n" + levers.markdown(table))
    return Section("Matched convergence", rows, detail, time.monotonic() - start)


def dijkstra_times(n_nodes: int, count: int, seed: int) -> dict:
    """Median CPU ms per flow of the learner, prebuilt Dijkstra and ``optimal_route``."""
    learner_ms, query_ms, call_ms, build_ms, graphs = [], [], [], [], {}
    for f in levers.flow_cases(n_nodes, count, seed):
        if not math.isfinite(f.best_s):
            continue
        key = id(f.delay_s)           # the ten flows of one scenario share its delay matrix
        if key not in graphs:
            start = time.process_time()
            graphs[key] = (DelayGraph(f.delay_s), f.delay_s)
            build_ms.append((time.process_time() - start) * 1e3)
        graph = graphs[key][0]
        start = time.process_time()
        learned = learn_route(f.delay_s, f.source, f.destination)
        learner_ms.append((time.process_time() - start) * 1e3)
        start = time.process_time()
        for _ in range(DIJKSTRA_REPEATS):
            route = graph.route(f.source, f.destination)
        query_ms.append((time.process_time() - start) * 1e3 / DIJKSTRA_REPEATS)
        start = time.process_time()
        for _ in range(DIJKSTRA_REPEATS):
            optimal_route(f.delay_s, f.source, f.destination)
        call_ms.append((time.process_time() - start) * 1e3 / DIJKSTRA_REPEATS)
        if not learned.delay_s <= route.delay_s * (1 + 1e-9):
            raise AssertionError(f"learner off the optimum on a flow of N={n_nodes}")
    return {"N": n_nodes, "flows": len(learner_ms), "topologies": len(build_ms),
            "learner median ms": _median(learner_ms),
            "learner p90 ms": float(np.percentile(learner_ms, 90)),
            "prebuilt Dijkstra median ms": _median(query_ms),
            "graph build median ms": _median(build_ms),
            "optimal_route median ms": _median(call_ms),
            "learner / prebuilt Dijkstra": _median(learner_ms) / _median(query_ms),
            "learner / optimal_route": _median(learner_ms) / _median(call_ms)}


def dijkstra(nodes=(20, 100, 250), count: int = 200, seed: int = 7) -> Section:
    """Benchmark 9: :func:`dijkstra_times` at each N."""
    start = time.monotonic()
    rows, table = [], []
    for n in nodes:
        progress(f"dijkstra N={n}: {count} flows, default learner vs a prebuilt graph")
        r = dijkstra_times(n, count, seed)
        table.append(r)
        rows.append(Row(
            f"learner vs Dijkstra N={n}",
            f"learner median {fmt(r['learner median ms'])} ms CPU per flow (p90 "
            f"{fmt(r['learner p90 ms'])}); Dijkstra on a prebuilt graph "
            f"{fmt(r['prebuilt Dijkstra median ms'])} ms (graph built once per topology in "
            f"{fmt(r['graph build median ms'])} ms); optimal_route, building per call, "
            f"{fmt(r['optimal_route median ms'])} ms ({r['flows']} flows)",
            f"learner median <= {TRAIN_TARGET_MS:g} ms per flow",
            r["learner median ms"] <= TRAIN_TARGET_MS,
            f"{r['learner / prebuilt Dijkstra']:.2f}x prebuilt Dijkstra; "
            f"{r['learner / optimal_route']:.2f}x optimal_route"))
    detail = (f"`tools.bench.matched.dijkstra_times` (seed {seed}, the flows of "
              "`tools.bench.levers.optimality`, reachable ones only): CPU ms per flow, medians. "
              "The learner is `learn_route` with its defaults (certified Sarsa(lambda), "
              "`TUNED`), the whole call; every learned path is checked against Dijkstra's "
              "delay. Dijkstra: `DelayGraph(delay_s)` built once per topology (ten flows share "
              "one; its build time is the 'graph build' column, not charged to any flow), then "
              f"`DelayGraph.route` per flow, the mean of {DIJKSTRA_REPEATS} calls; "
              "`optimal_route` builds the graph on every call, the mean of as many calls.\n\n"
              + levers.markdown(table))
    return Section("Learner vs Dijkstra", rows, detail, time.monotonic() - start)
