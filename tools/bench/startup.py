"""Start-up: how long ``mavroute --version`` and the operator's commands take before they act.

An operator's ``mavroute notice`` in an emergency should not wait for the learner to load.
Each command runs as a fresh process, as a user runs it, beside the baseline
``python -c "import pymavlink.mavutil"`` (what any MAVLink tool pays): one round runs every
command once in a shuffled order, so load on the machine falls on all of them alike. A row
is the median wall time over the rounds and its ratio to the baseline's median; the target
is at most :data:`TARGET_RATIO` times the baseline. The peak RSS of each process (from
``wait4``) is in the detail.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

from .learner import progress
from .machine import REPO
from .report import Row, Section, fmt

TARGET_RATIO = 1.5
"""A command may take at most this many times the baseline's start-up."""
BASELINE = ("import pymavlink.mavutil", [sys.executable, "-c", "import pymavlink.mavutil"])
COMMANDS = ("--version", "notice --help", "flow --help", "status --help")
"""Commands of the rows; each must load no learner, no networkx and no scipy."""
HEAVY = ("serve --help",)
"""Commands measured for the detail only: ``serve`` needs the service's modules."""


def mavroute_command() -> list[str]:
    """The ``mavroute`` console script beside this Python, else ``python -m mavroute``."""
    script = Path(sys.executable).parent / "mavroute"
    if script.exists():
        return [str(script)]
    found = shutil.which("mavroute")
    return [found] if found else [sys.executable, "-m", "mavroute"]


LAUNCHER = r"""
import json, os, sys, time
for line in sys.stdin:
    argv, cwd, env = json.loads(line)
    start = time.perf_counter()
    pid = os.fork()
    if pid == 0:
        try:
            os.chdir(cwd)
            null = os.open(os.devnull, os.O_WRONLY)
            os.dup2(null, 1)
            os.execve(argv[0], argv, env)
        finally:
            os._exit(127)
    _, status, usage = os.wait4(pid, 0)
    wall_s = time.perf_counter() - start
    print(json.dumps([wall_s, usage.ru_maxrss, os.waitstatus_to_exitcode(status)]), flush=True)
"""
"""Runs each command of :func:`startup`: a small Python (no site) that forks it, so that
a command's peak RSS is its own, not this process's (Linux keeps the high-water mark of the
memory a process had before its exec)."""


class Launcher:
    """A :data:`LAUNCHER` process: :meth:`run` times one command in it."""

    def __init__(self):
        self.proc = subprocess.Popen([sys.executable, "-I", "-S", "-c", LAUNCHER],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)

    def run(self, argv: list[str]) -> tuple[float, float]:
        """Wall seconds and peak RSS (MiB) of one run of ``argv`` from this repository.

        Raises RuntimeError if it does not exit 0.
        """
        env = dict(os.environ, PYTHONPATH=str(REPO))
        self.proc.stdin.write(json.dumps([argv, str(REPO), env]) + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError("the launcher of the start-up benchmark exited")
        wall_s, max_rss_kib, status = json.loads(line)
        if status != 0:
            raise RuntimeError(f"{' '.join(argv)} exited {status}")
        return wall_s, max_rss_kib / 1024

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait(timeout=10)


def startup(rounds: int, seed: int = 0) -> Section:
    """Every command of :data:`COMMANDS` and :data:`HEAVY` beside the baseline, ``rounds``
    times each in shuffled order."""
    t0 = time.monotonic()
    mavroute = mavroute_command()
    cases = {BASELINE[0]: BASELINE[1]}
    cases.update({f"mavroute {c}": mavroute + c.split() for c in COMMANDS + HEAVY})
    walls = {name: [] for name in cases}
    rss = {name: [] for name in cases}
    order = list(cases)
    rng = random.Random(seed)
    progress(f"startup: {len(cases)} commands x {rounds} rounds")
    launcher = Launcher()
    try:
        for _ in range(rounds):
            rng.shuffle(order)
            for name in order:
                wall_s, mib = launcher.run(cases[name])
                walls[name].append(wall_s)
                rss[name].append(mib)
    finally:
        launcher.close()
    base_s = statistics.median(walls[BASELINE[0]])
    rows, lines = [], [
        f"Median of {rounds} rounds, each running every command once in a shuffled order, "
        f"as `{' '.join(Path(a).name for a in mavroute)}` from this checkout.\n",
        "| command | median wall (ms) | min (ms) | max (ms) | ratio to baseline | "
        "peak RSS (MiB) |", "|---|---|---|---|---|---|"]
    for name in cases:
        median_s = statistics.median(walls[name])
        ratio = median_s / base_s
        lines.append(f"| `{name}` | {fmt(median_s * 1e3)} | {fmt(min(walls[name]) * 1e3)} | "
                     f"{fmt(max(walls[name]) * 1e3)} | {ratio:.2f}x | "
                     f"{fmt(statistics.median(rss[name]))} |")
        if name.removeprefix("mavroute ") in COMMANDS:
            rows.append(Row(f"startup {name}", f"{fmt(median_s * 1e3)} ms",
                            f"<= {TARGET_RATIO:g}x the baseline", ratio <= TARGET_RATIO,
                            f"{ratio:.2f}x `python -c \"{BASELINE[0]}\"` "
                            f"({fmt(base_s * 1e3)} ms)"))
    lines.append(f"\n`serve --help` is not judged: the service's flags need its modules "
                 f"(its start is paid once, not in an emergency).")
    return Section("Start-up", rows, "\n".join(lines), time.monotonic() - t0)
