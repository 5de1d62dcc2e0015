"""Measurements of the learners against Dijkstra: ``python -m tools.bench.levers``.

Prints markdown tables (the figures quoted in ``docs/LEARNERS.md``); :mod:`tools.bench.learner`
builds benchmarks 1, 2 and 6 of ``python -m tools.bench`` on the same functions:

- ``optimality``: the default Sarsa(lambda) on random flows of scenario.generate(N), before and
  after a static NIRM attack of 4 % of the nodes (warm start), with training time per flow and
  recovery (warm start versus cold start) on the flows whose route the attack cut;
- ``convergence``: episodes until the greedy path settles on the optimum
  (:func:`mavroute.rl.evaluate.measure_convergence`) for every algorithm, paper and tuned
  presets;
- ``reward``: the objective reward against the paper's literal reward (13);
- ``levers``: the tuned preset with one lever reverted at a time;
- ``start``: how much of the answer the tuned learner has before its first episode (the
  hop-bound initial Q's greedy path) and whether Sarsa and Q-learning learn different Q-tables.

Flows are drawn with a seeded generator (``--seed``, default 7, disjoint from the seeds the
presets were tuned on); ten flows share each scenario. Each flow's attack is
:func:`mavroute.importance.attack_targets` sparing its source and destination. Times are wall
clock (``train_s``) and CPU (``time.process_time``) in ms.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from mavroute.delay import path_delay_s
from mavroute.importance import attack_targets
from mavroute.optimum import optimal_route
from mavroute.rl import PAPER, Q_ROUTING, TUNED, LearnerParams, learn_route, measure_convergence
from mavroute.rl.mdp import RoutingMDP
from mavroute.rl.policy import greedy_path
from mavroute.rl.train import starting_q
from mavroute.scenario import generate

FLOWS_PER_SCENARIO = 10
ATTACK_FRACTION = 0.04


@dataclass(frozen=True)
class FlowCase:
    """A benchmark case: a random flow on a random swarm, with the delay matrix after the
    attack (a benchmark input, not a flow the service routes)."""

    delay_s: np.ndarray
    attacked_delay_s: np.ndarray
    source: int
    destination: int
    best_s: float
    """Dijkstra's delay before the attack (``inf`` if unreachable)."""
    attacked_best_s: float
    hops: int
    """Hops of Dijkstra's path before the attack (0 if unreachable)."""


def flow_cases(n_nodes: int, count: int, seed: int = 7,
               attack_fraction: float = ATTACK_FRACTION) -> Iterator[FlowCase]:
    """``count`` seeded flows on scenario.generate(n_nodes); each loses the top NIRM nodes
    (:func:`mavroute.importance.attack_targets`: static ranking, never its own source or
    destination), at least one."""
    rng = np.random.default_rng([seed, n_nodes])
    attack = max(1, round(attack_fraction * n_nodes))
    made = 0
    while made < count:
        scenario = generate(n_nodes, seed=int(rng.integers(2**31)))
        topo = scenario.topology()
        for _ in range(min(FLOWS_PER_SCENARIO, count - made)):
            s, d = (int(i) for i in rng.choice(n_nodes, size=2, replace=False))
            victims = attack_targets(topo, attack, protected={topo.ids[s], topo.ids[d]})
            attacked = scenario.topology(extra_attacked=victims).delay_s
            best = optimal_route(topo.delay_s, s, d)
            yield FlowCase(topo.delay_s, attacked, s, d, best.delay_s,
                           optimal_route(attacked, s, d).delay_s, best.hops or 0)
            made += 1


def _timed(*args, **kwargs):
    start = time.process_time()
    result = learn_route(*args, **kwargs)
    return result, (time.process_time() - start) * 1e3


def _gap(delay_s: float, best_s: float) -> float:
    return delay_s / best_s - 1.0


def optimality(n_nodes: int, count: int, params: LearnerParams = TUNED,
               algorithm: str = "sarsa-lambda", reward: str = "objective",
               seed: int = 7) -> dict:
    """Optimality and time of ``learn_route`` before and after the attack, and recovery.

    Returns
    -------
    dict
        Percentages of reachable flows within 1 % of Dijkstra (and exactly optimal), median
        and p90 times per flow, median episodes, and on the flows whose route the attack cut,
        warm-start versus cold-start episodes and ms.
    """
    gaps, gaps_after, wall_ms, cpu_ms, episodes = [], [], [], [], []
    warm_ep, warm_ms, cold_ep, cold_ms = [], [], [], []
    unreachable_ok = unreachable = 0
    for f in flow_cases(n_nodes, count, seed):
        before, cpu = _timed(f.delay_s, f.source, f.destination, algorithm, params,
                             reward=reward)
        if np.isfinite(f.best_s):
            gaps.append(_gap(before.delay_s, f.best_s))
            wall_ms.append(before.train_s * 1e3)
            cpu_ms.append(cpu)
            episodes.append(before.episodes)
        after, after_cpu = _timed(f.attacked_delay_s, f.source, f.destination, algorithm,
                                  params, warm_start=before.q_table, reward=reward)
        if not np.isfinite(f.attacked_best_s):
            unreachable += 1
            unreachable_ok += not after.reachable
            continue
        gaps_after.append(_gap(after.delay_s, f.attacked_best_s))
        cut = before.path is not None and not np.isfinite(
            path_delay_s(f.attacked_delay_s, before.path))
        if cut:
            cold, cold_cpu = _timed(f.attacked_delay_s, f.source, f.destination, algorithm,
                                    params, reward=reward)
            warm_ep.append(after.episodes)
            warm_ms.append(after_cpu)
            cold_ep.append(cold.episodes)
            cold_ms.append(cold_cpu)
    g, ga = np.array(gaps), np.array(gaps_after)
    med = lambda x: float(np.median(x)) if len(x) else float("nan")  # noqa: E731
    return {
        "N": n_nodes, "flows": count, "reachable": len(g), "reachable after": len(ga),
        "within 1 % before": 100 * float(np.mean(g <= 0.01)),
        "within 1 % after": 100 * float(np.mean(ga <= 0.01)),
        "exact": 100 * float(np.mean(np.r_[g, ga] <= 1e-9)),
        "worst gap %": 100 * float(max(g.max(), ga.max() if ga.size else 0.0)),
        "unreachable reported": f"{unreachable_ok}/{unreachable}",
        "median ms": med(wall_ms), "median cpu ms": med(cpu_ms),
        "p90 cpu ms": float(np.percentile(cpu_ms, 90)), "median episodes": med(episodes),
        "cut flows": len(warm_ep), "warm episodes": med(warm_ep), "warm cpu ms": med(warm_ms),
        "cold episodes": med(cold_ep), "cold cpu ms": med(cold_ms),
    }


CONVERGENCE_RUNS = (
    ("sarsa-lambda", "paper", PAPER), ("sarsa", "paper", PAPER),
    ("q-learning", "paper", PAPER), ("q-routing", "Boyan-Littman", Q_ROUTING),
    ("sarsa-lambda", "tuned", TUNED), ("sarsa", "tuned", TUNED),
    ("q-learning", "tuned", TUNED), ("q-routing", "tuned", TUNED),
)


def convergence(n_nodes: int, count: int, budget: int = 3000, seed: int = 7,
                runs=CONVERGENCE_RUNS) -> list[dict]:
    """Episodes until the greedy path settles on the optimum, on multi-hop flows only.

    One-hop flows are left out: a direct link is almost always optimal (the source's queue is
    paid on the first hop whatever it is) and any sensible initial Q finds it at once.
    """
    multi_hop = [f for f in flow_cases(n_nodes, 4 * count, seed) if f.hops >= 2][:count]
    table = []
    for algorithm, preset, params in runs:
        found, stop_episodes, start = [], [], time.process_time()
        for f in multi_hop:
            k, log = measure_convergence(f.delay_s, f.source, f.destination, algorithm, params,
                                         budget=budget)
            found.append(np.inf if k is None else k)
            stop_episodes.append(len(log.rewards))
        found = np.array(found)
        table.append({
            "N": n_nodes, "algorithm": algorithm, "preset": preset, "flows": len(found),
            "settled %": 100 * float(np.mean(np.isfinite(found))),
            "median episodes to optimal": float(np.median(found)),
            "mean (settled)": float(np.mean(found[np.isfinite(found)]))
            if np.isfinite(found).any() else float("nan"),
            "median episodes to stop": float(np.median(stop_episodes)),
            "cpu s": time.process_time() - start,
        })
    return table


def reward_comparison(n_nodes: int, count: int, seed: int = 7) -> list[dict]:
    """Objective reward versus the paper's literal (13), judged by objective (7)."""
    rows = []
    for reward in ("objective", "paper"):
        gaps = []
        for f in flow_cases(n_nodes, count, seed):
            if np.isfinite(f.best_s):
                res = learn_route(f.delay_s, f.source, f.destination, reward=reward)
                gaps.append(_gap(res.delay_s, f.best_s))
        g = np.array(gaps)
        rows.append({"N": n_nodes, "reward": reward, "flows": len(g),
                     "optimal %": 100 * float(np.mean(g <= 1e-9)),
                     "within 1 %": 100 * float(np.mean(g <= 0.01)),
                     "mean gap %": 100 * float(g.mean()), "worst gap %": 100 * float(g.max())})
    return rows


LEVERS = {
    "tuned": TUNED,
    "q_init zero": TUNED.with_(q_init="zero"),
    "certify off": TUNED.with_(certify=False),
    "lambda 0": TUNED.with_(lam=0.0),
    "lambda 0.5": TUNED.with_(lam=0.5),
    "lambda 0.9": TUNED.with_(lam=0.9),
    "alpha 0.5": TUNED.with_(alpha=0.5),
    "gamma 0.9": TUNED.with_(gamma=0.9),
    "epsilon 0.01": TUNED.with_(epsilon=0.01),
    "mask revisits": TUNED.with_(mask_revisits=True),
    "td_tol 1e-3": TUNED.with_(td_tol=1e-3),
}


def levers(n_nodes: int, count: int, seed: int = 7, names=None) -> list[dict]:
    """The tuned preset with one lever changed at a time."""
    rows = []
    for name in names or LEVERS:
        r = optimality(n_nodes, count, LEVERS[name], seed=seed)
        rows.append({"lever": name, **{k: r[k] for k in (
            "N", "within 1 % before", "within 1 % after", "exact", "worst gap %",
            "median cpu ms", "p90 cpu ms", "median episodes", "warm episodes",
            "cold episodes")}})
    return rows


def start(n_nodes: int, count: int, seed: int = 7) -> dict:
    """What the tuned learner knows before its first episode, and what its episodes change.

    Returns
    -------
    dict
        Of the reachable flows (and of the multi-hop ones), the percentage whose greedy path
        under the initial hop-bound Q is already Dijkstra-optimal; the percentage where Sarsa
        and Q-learning end with bit-identical Q-tables; the default learner's median episodes
        and mean repair episodes.
    """
    optimal_at_start, multi_hop, multi_hop_optimal, identical = 0, 0, 0, 0
    episodes, repairs = [], []
    cases = [f for f in flow_cases(n_nodes, count, seed) if np.isfinite(f.best_s)]
    for f in cases:
        mdp = RoutingMDP(f.delay_s, f.destination)
        path = greedy_path(starting_q(mdp, TUNED), f.source, f.destination)
        optimal = path is not None and path_delay_s(mdp.delay_s, path) <= f.best_s * (1 + 1e-9)
        optimal_at_start += optimal
        multi_hop += f.hops >= 2
        multi_hop_optimal += optimal and f.hops >= 2
        sarsa = learn_route(f.delay_s, f.source, f.destination, "sarsa")
        q_learning = learn_route(f.delay_s, f.source, f.destination, "q-learning")
        identical += np.array_equal(sarsa.q_table.values, q_learning.q_table.values)
        default = learn_route(f.delay_s, f.source, f.destination)
        episodes.append(default.episodes)
        repairs.append(default.repairs)
    share = lambda k, total: 100 * k / total if total else float("nan")  # noqa: E731
    return {"N": n_nodes, "flows": len(cases), "multi-hop": multi_hop,
            "optimal at start %": share(optimal_at_start, len(cases)),
            "multi-hop optimal at start %": share(multi_hop_optimal, multi_hop),
            "sarsa == q-learning Q %": share(identical, len(cases)),
            "median episodes": float(np.median(episodes)),
            "mean repairs": float(np.mean(repairs))}


def markdown(rows: list[dict]) -> str:
    """A list of dicts as a markdown table."""
    if not rows:
        return ""
    keys = list(rows[0])
    fmt = lambda v: f"{v:.2f}".rstrip("0").rstrip(".") if isinstance(v, float) else str(v)  # noqa: E731
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    lines += ["| " + " | ".join(fmt(r[k]) for k in keys) + " |" for r in rows]
    return "\n".join(lines)


SECTIONS = ("optimality", "convergence", "reward", "levers", "start")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m tools.bench.levers", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("sections", nargs="*", choices=SECTIONS, default=list(SECTIONS),
                        metavar="SECTION", help=f"any of {', '.join(SECTIONS)} (default: all)")
    parser.add_argument("--nodes", default="20,50,100,250")
    parser.add_argument("--flows", type=int, default=200, help="flows per N (optimality)")
    parser.add_argument("--convergence-flows", type=int, default=30)
    parser.add_argument("--convergence-nodes", default="20,100,250")
    parser.add_argument("--lever-nodes", default="20,250")
    parser.add_argument("--budget", type=int, default=3000)
    parser.add_argument("--seed", type=int, default=7)
    args = parser.parse_args(argv)
    nodes = [int(n) for n in args.nodes.split(",")]
    if "optimality" in args.sections:
        print("## Default Sarsa(lambda) vs Dijkstra, before/after a 4 % NIRM attack\n")
        print(markdown([optimality(n, args.flows, seed=args.seed) for n in nodes]), "\n",
              flush=True)
    if "convergence" in args.sections:
        print("## Episodes until the greedy path settles on the optimum (multi-hop flows)\n")
        rows = []
        for n in (int(x) for x in args.convergence_nodes.split(",")):
            rows += convergence(n, args.convergence_flows, args.budget, args.seed)
        print(markdown(rows), "\n", flush=True)
    if "reward" in args.sections:
        print("## Objective reward vs the paper's literal reward (13)\n")
        rows = []
        for n in nodes:
            rows += reward_comparison(n, args.flows, args.seed)
        print(markdown(rows), "\n", flush=True)
    if "levers" in args.sections:
        print("## Levers, one at a time from the tuned preset\n")
        rows = []
        for n in (int(x) for x in args.lever_nodes.split(",")):
            rows += levers(n, args.flows, args.seed)
        print(markdown(rows), "\n", flush=True)

    if "start" in args.sections:
        print("## What the tuned learner knows before its first episode\n")
        print(markdown([start(n, args.flows, args.seed) for n in nodes]), "\n", flush=True)


if __name__ == "__main__":
    main()
