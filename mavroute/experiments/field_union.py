"""The field experiment's tables from the journals of several runs of subsets, as one run.

A 20-seed comparison of the whole grid does not fit a shared machine; runs of a few modes
and conditions each (``mavroute experiment field --modes ... --conditions ...``) do. This
reads their journals (``DIR/tasks.jsonl``) and writes what one run of their union would:

    python -m mavroute.experiments.field_union OUT_DIR RUN_DIR [RUN_DIR ...]

``field.md``, ``field.csv``, ``field_summary.csv`` and ``field.png`` in ``OUT_DIR``; modes
and conditions in :data:`~mavroute.experiments.field.MODES` and grid order. A cell no run
measured is left empty; the paired differences use the seeds both modes ran.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from . import field
from .common import summary_columns, write_csv
from .sweep import JOURNAL_NAME


def rows_of(run_dirs) -> list[dict]:
    """Every finished row in the journals of ``run_dirs`` (a task run twice counts once)."""
    rows = {}
    for run_dir in run_dirs:
        path = Path(run_dir) / JOURNAL_NAME
        if not path.exists():
            raise FileNotFoundError(f"{path}: no journal (not a field run's --out?)")
        for line in path.read_text().splitlines():
            entry = json.loads(line)
            result = entry.get("result")
            if isinstance(result, dict) and "mode" in result:
                rows[entry["key"]] = result
    return list(rows.values())


def write(out_dir, rows: list[dict]) -> list[Path]:
    """The four files of :func:`mavroute.experiments.field.run` for ``rows``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    modes = [m for m in field.MODES if any(r["mode"] == m for r in rows)]
    grid = [c for c in field.FULL_GRID if any(field.condition_of(r) == c for r in rows)]
    place = {(m, c): i for i, (c, m) in enumerate((c, m) for c in grid for m in modes)}
    rows = sorted(rows, key=lambda r: (place[r["mode"], field.condition_of(r)], r["seed"]))
    summary = field.summarise_t(rows)
    table = out / f"{field.NAME}.md"
    table.write_text(field.markdown(summary, grid, modes, rows))
    return [write_csv(out / f"{field.NAME}.csv", rows, field.COLUMNS),
            write_csv(out / f"{field.NAME}_summary.csv", summary,
                      summary_columns(field.KEYS, field.VALUES, field.STATS)),
            table, field.plot(summary, modes, out / f"{field.NAME}.png")]


def main(argv=None) -> int:
    args = sys.argv[1:] if argv is None else list(argv)
    if len(args) < 2:
        print(__doc__.strip().splitlines()[4].strip(), file=sys.stderr)
        return 2
    for path in write(args[0], rows_of(args[1:])):
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
