"""Rows of the results table, and RESULTS.md: the machine, the table, then each section's detail.

Every row says what was measured (``figure``), what the issue asks (``target``), whether the
figure meets it, and a ratio to a baseline measured side by side in the same run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class Row:
    """One line of the results table."""

    name: str
    """Which figure, e.g. ``optimality N=250``."""
    figure: str
    target: str
    passed: bool
    ratio: str
    """A ratio to a baseline measured in the same run, with what it divides by."""


@dataclass
class Section:
    """What one benchmark returns: its rows and a markdown detail for RESULTS.md."""

    name: str
    rows: list[Row]
    detail: str = ""
    seconds: float = 0.0
    """Wall time the benchmark took."""


def percentiles_ms(values_s, qs=(50, 90, 99)) -> dict[str, float]:
    """``{"p50": ms, ..., "max": ms}`` of durations in seconds (linear interpolation)."""
    a = np.asarray(values_s, dtype=float) * 1e3
    if a.size == 0:
        return {f"p{q}": math.nan for q in qs} | {"max": math.nan}
    out = {f"p{q}": float(np.percentile(a, q)) for q in qs}
    out["max"] = float(a.max())
    return out


def fmt(value: float, digits: int = 3) -> str:
    """A number with ``digits`` significant digits, thousands separated when large."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "n/a"
    if math.isinf(value):
        return "inf"
    if abs(value) >= 10 ** digits:
        return f"{value:,.0f}"
    return f"{value:.{digits}g}"


NOT_JUDGED = "not judged (--quick)"
"""The pass cell of a ``--quick`` row: tiny counts only show that a benchmark runs."""


def verdict(row: Row, judged: bool = True) -> str:
    """The pass cell: ``pass``, ``**FAIL**``, or :data:`NOT_JUDGED` when not judged."""
    if not judged:
        return NOT_JUDGED
    return "pass" if row.passed else "**FAIL**"


def summary(rows: list[Row], judged: bool = True) -> str:
    """The sentence under the table: how many rows meet their target, or that none is judged.

    Examples
    --------
    >>> rows = [Row("a", "1", "< 2", True, ""), Row("b", "3", "< 2", False, "")]
    >>> summary(rows)
    '1 of 2 rows meets its target; failing: b.'
    >>> summary(rows, judged=False)
    '2 rows ran; none is judged against its target (--quick runs tiny counts)'
    """
    if not judged:
        return (f"{len(rows)} {'row' if len(rows) == 1 else 'rows'} ran; none is judged "
                f"against its target (--quick runs tiny counts)")
    failed = [r.name for r in rows if not r.passed]
    meet = "meets its" if len(rows) - len(failed) == 1 else "meet their"
    return (f"{len(rows) - len(failed)} of {len(rows)} "
            f"{'row' if len(rows) == 1 else 'rows'} {meet} target"
            + (f"; failing: {', '.join(failed)}." if failed else "."))


def table(rows: list[Row], judged: bool = True) -> str:
    """The results table in markdown; with ``judged`` False the pass column says so."""
    lines = ["| benchmark | figure | target | pass | ratio (same run) |",
             "|---|---|---|---|---|"]
    for r in rows:
        cells = [r.name, r.figure, r.target, verdict(r, judged), r.ratio]
        lines.append("| " + " | ".join(c.replace("|", "/") for c in cells) + " |")
    return "\n".join(lines)


def machine_table(info: dict) -> str:
    lines = ["| | |", "|---|---|"]
    lines += [f"| {k} | {v} |" for k, v in info.items()]
    return "\n".join(lines)


def results_markdown(info: dict, sections: list[Section], command: str,
                     wall_s: float, load_end: str, judged: bool = True) -> str:
    """The whole RESULTS.md (``judged`` False for a ``--quick`` run)."""
    rows = [r for s in sections for r in s.rows]
    parts = [
        "# mavroute benchmarks\n",
        f"Written by `{command}` in {wall_s / 60:.1f} min "
        f"(load average at the end: {load_end}). Every figure below was measured in this "
        f"run; nothing is copied from an earlier one.\n",
        "## Machine\n", machine_table(info), "",
        "## Results\n", table(rows, judged), "",
        summary(rows, judged), "",
    ]
    for s in sections:
        if s.detail:
            parts += [f"## {s.name} ({s.seconds:.0f} s)\n", s.detail.strip(), ""]
    return "\n".join(parts)


def write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
