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


def table(rows: list[Row]) -> str:
    """The results table in markdown."""
    lines = ["| benchmark | figure | target | pass | ratio (same run) |",
             "|---|---|---|---|---|"]
    for r in rows:
        cells = [r.name, r.figure, r.target, "pass" if r.passed else "**FAIL**", r.ratio]
        lines.append("| " + " | ".join(c.replace("|", "/") for c in cells) + " |")
    return "\n".join(lines)


def machine_table(info: dict) -> str:
    lines = ["| | |", "|---|---|"]
    lines += [f"| {k} | {v} |" for k, v in info.items()]
    return "\n".join(lines)


def results_markdown(info: dict, sections: list[Section], command: str,
                     wall_s: float, load_end: str) -> str:
    """The whole RESULTS.md."""
    rows = [r for s in sections for r in s.rows]
    failed = [r.name for r in rows if not r.passed]
    parts = [
        "# mavroute benchmarks\n",
        f"Written by `{command}` in {wall_s / 60:.1f} min "
        f"(load average at the end: {load_end}). Every figure below was measured in this "
        f"run; nothing is copied from an earlier one.\n",
        "## Machine\n", machine_table(info), "",
        "## Results\n", table(rows), "",
        f"{len(rows) - len(failed)} of {len(rows)} rows meet their target"
        + (f"; failing: {', '.join(failed)}." if failed else "."), "",
    ]
    for s in sections:
        if s.detail:
            parts += [f"## {s.name} ({s.seconds:.0f} s)\n", s.detail.strip(), ""]
    return "\n".join(parts)


def write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
