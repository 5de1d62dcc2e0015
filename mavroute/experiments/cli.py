"""``mavroute experiment NAME``: run one reproduction and print the files it wrote.

Registered in :data:`mavroute.cli.SUBCOMMANDS`. An unknown NAME is a usage error (exit 2).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from ..argtypes import positive_int, prepare_output_dir
from ..rl.mdp import REWARDS
from . import EXPERIMENTS, load
from ..text import plural
from .common import PRESET_CHOICES, RunConfig, presets_from_choice

DEFAULT_SEEDS = 10
DEFAULT_JOBS = os.cpu_count() or 1


def add_experiment(sub) -> None:
    p = sub.add_parser("experiment", help="reproduce a figure of the paper (CSV + PNG)",
                       description="Run one experiment over several seeds and write CSV "
                                   "tables and PNG plots. Progress goes to stderr; the written "
                                   "paths go to stdout.")
    p.add_argument("name", choices=list(EXPERIMENTS), metavar="NAME",
                   help=f"one of: {', '.join(EXPERIMENTS)}")
    p.add_argument("--out", type=Path, default=None, metavar="DIR",
                   help="output directory (default: out/NAME/)")
    p.add_argument("--seeds", type=positive_int, default=DEFAULT_SEEDS,
                   help=f"number of scenario seeds (default {DEFAULT_SEEDS})")
    p.add_argument("--preset", choices=PRESET_CHOICES, default="both",
                   help="learner parameters: the paper's, the project default, or both "
                        "(default both; ignored by robustness, which runs no learner)")
    p.add_argument("--reward", choices=REWARDS, default="objective",
                   help="objective charges every hop; paper is eq. (13) literally "
                        "(ignored by robustness)")
    p.add_argument("--jobs", type=positive_int, default=DEFAULT_JOBS,
                   help=f"worker processes (default {DEFAULT_JOBS}, the CPU count); the "
                        "results do not depend on it")
    p.add_argument("--quick", action="store_true",
                   help="small sizes, for smoke tests (seconds, not minutes)")
    p.set_defaults(run=run_experiment)


def run_experiment(args) -> int:
    config = RunConfig(name=args.name, out_dir=args.out or Path("out") / args.name,
                       seeds=args.seeds, presets=presets_from_choice(args.preset),
                       quick=args.quick, reward=args.reward, jobs=args.jobs)
    prepare_output_dir(config.out_dir)  # before the computation, not after it
    start = time.perf_counter()
    written = load(args.name).run(config)
    for path in written:
        print(path)
    print(f"mavroute experiment {args.name}: wrote {plural(len(written), 'file')} to "
          f"{config.out_dir} "
          f"in {time.perf_counter() - start:.1f} s", file=sys.stderr)
    return 0

