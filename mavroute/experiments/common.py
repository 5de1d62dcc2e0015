"""What every experiment shares: its run settings, seeded flows, CSV files and plots.

An experiment is a module with a ``NAME``, a one-line ``DESCRIPTION`` and a
``run(config: RunConfig) -> list[Path]`` that writes its CSV and PNG files under
``config.out_dir`` and returns their paths. Figures are drawn on matplotlib's Agg canvas
directly (no pyplot, no global backend state), so experiments run headless and in tests.
"""

from __future__ import annotations

import csv
import multiprocessing
import sys
from concurrent.futures import ProcessPoolExecutor, as_completed
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.sparse.csgraph import connected_components
from tqdm import tqdm

PRESET_CHOICES = ("paper", "default", "both")
"""``--preset``: the paper's learner parameters, the project's default, or both side by side."""


@dataclass(frozen=True, slots=True)
class RunConfig:
    """Settings every experiment takes from the command line.

    ``presets`` is a tuple of ``"paper"`` and/or ``"default"``; ``seeds`` is the number of
    scenario seeds (0..seeds-1); ``quick`` selects the small sizes the smoke tests use.
    """

    name: str
    out_dir: Path
    seeds: int
    presets: tuple[str, ...] = ("paper", "default")
    quick: bool = False
    reward: str = "objective"
    """The learners' reward (:data:`mavroute.rl.REWARDS`): every hop charged, or eq. (13)."""
    jobs: int = 1
    """Worker processes for :func:`parallel_map`; results do not depend on it."""

    def path(self, filename: str) -> Path:
        """``out_dir / filename``, creating ``out_dir`` on first use."""
        self.out_dir.mkdir(parents=True, exist_ok=True)
        return self.out_dir / filename


def presets_from_choice(choice: str) -> tuple[str, ...]:
    """``"both"`` -> ("paper", "default"); a single name -> that name alone."""
    if choice not in PRESET_CHOICES:
        raise ValueError(f"preset must be one of {PRESET_CHOICES}, got {choice!r}")
    return ("paper", "default") if choice == "both" else (choice,)


def progress(iterable: Iterable, total: int | None = None, desc: str = ""):
    """A tqdm progress bar on stderr, so stdout keeps only the list of written files."""
    return tqdm(iterable, total=total, desc=desc, file=sys.stderr, dynamic_ncols=True,
                leave=False)


def parallel_map(fn: Callable, tasks: Sequence, jobs: int = 1, desc: str = "") -> list:
    """``[fn(*task) for task in tasks]`` with a progress bar, on ``jobs`` processes.

    Every task seeds its own generators, so the result is the same for any ``jobs``; the order
    of ``tasks`` is kept. ``fn`` must be a module-level function (it is pickled).
    """
    if jobs <= 1 or len(tasks) <= 1:
        return [fn(*task) for task in progress(tasks, total=len(tasks), desc=desc)]
    context = multiprocessing.get_context("fork" if sys.platform == "linux" else "spawn")
    with ProcessPoolExecutor(max_workers=jobs, mp_context=context) as pool:
        futures = [pool.submit(fn, *task) for task in tasks]
        for _ in progress(as_completed(futures), total=len(futures), desc=desc):
            pass
        return [f.result() for f in futures]


# --- flows -------------------------------------------------------------------------------

def components(links: np.ndarray) -> np.ndarray:
    """Connected-component label of every node of a symmetric (n, n) link matrix.

    Links are undirected, so two nodes can exchange packets exactly when their labels match.
    An attacked node (no links) is a component of its own.
    """
    _, labels = connected_components(links, directed=False)
    return labels


def random_flows(links: np.ndarray, count: int, rng: np.random.Generator,
                 ) -> list[tuple[int, int]]:
    """``count`` random (source, destination) index pairs, each connected in ``links``.

    Pairs are drawn uniformly from all ordered pairs of distinct nodes with a path between
    them (with replacement), the paper's "source and destination drawn at random" restricted
    to flows that can be routed before any attack. Returns fewer pairs only when none exist.
    """
    labels = components(links)
    n = len(labels)
    connected = [(s, d) for s in range(n) for d in range(n) if s != d and labels[s] == labels[d]]
    if not connected:
        return []
    picks = rng.integers(0, len(connected), size=count)
    return [connected[int(k)] for k in picks]


# --- tables ------------------------------------------------------------------------------

def write_csv(path: Path, rows: Sequence[dict], columns: Sequence[str]) -> Path:
    """Write ``rows`` (dicts) with exactly ``columns``, in that order; floats keep 6 digits."""
    def cell(value):
        if isinstance(value, (float, np.floating)):
            return f"{float(value):.6g}"
        return value

    with path.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(columns)
        for row in rows:
            writer.writerow([cell(row[c]) for c in columns])
    return path


STATS = ("mean", "std", "n")


def summarise(rows: Sequence[dict], by: Sequence[str], values: Sequence[str],
              stats: Sequence[str] = STATS) -> list[dict]:
    """Statistics of each ``values`` column per group of ``by``, as ``<value>_<stat>``.

    ``stats`` picks from mean, std (population), max and n (the count). NaN entries (a
    quantity that does not exist for that row, such as the delay of an unreachable flow) are
    left out; a group with none left gets NaN. Groups keep the order in which they first
    appear.
    """
    reducers = {"mean": np.mean, "std": np.std, "max": np.max, "min": np.min}
    groups: dict[tuple, list[dict]] = {}
    for row in rows:
        groups.setdefault(tuple(row[k] for k in by), []).append(row)
    out = []
    for key, members in groups.items():
        summary = dict(zip(by, key))
        for v in values:
            x = np.array([m[v] for m in members], dtype=float)
            x = x[~np.isnan(x)]
            for stat in stats:
                if stat == "n":
                    summary[f"{v}_n"] = int(x.size)
                else:
                    summary[f"{v}_{stat}"] = float(reducers[stat](x)) if x.size else float("nan")
        out.append(summary)
    return out


def summary_columns(by: Sequence[str], values: Sequence[str],
                    stats: Sequence[str] = STATS) -> list[str]:
    """The column names :func:`summarise` produces, in order."""
    return [*by, *(f"{v}_{stat}" for v in values for stat in stats)]


# --- figures -----------------------------------------------------------------------------

def new_figure(rows: int, cols: int, width_in: float = 5.0, height_in: float = 3.6):
    """A figure with a ``rows`` x ``cols`` grid of axes on an Agg canvas."""
    # Imported here: matplotlib costs ~0.4 s, and every `mavroute` command loads this module.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in * cols, height_in * rows), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(rows, cols, squeeze=False)
    return fig, axes


def plot_band(ax, x, mean, std, label: str, **style) -> None:
    """A mean curve with a shaded mean +/- 1 standard deviation band."""
    x, mean, std = (np.asarray(a, dtype=float) for a in (x, mean, std))
    (line,) = ax.plot(x, mean, label=label, **style)
    ax.fill_between(x, mean - std, mean + std, color=line.get_color(), alpha=0.2, linewidth=0)


def save_figure(fig, path: Path) -> Path:
    """Write ``fig`` as a PNG."""
    fig.savefig(path, dpi=110)
    return path


def series(summary: Sequence[dict], x: str, y: str, where: Callable[[dict], bool]):
    """(x, mean, std) arrays of column ``y`` against ``x`` for the summary rows ``where`` keeps,
    sorted by x."""
    picked = sorted((r for r in summary if where(r)), key=lambda r: r[x])
    return (np.array([r[x] for r in picked], dtype=float),
            np.array([r[f"{y}_mean"] for r in picked], dtype=float),
            np.array([r[f"{y}_std"] for r in picked], dtype=float))
