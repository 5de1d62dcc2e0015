"""``make bench BENCH_ARGS=--quick`` only checks that the benchmarks run: its rows are not
judged pass or FAIL, and its summary says so (tools/bench/report.py, tools/bench/cli.py)."""

from __future__ import annotations

import pytest

from tools.bench import cli
from tools.bench.report import NOT_JUDGED, Row, Section, results_markdown, summary, table

ROWS = [Row("fast", "1 ms", "< 2 ms", True, "x1"), Row("slow", "9 ms", "< 2 ms", False, "x9")]


def test_a_full_run_judges_every_row():
    text = table(ROWS)
    assert "| fast | 1 ms | < 2 ms | pass | x1 |" in text
    assert "| slow | 9 ms | < 2 ms | **FAIL** | x9 |" in text
    assert summary(ROWS) == "1 of 2 rows meets its target; failing: slow."


def test_a_quick_run_judges_no_row():
    text = table(ROWS, judged=False)
    assert "pass" not in text.split("\n", 2)[2] and "FAIL" not in text
    assert text.count(f"| {NOT_JUDGED} |") == 2
    assert "meet" not in summary(ROWS, judged=False)
    assert "not" in NOT_JUDGED and "--quick" in NOT_JUDGED


def test_quick_results_markdown_says_not_judged():
    md = results_markdown({"cpu": "test"}, [Section("Optimality", ROWS)], "bench --quick",
                          60.0, "0 0 0", judged=False)
    assert "FAIL" not in md and "rows meet" not in md
    assert summary(ROWS, judged=False) in md


@pytest.mark.parametrize("argv, judged", [(["--quick"], False), ([], True)])
def test_the_bench_command_judges_only_a_full_run(monkeypatch, capsys, tmp_path, argv, judged):
    monkeypatch.setattr(cli, "run", lambda plan, want, output_dir=None: [Section("Optimality", ROWS)])
    assert cli.main([*argv, "--output", str(tmp_path / "RESULTS.md")]) == 0
    out = capsys.readouterr().out
    assert ("**FAIL**" in out) is judged
    assert (NOT_JUDGED in out) is not judged
    assert ("rows meets its target" in out) is judged
    assert (NOT_JUDGED in (tmp_path / "RESULTS.md").read_text()) is not judged
