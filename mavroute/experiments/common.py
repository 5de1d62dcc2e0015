"""What every experiment shares: its run settings, seeded flows, CSV files and plots.

An experiment is a module with a ``NAME``, a one-line ``DESCRIPTION`` and a
``run(config: RunConfig) -> list[Path]`` that writes its CSV and PNG files under
``config.out_dir`` and returns their paths. Figures are drawn on matplotlib's Agg canvas
directly (no pyplot, no global backend state), so experiments run headless and in tests.
"""

from __future__ import annotations

import csv
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import stats as scipy_stats
from scipy.sparse.csgraph import connected_components

from .sweep import JOURNAL_NAME, Backend, run_tasks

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
    """Local worker processes (``--jobs``); results do not depend on it."""
    workers: int = 0
    """Dask LocalCluster worker processes (``--workers``); 0: no Dask."""
    scheduler: str | None = None
    """An existing Dask scheduler's address (``--scheduler``)."""
    variant: dict = field(default_factory=dict)
    """The experiment's variant flags (the paper's open readings), by name; empty: none."""

    def path(self, filename: str) -> Path:
        """``out_dir / filename``, creating ``out_dir`` on first use."""
        self.out_dir.mkdir(parents=True, exist_ok=True)
        return self.out_dir / filename

    @property
    def backend(self) -> Backend:
        return Backend(jobs=self.jobs, workers=self.workers, scheduler=self.scheduler)

    def map(self, fn: Callable, tasks: Sequence[tuple], desc: str = "") -> list:
        """``[fn(*task) for task in tasks]`` on this run's backend, journaled under
        ``out_dir`` (:mod:`mavroute.experiments.sweep`): a rerun skips finished tasks."""
        return run_tasks(fn, tasks, self.backend, journal=self.path(JOURNAL_NAME),
                         label=self.name, desc=desc or self.name)


def presets_from_choice(choice: str) -> tuple[str, ...]:
    """``"both"`` -> ("paper", "default"); a single name -> that name alone."""
    if choice not in PRESET_CHOICES:
        raise ValueError(f"preset must be one of {PRESET_CHOICES}, got {choice!r}")
    return ("paper", "default") if choice == "both" else (choice,)


def parallel_map(fn: Callable, tasks: Sequence, jobs: int = 1, desc: str = "") -> list:
    """``[fn(*task) for task in tasks]`` with a progress bar, on ``jobs`` processes, without a
    journal. Every task seeds its own generators, so the result is the same for any ``jobs``;
    the order of ``tasks`` is kept. ``fn`` must be a module-level function (it is pickled).
    """
    return run_tasks(fn, list(tasks), Backend(jobs=jobs), desc=desc)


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
CI_LEVEL = 0.95
BOOTSTRAP_RESAMPLES = 2000
BOOTSTRAP_SEED = 0


def bootstrap_mean_ci(x, level: float = CI_LEVEL, seed: int = BOOTSTRAP_SEED,
                      ) -> tuple[float, float]:
    """Seeded percentile-bootstrap confidence interval of the mean of ``x`` (NaNs left out).

    The percentile interval lies within [min(x), max(x)], so it never leaves the data's
    physical range. One value, or all values equal, give that value twice; none gives NaNs.

    Examples
    --------
    >>> bootstrap_mean_ci([2.0, 2.0, 2.0])
    (2.0, 2.0)
    >>> lo, hi = bootstrap_mean_ci([1.0, 2.0, 3.0, 4.0]); 1.0 <= lo < 2.5 < hi <= 4.0
    True
    """
    x = np.asarray(x, dtype=float)
    x = x[~np.isnan(x)]
    if x.size == 0:
        return float("nan"), float("nan")
    if x.size == 1 or np.ptp(x) == 0:
        return float(x[0]), float(x[0])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = scipy_stats.bootstrap((x,), np.mean, confidence_level=level, method="percentile",
                                    n_resamples=BOOTSTRAP_RESAMPLES,
                                    rng=np.random.default_rng(seed))
    lo, hi = res.confidence_interval
    return float(lo), float(hi)


def _ci_lo(x):
    return bootstrap_mean_ci(x)[0]


def _ci_hi(x):
    return bootstrap_mean_ci(x)[1]


def summarise(rows: Sequence[dict], by: Sequence[str], values: Sequence[str],
              stats: Sequence[str] = STATS) -> list[dict]:
    """Statistics of each ``values`` column per group of ``by``, as ``<value>_<stat>``.

    ``stats`` picks from mean, std (population), max, min, median, q25 and q75 (quartiles),
    ci_lo and ci_hi (the 95 % percentile-bootstrap interval of the mean,
    :func:`bootstrap_mean_ci`) and n (the count). NaN entries (a
    quantity that does not exist for that row, such as the delay of an unreachable flow) are
    left out; a group with none left gets NaN. Groups keep the order in which they first
    appear.
    """
    reducers = {"mean": np.mean, "std": np.std, "max": np.max, "min": np.min,
                "median": np.median, "q25": lambda x: np.quantile(x, 0.25),
                "q75": lambda x: np.quantile(x, 0.75), "ci_lo": _ci_lo, "ci_hi": _ci_hi}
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


def plot_band(ax, x, centre, lo, hi, label: str, **style):
    """A curve with a shaded band from ``lo`` to ``hi`` (a confidence interval or quantiles,
    never mean +/- std). Returns the line."""
    x, centre, lo, hi = (np.asarray(a, dtype=float) for a in (x, centre, lo, hi))
    (line,) = ax.plot(x, centre, label=label, **style)
    ax.fill_between(x, lo, hi, color=line.get_color(), alpha=0.2, linewidth=0)
    return line


def save_figure(fig, path: Path) -> Path:
    """Write ``fig`` as a PNG."""
    fig.savefig(path, dpi=110)
    return path


def series(summary: Sequence[dict], x: str, y: str, where: Callable[[dict], bool],
           band: tuple[str, str, str] = ("mean", "ci_lo", "ci_hi")):
    """(x, centre, lo, hi) arrays of column ``y`` against ``x`` for the summary rows ``where``
    keeps, sorted by x. ``band`` names the statistics: by default the mean and its bootstrap
    CI; ``("median", "q25", "q75")`` for the interquartile range."""
    picked = sorted((r for r in summary if where(r)), key=lambda r: r[x])
    return (np.array([r[x] for r in picked], dtype=float),
            *(np.array([r[f"{y}_{stat}"] for r in picked], dtype=float) for stat in band))
