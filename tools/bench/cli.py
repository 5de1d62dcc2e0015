"""``python -m tools.bench``: run the benchmarks side by side, print the table, write RESULTS.md.

Benchmarks (``--only NAME``, repeatable), in the order of the table:

  optimality   default Sarsa(lambda) vs Dijkstra on >= 200 flows per N, before/after attack
  training     training time per flow and warm-start recovery at N = 250, vs Dijkstra
  noise        the headline recovery rows: a real `mavroute serve` under a swarm with GPS
               noise (5 cm, 1 m), asynchronous telemetry, queues that change and NIRM
               attacks at random times, each beside `--prepare 0` on the same trace
  recovery     notice -> recovered next hops of a real `mavroute serve` under the simulator
               (exact fixes, constant queues, attacks on relays after a settled swarm)
  flying       the same with the swarm flying at 10 m/s (the world moves between the jobs)
  ingest       GLOBAL_POSITION_INT/s through the service's UDP path vs pymavlink parse_buffer
  flood        notice -> ACK of a real `mavroute serve` under a junk flood and a 64 KB
               worst-case flood from one socket, against the same without a flood
  memory       the service's peak RSS at N = 250 with 10 flows (same session as recovery)
  convergence  episodes to the optimal path: every learner, paper and tuned parameters
  matched      episodes and hops (environment interactions) to the optimal path: every
               learner under matched settings (Boyan-Littman's, and the tuned preset),
               the paper's setting beside them
  dijkstra     the default learner's time per flow against Dijkstra on a graph built once
               per topology, and against optimal_route (which builds it per call)
  sinkhole     lying ROUTE_HOP_REPORTs (1, 2, 5 liars of 20; pull-in and push-away; model
               and online): the flows' excess delay over the same run without a liar, and
               how long a lie steers after it stops (docs/TRUST.md)
  startup      `mavroute --version`, `notice --help`, `flow --help`, `status --help` as
               fresh processes beside `python -c "import pymavlink.mavutil"`
  scale        learning time against N up to 2,000 UAVs beside Dijkstra (only with --only
               scale: it takes minutes; writes scale.csv and scale.png to --output-dir)

``--quick`` runs every benchmark with tiny counts (seconds, for the smoke test); its figures
are not results, so it writes no file unless ``--output`` is given.
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

from . import flood as flood_bench
from . import ingest as ingest_bench
from . import fair_recovery, learner, machine, matched, recovery
from . import scale as scale_bench
from . import sinkhole as sinkhole_bench
from . import startup as startup_bench
from .learner import progress
from .report import Section, results_markdown, summary, table, write

DEFAULT_NAMES = ("optimality", "training", "noise", "recovery", "flying", "ingest", "flood",
                 "memory", "convergence", "matched", "dijkstra", "sinkhole", "startup")
"""What runs without --only."""
NAMES = DEFAULT_NAMES + ("scale",)
SECTION_ORDER = ("Optimality", "Training time", "Recovery, as a swarm reports itself",
                 "Recovery latency", "Recovery, flying swarm",
                 "Ingest", "Flood", "Memory", "Convergence", "Matched convergence",
                 "Learner vs Dijkstra", "Sinkhole", "Start-up", "Scale")
DEFAULT_OUTPUT = Path(__file__).resolve().parent / "RESULTS.md"


@dataclass(frozen=True)
class Plan:
    """Counts and durations of one run."""

    optimality_nodes: tuple[int, ...] = (20, 50, 100, 250)
    flows: int = 200
    """Held-out flows per N (optimality, training)."""
    service_nodes: int = 250
    service_flows: int = 10
    trials: int = 100
    flying_trials: int = 60
    flying_speed_mps: float = 10.0
    noise_nodes: int = 40
    noise_flows: int = 10
    noise_trials: int = 40
    """Most attacks per session of the noise benchmark: the default service's session stops
    once 20 attacks recovered a cut flow, its ``--prepare 0`` twin makes as many attacks."""
    noise_conditions: tuple = fair_recovery.CONDITIONS
    ingest_nodes: int = 250
    paced_s: float = 10.0
    blast_s: float = 4.0
    baseline_s: float = 2.0
    flood_nodes: int = 100
    """UAVs at 10 Hz beside the flood (scaled to a 2-core machine)."""
    flood_trials: int = 20
    """Notices per flood phase."""
    convergence_nodes: tuple[int, ...] = (20, 100, 250)
    convergence_flows: int = 30
    budget: int = 3000
    matched_nodes: tuple[int, ...] = (20, 100, 250)
    matched_flows: int = 30
    dijkstra_nodes: tuple[int, ...] = (20, 100, 250)
    dijkstra_flows: int = 200
    sinkhole_seeds: int = 20
    sinkhole_liars: tuple[int, ...] = (1, 2, 5)
    startup_rounds: int = 11
    """Rounds of the start-up benchmark (each runs every command once)."""
    scale_nodes: tuple[int, ...] = (50, 100, 250, 500, 1000, 2000)
    scale_swarms: int = 3
    scale_flows: int = 10
    """Random connected flows per swarm (scale)."""
    seed: int = 7
    """Seed of the learner flows (tools.bench.levers' held-out seed)."""
    swarm_seed: int = 0


FULL = Plan()
QUICK = Plan(flows=20, service_nodes=20, service_flows=3, trials=3, flying_trials=3,
             noise_nodes=20, noise_flows=3, noise_trials=1,
             noise_conditions=fair_recovery.CONDITIONS[:1],
             paced_s=1.0, blast_s=1.5,
             baseline_s=0.2, flood_nodes=20, flood_trials=2, convergence_flows=1, budget=100, scale_nodes=(20, 50),
             matched_flows=1, dijkstra_flows=10,
             scale_swarms=1, scale_flows=2, startup_rounds=1, sinkhole_seeds=1,
             sinkhole_liars=(1,))


def parse_args(argv):
    p = argparse.ArgumentParser(prog="python -m tools.bench", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--only", action="append", choices=NAMES, metavar="NAME",
                   help=f"run only this benchmark (repeatable): {', '.join(NAMES)}")
    p.add_argument("--quick", action="store_true",
                   help="tiny counts: checks that every benchmark runs (not a result)")
    p.add_argument("--output", type=Path, default=None,
                   help=f"markdown file to write (default {DEFAULT_OUTPUT.name} here for a "
                        f"full run of every benchmark, none otherwise)")
    p.add_argument("--output-dir", type=Path, default=None,
                   help="directory for the scale benchmark's scale.csv and scale.png "
                        "(default: beside --output; a scale run without --quick writes beside "
                        "RESULTS.md here; a quick run without either writes none)")
    p.add_argument("--flows", type=int, help="held-out flows per N (default 200)")
    p.add_argument("--trials", type=int, help="attack trials of the recovery benchmark (100)")
    p.add_argument("--convergence-flows", type=int, help="multi-hop flows per N (30)")
    return p.parse_args(argv)


def plan_from(args) -> Plan:
    plan = QUICK if args.quick else FULL
    changes = {k: v for k, v in (("flows", args.flows), ("trials", args.trials),
                                 ("convergence_flows", args.convergence_flows))
               if v is not None}
    return replace(plan, **changes)


def run(plan: Plan, want: tuple[str, ...], output_dir: Path | None = None) -> list[Section]:
    """Run the wanted benchmarks (sharing sessions where two read one) in canonical order."""
    sections: list[Section] = []
    if {"optimality", "training"} & set(want):
        sections += learner.optimality_and_training(plan.optimality_nodes, plan.flows,
                                                    plan.seed, want=want)
    if "noise" in want:
        sections.append(fair_recovery.fair_recovery(plan.noise_nodes, plan.noise_flows,
                                                    plan.noise_trials, plan.swarm_seed,
                                                    plan.noise_conditions))
    flows = None
    if {"recovery", "memory"} & set(want):
        found, flows = recovery.recovery_and_memory(plan.service_nodes, plan.service_flows,
                                                    plan.trials, plan.swarm_seed, want=want)
        sections += found
    if "flying" in want:
        if flows is None:
            flows = recovery.choose_flows(plan.service_nodes, plan.service_flows,
                                          plan.swarm_seed)
        sections.append(recovery.flying(plan.service_nodes, flows, plan.flying_trials,
                                        plan.swarm_seed, plan.flying_speed_mps))
    if "ingest" in want:
        if flows is None or plan.ingest_nodes != plan.service_nodes:
            flows = recovery.choose_flows(plan.ingest_nodes, plan.service_flows,
                                          plan.swarm_seed)
        sections.append(ingest_bench.ingest(flows, plan.ingest_nodes, plan.paced_s,
                                            plan.blast_s, plan.baseline_s))
    if "flood" in want:
        sections.append(flood_bench.flood(plan.flood_nodes, plan.flood_trials))
    if "convergence" in want:
        sections.append(learner.convergence(plan.convergence_nodes, plan.convergence_flows,
                                            plan.budget, plan.seed))
    if "matched" in want:
        sections.append(matched.matched(plan.matched_nodes, plan.matched_flows, plan.budget,
                                        plan.seed))
    if "dijkstra" in want:
        sections.append(matched.dijkstra(plan.dijkstra_nodes, plan.dijkstra_flows, plan.seed))
    if "sinkhole" in want:
        sections.append(sinkhole_bench.sinkhole(plan.sinkhole_seeds, plan.sinkhole_liars))
    if "startup" in want:
        sections.append(startup_bench.startup(plan.startup_rounds))
    if "scale" in want:
        sections.append(scale_bench.scale(plan.scale_nodes, plan.scale_swarms,
                                          plan.scale_flows, plan.seed, output_dir))
    return sorted(sections, key=lambda s: SECTION_ORDER.index(s.name))


def main(argv=None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    want = tuple(args.only or DEFAULT_NAMES)
    plan = plan_from(args)
    info = machine.describe()
    command = "python -m tools.bench" + "".join(f" {shlex.quote(a)}" for a in (
        sys.argv[1:] if argv is None else argv))
    progress(f"{', '.join(want)}{' (quick)' if args.quick else ''}; load average "
             f"{info['load average at start']}")
    start = time.monotonic()
    output = args.output
    if output is None and not args.quick and want == DEFAULT_NAMES:
        output = DEFAULT_OUTPUT
    output_dir = args.output_dir
    if output_dir is None and "scale" in want and not args.quick:
        output_dir = (output or DEFAULT_OUTPUT).parent
    elif output_dir is None and output is not None:
        output_dir = output.parent
    sections = run(plan, want, output_dir)
    wall_s = time.monotonic() - start
    load_end = "%.2f %.2f %.2f" % machine.load_average()
    rows = [r for s in sections for r in s.rows]
    judged = not args.quick  # tiny counts show that a benchmark runs, not what it achieves
    print(table(rows, judged))
    print(f"\n{summary(rows, judged).rstrip('.')}; {wall_s / 60:.1f} min; load average "
          f"{info['load average at start']} at the start, "
          f"{load_end} at the end")
    if output is not None:
        write(output, results_markdown(info, sections, command, wall_s, load_end, judged))
        progress(f"wrote {output}")
    return 0
