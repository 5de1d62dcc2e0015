"""Where an experiment's tasks run, and the journal that lets a killed sweep resume.

An experiment is a list of independent tasks, one (seed, N, preset, ...) tuple each, run by a
module-level function. :func:`run_tasks` runs them

- in this process (``workers=1``, the default for one task or ``--jobs 1``);
- on a local process pool (``--jobs N``, no extra package needed);
- on a ``dask.distributed`` LocalCluster of ``workers`` processes on 127.0.0.1 with the
  dashboard off (``--workers N``), or on an existing Dask cluster (``--scheduler
  tcp://HOST:PORT``). Both need the ``sweep`` extra.

Every task seeds its own generators, so the results do not depend on where it ran. Each
finished task is appended at once to a journal (one JSON line per task, see :class:`Journal`):
run the same command again and the tasks already in the journal are read back, not run again
(a note on stderr says how many). A task's key is its arguments, not the code: after changing
the code, rerun with ``--fresh`` (which deletes the journal first).
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import os
import sys
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

JOURNAL_NAME = "tasks.jsonl"
"""The journal's file name under an experiment's ``--out`` directory."""


@dataclass(frozen=True, slots=True)
class Backend:
    """Where :func:`run_tasks` runs the tasks.

    ``jobs`` > 1 uses a local process pool; ``workers`` > 0 a Dask LocalCluster of that many
    processes; ``scheduler`` (an address such as ``tcp://127.0.0.1:8786``) an existing Dask
    cluster. At most one of ``workers`` and ``scheduler`` may be given.
    """

    jobs: int = 1
    workers: int = 0
    scheduler: str | None = None

    def __post_init__(self):
        if self.workers and self.scheduler:
            raise ValueError("give --workers or --scheduler, not both")
        if self.jobs < 1 or self.workers < 0:
            raise ValueError(f"jobs must be >= 1 and workers >= 0, got {self.jobs}, "
                             f"{self.workers}")

    @property
    def uses_dask(self) -> bool:
        return bool(self.workers or self.scheduler)


def progress(iterable, total: int | None = None, desc: str = ""):
    """A tqdm progress bar on stderr, so stdout keeps only the list of written files."""
    return tqdm(iterable, total=total, desc=desc, file=sys.stderr, dynamic_ncols=True,
                leave=False)


# --- the journal ---------------------------------------------------------------------------

def _encode(value):
    """JSON for a task's result: ndarrays and numpy scalars become plain JSON, exactly."""
    if isinstance(value, np.ndarray):
        return {"__ndarray__": value.tolist(), "dtype": str(value.dtype)}
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)
    if isinstance(value, (set, frozenset)):
        return sorted(value)
    raise TypeError(f"cannot journal a {type(value).__name__}")


def _decode(obj: dict):
    if "__ndarray__" in obj:
        return np.array(obj["__ndarray__"], dtype=obj["dtype"])
    return obj


def task_key(label: str, task: Sequence) -> str:
    """A stable name of one task: a hash of the experiment's ``label`` and the task's
    arguments (their JSON), so a changed setting never reads back another setting's result."""
    text = json.dumps([label, list(task)], default=_encode, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:24]


class Journal:
    """One JSON line per finished task: ``{"key": ..., "result": ...}``, appended and flushed
    to disk as soon as the task ends.

    Floats round-trip exactly through JSON (Python writes the shortest repr), NaN included,
    so a result read back equals the one computed. A last line cut short by a kill is ignored
    and cut off the file, so the next task's line does not run into it.
    """

    def __init__(self, path: Path | None):
        self.path = path
        self.done: dict[str, object] = {}
        if path is not None and path.exists():
            data = path.read_bytes()
            complete = data.rfind(b"\n") + 1
            for line in data[:complete].splitlines():
                try:
                    entry = json.loads(line, object_hook=_decode)
                except json.JSONDecodeError:
                    continue                        # not a journal line: skipped
                self.done[entry["key"]] = entry["result"]
            if complete < len(data):                # the line a kill cut short
                with path.open("r+b") as f:
                    f.truncate(complete)

    def add(self, key: str, result) -> None:
        self.done[key] = result
        if self.path is None:
            return
        line = json.dumps({"key": key, "result": result}, default=_encode)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with self.path.open("a") as f:
            f.write(line + "\n")
            f.flush()
            os.fsync(f.fileno())


# --- running -------------------------------------------------------------------------------

def run_tasks(fn: Callable, tasks: Sequence[tuple], backend: Backend = Backend(),
              journal: Path | None = None, label: str = "", desc: str = "") -> list:
    """``[fn(*task) for task in tasks]``, on ``backend``, skipping tasks already journaled.

    Parameters
    ----------
    fn : callable
        A module-level function (it is pickled to the workers).
    tasks : sequence of tuple
        Its arguments, one tuple per task; JSON-serialisable (they name the task).
    backend : Backend
    journal : Path, optional
        The journal file; None keeps nothing (nothing resumes).
    label : str
        Names the experiment in each task's key (:func:`task_key`).
    desc : str
        The progress bar's title.

    Returns
    -------
    list
        The results in the order of ``tasks``, whatever order they finished in.

    Examples
    --------
    >>> import math
    >>> run_tasks(math.hypot, [(3, 4), (5, 12)])
    [5.0, 13.0]
    """
    log = Journal(journal)
    keys = [task_key(label, task) for task in tasks]
    todo = [k for k, key in enumerate(keys) if key not in log.done]
    if len(todo) < len(tasks):
        print(f"{desc or label}: {len(tasks) - len(todo)} of {len(tasks)} tasks read back from "
              f"{journal} (--fresh runs them again)", file=sys.stderr)
    bar = progress(None, total=len(tasks), desc=desc)
    bar.update(len(tasks) - len(todo))
    try:
        for k, result in _results(fn, [tasks[k] for k in todo], backend):
            log.add(keys[todo[k]], result)
            bar.update(1)
    finally:
        bar.close()
    return [log.done[key] for key in keys]


def _results(fn: Callable, tasks: list[tuple], backend: Backend):
    """(index into ``tasks``, result) pairs as the tasks finish."""
    if not tasks:
        return
    if backend.uses_dask:
        yield from _dask_results(fn, tasks, backend)
    elif backend.jobs <= 1 or len(tasks) == 1:
        for k, task in enumerate(tasks):
            yield k, fn(*task)
    else:
        context = multiprocessing.get_context("fork" if sys.platform == "linux" else "spawn")
        with ProcessPoolExecutor(max_workers=backend.jobs, mp_context=context) as pool:
            futures = {pool.submit(fn, *task): k for k, task in enumerate(tasks)}
            for future in as_completed(futures):
                yield futures[future], future.result()


def dask_client(backend: Backend):
    """A ``distributed.Client``: on a new LocalCluster of ``backend.workers`` processes (one
    thread each, 127.0.0.1 only, no dashboard) or connected to ``backend.scheduler``.

    Raises
    ------
    ImportError
        Naming the extra to install, when dask.distributed is missing.
    """
    try:
        from distributed import Client, LocalCluster
    except ImportError as exc:  # pragma: no cover - depends on the installed extras
        raise ImportError("--workers and --scheduler need dask.distributed: "
                          "pip install -e '.[sweep]'") from exc
    if backend.scheduler:
        return Client(backend.scheduler)
    cluster = LocalCluster(n_workers=backend.workers, threads_per_worker=1, processes=True,
                           host="127.0.0.1", dashboard_address=None)
    return Client(cluster)


def _dask_results(fn: Callable, tasks: list[tuple], backend: Backend):
    from distributed import as_completed as dask_completed

    client = dask_client(backend)
    try:
        # pure=False: every task runs, even two with equal arguments (none are, but a task's
        # identity is its journal key, not Dask's hash).
        futures = [client.submit(fn, *task, pure=False) for task in tasks]
        index = {future.key: k for k, future in enumerate(futures)}
        for future in dask_completed(futures):
            yield index[future.key], future.result()
            future.release()
    finally:
        cluster = None if backend.scheduler else client.cluster
        client.close()
        if cluster is not None:
            cluster.close()
