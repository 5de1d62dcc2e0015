"""``python -m tools.bench --quick`` runs every benchmark and writes every row.

Benchmarks are not tests: the quick run's figures are not checked against their targets
(tiny counts on a shared machine), only that each benchmark runs end to end and reports.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = [pytest.mark.loopback, pytest.mark.slow]

REPO = Path(__file__).resolve().parents[1]
TIMEOUT_S = 300  # the quick run of every benchmark (sinkhole ~40 s) on a loaded 2-core machine
ROWS = ("optimality N=20", "optimality N=50", "optimality N=100", "optimality N=250",
        "training N=250", "warm recovery N=250",
        "recovery N=20, 3 flows, flying 5 m/s, 1 m GPS noise, 1-UAV attacks",
        "recovery N=20, 3 flows, flying 5 m/s, 1 m GPS noise, 1-UAV attacks, --prepare 0",
        "recovery N=20, 3 flows",
        "recovery N=20, 3 flows, --prepare 0",
        "recovery N=20, 3 flows, flying 10 m/s",
        "ingest at 2,500/s", "ingest flat out", "ingest / parse_buffer", "ingest 64 KB worst case",
        "flood none, N=20", "flood junk, N=20",
        "flood 64 KB worst case, N=20", "memory N=20, 3 flows",
        "convergence N=20", "convergence N=100", "convergence N=250",
        "matched convergence N=20", "matched convergence N=100", "matched convergence N=250",
        "learner vs Dijkstra N=20", "learner vs Dijkstra N=100", "learner vs Dijkstra N=250",
        "sinkhole model", "sinkhole online",
        "startup mavroute --version", "startup mavroute notice --help",
        "startup mavroute flow --help", "startup mavroute status --help")


def test_quick_bench_runs_every_benchmark_and_writes_every_row(tmp_path):
    output = tmp_path / "RESULTS.md"
    run = subprocess.run([sys.executable, "-m", "tools.bench", "--quick", "--output",
                          str(output)], cwd=REPO, capture_output=True, text=True,
                         timeout=TIMEOUT_S)
    assert run.returncode == 0, run.stderr[-3000:]
    table = [line for line in run.stdout.splitlines() if line.startswith("| ")][1:]
    assert [line.split(" | ")[0][2:] for line in table] == list(ROWS)
    for line in table:
        cells = [c.strip() for c in line.strip("|").split(" | ")]
        assert len(cells) == 5 and cells[3] == "not judged (--quick)" and cells[4], line
    text = output.read_text()
    assert "none is judged against its target" in run.stdout
    assert "## Machine" in text and "load average at start" in text and "pymavlink" in text
    assert all(f"| {name} |" in text for name in ROWS)
