"""``mavroute experiment NAME``: run one reproduction and print the files it wrote.

Registered in :data:`mavroute.cli.COMMANDS`. An unknown NAME is a usage error (exit 2).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from ..argtypes import (UsageError, non_negative_float, positive_float, positive_int,
                        prepare_output_dir)
from ..rl.config import TRACES
from ..rl.mdp import REWARDS
from . import EXPERIMENTS, load
from ..text import plural
from .common import PRESET_CHOICES, RunConfig, presets_from_choice
from .learners import ATTACKS
from .sweep import JOURNAL_NAME

DEFAULT_SEEDS = 10
DEFAULT_JOBS = os.cpu_count() or 1


def add_experiment(sub) -> None:
    p = sub.add_parser("experiment",
                       description="Run one experiment over several seeds and write CSV "
                                   "tables and PNG plots. Progress goes to stderr; the written "
                                   "paths go to stdout.")
    p.add_argument("name", choices=list(EXPERIMENTS), metavar="NAME",
                   help=f"one of: {', '.join(EXPERIMENTS)}")
    p.add_argument("--out", type=Path, default=None, metavar="DIR",
                   help="output directory (default: out/NAME/)")
    p.add_argument("--seeds", type=positive_int, default=None,
                   help=f"number of scenario seeds (default {DEFAULT_SEEDS}; field: 3)")
    p.add_argument("--preset", choices=PRESET_CHOICES, default="both",
                   help="learner parameters: the paper's, the project default, or both "
                        "(default both; ignored by robustness, which runs no learner)")
    p.add_argument("--reward", choices=REWARDS, default="objective",
                   help="objective charges every hop; paper is eq. (13) literally "
                        "(ignored by robustness)")
    p.add_argument("--jobs", type=positive_int, default=DEFAULT_JOBS,
                   help=f"local worker processes (default {DEFAULT_JOBS}, the CPU count); the "
                        "results do not depend on it")
    p.add_argument("--workers", type=positive_int, default=0, metavar="N",
                   help="run the tasks on a Dask LocalCluster of N processes on 127.0.0.1 "
                        "(needs the 'sweep' extra; replaces --jobs)")
    p.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                   help="run the tasks on an existing Dask cluster (needs the 'sweep' extra)")
    p.add_argument("--fresh", action="store_true",
                   help="delete the journal of finished tasks under --out first, so every "
                        "task runs again (by default a rerun resumes where the last one stopped)")
    p.add_argument("--quick", action="store_true",
                   help="small sizes, for smoke tests (seconds, not minutes)")
    v = p.add_argument_group("variants (the paper's open readings; see "
                             "docs/RESULTS-experiments.md)")
    v.add_argument("--attack", choices=ATTACKS, default=None,
                   help="nirm: the swarm's top NIRM UAVs (default); relays: the top NIRM among "
                        "the relays of the flow's Dijkstra path (learner experiments)")
    v.add_argument("--density", choices=("paper", "constant"), default=None,
                   help="constant: the square grows with N, the mean degree stays that of "
                        "N = 20 in 1 km^2 (delay-nodes, hops)")
    v.add_argument("--queues", choices=("paper", "grow"), default=None,
                   help="grow: eta uniform in 1..ceil(5 N / 20) (delay-nodes, hops)")
    v.add_argument("--budget", type=positive_int, default=None, metavar="EPISODES",
                   help="a fixed number of episodes per phase instead of the stopping rule "
                        "(delay-nodes, hops)")
    v.add_argument("--epsilon", type=non_negative_float, default=None,
                   help="override the preset's exploration probability, eq. (22)")
    v.add_argument("--gamma", type=positive_float, default=None,
                   help="override the preset's discount gamma")
    v.add_argument("--traces", choices=TRACES, default=None,
                   help="Sarsa(lambda)'s eligibility trace: accumulating, E += 1 (eq. (20), "
                        "the paper's and both presets'), or replacing, E = 1 (Singh and "
                        "Sutton 1996)")
    v.add_argument("--t-max-us", type=positive_float, default=None, metavar="US",
                   help="the per-hop bound (7b): remove links with T_ij > US microseconds "
                        "(delay-nodes, hops)")
    v.add_argument("--nodes", type=node_sizes, default=None, metavar="N,N,...",
                   help="swarm sizes of delay-nodes (every preset; past 254 in memory)")
    v.add_argument("--flows", type=positive_int, default=None, metavar="K",
                   help="flows per swarm in delay-nodes")
    v.add_argument("--full", action="store_true", default=None,
                   help="field: the full grid of conditions (default: a small one)")
    v.add_argument("--modes", default=None, metavar="M,M,...",
                   help="field: run only these routing modes")
    v.add_argument("--conditions", default=None, metavar="C,C,...",
                   help="field: run only these conditions, by their labels in field.md "
                        "(base, speed 0 m/s, load light, loss off, attack static, ...)")
    v.add_argument("--route-wait", type=non_negative_float, default=None, metavar="S",
                   help="field: how long every UAV keeps a packet it was forwarded and has no "
                        "usable next hop for, in seconds (default 1; 0 drops at once)")
    p.set_defaults(run=run_experiment)


VARIANT_FLAGS = ("attack", "density", "queues", "budget", "epsilon", "gamma", "traces",
                 "t_max_us", "nodes", "flows", "full", "modes", "conditions", "route_wait")
"""The variant flags, as :attr:`RunConfig.variant` keys; a flag left out, or given its
default reading ("paper", or "accumulating" traces), is not recorded."""
DEFAULT_READINGS = ("paper", "accumulating")


def node_sizes(text: str) -> tuple[int, ...]:
    """``"10,20,1000"`` -> (10, 20, 1000): swarm sizes of at least 2 UAVs."""
    try:
        sizes = tuple(int(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}")
    if not sizes or min(sizes) < 2:
        raise argparse.ArgumentTypeError(f"every size must be >= 2, got {text!r}")
    return sizes


def run_experiment(args) -> int:
    variant = {}
    for name in VARIANT_FLAGS:
        value = getattr(args, name, None)
        if value is not None and value not in DEFAULT_READINGS:
            variant[name] = list(value) if isinstance(value, tuple) else value
    if variant.get("epsilon") is not None and variant["epsilon"] > 1:
        raise UsageError(f"--epsilon must be in [0, 1], got {variant['epsilon']}")
    if args.gamma is not None and args.gamma > 1:
        raise UsageError(f"--gamma must be in (0, 1], got {args.gamma}")
    if args.workers and args.scheduler:
        raise UsageError("give --workers or --scheduler, not both")
    out_dir = args.out or Path("out") / args.name
    prepare_output_dir(out_dir)  # before the computation, not after it
    seeds = args.seeds or getattr(load(args.name), "DEFAULT_SEEDS", DEFAULT_SEEDS)
    config = RunConfig(name=args.name, out_dir=out_dir,
                       seeds=seeds, presets=presets_from_choice(args.preset),
                       quick=args.quick, reward=args.reward, jobs=args.jobs,
                       workers=args.workers or 0, scheduler=args.scheduler, variant=variant)
    if args.fresh:
        config.path(JOURNAL_NAME).unlink(missing_ok=True)
    start = time.perf_counter()
    written = load(args.name).run(config)
    for path in written:
        print(path)
    print(f"mavroute experiment {args.name}: wrote {plural(len(written), 'file')} to "
          f"{config.out_dir} "
          f"in {time.perf_counter() - start:.1f} s", file=sys.stderr)
    return 0

