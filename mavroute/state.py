"""The service's state on disk (``--state-dir``), for a restart without loss.

What is kept: the router's snapshot (flows, attacked set, the notices remembered for DUPLICATE,
route_version, the ENU origin and the sysids ever heard), the codec's signing state (so that a
restart does not reopen a replay window) and the learned Q-tables (the warm start).

Layout of the directory::

    state.json        the snapshot; names the Q file that goes with it
    q-00000042.npz    the Q-tables, one array per destination (numpy, never pickle)
    lock              held (flock) while a service uses the directory

Every file is written atomically: to a temporary file in the same directory, flushed and
fsynced, then renamed over the old one, and the directory is fsynced. ``state.json`` is the
commit point: a Q file is written under a new name first, and the old one is deleted only once
the new ``state.json`` names the new one. A crash at any moment therefore leaves the previous
complete state or the new one, never a mix.

A ``state.json`` that cannot be read or does not have the expected form is *set aside*, renamed
``state.json.corrupt-<UTC time>``, reported, and the service starts clean. A Q file that
cannot be read is set aside the same way and the state is used without it (Q-values are only a
warm start).
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import re
import time
from pathlib import Path

import numpy as np

logger = logging.getLogger(__name__)

STATE_FILE = "state.json"
LOCK_FILE = "lock"
FORMAT = "mavroute-state"
FORMAT_VERSION = 1
_Q_FILE = re.compile(r"^q-(\d{8})\.npz$")


class StateError(ValueError):
    """A state file that cannot be used; the message names the file and what is wrong."""


class StateStore:
    """One state directory: :meth:`load` once at start, :meth:`save` on every change.

    Parameters
    ----------
    directory : str or Path
        Created when missing.

    Raises
    ------
    OSError
        When the directory cannot be created, or another process holds its lock.

    Examples
    --------
    >>> import tempfile
    >>> store = StateStore(tempfile.mkdtemp())
    >>> store.load() is None          # nothing saved yet
    True
    >>> store.save({"router": {"flows": [[1, 5]]}, "signing": {}},
    ...            q={5: {"values": np.zeros((2, 2)), "destination": 4}})
    >>> state = store.load()
    >>> state["router"]["flows"], state["q"][5]["values"].shape, state["q"][5]["destination"]
    ([[1, 5]], (2, 2), 4)
    >>> store.close()
    """

    def __init__(self, directory: str | os.PathLike):
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self._lock_fd = _lock(self.directory / LOCK_FILE)
        self._q_file: str | None = None
        self._q_meta: dict = {}
        self._generation = 1 + max((int(m.group(1)) for p in self.directory.iterdir()
                                    if (m := _Q_FILE.match(p.name))), default=0)
        self.saves = 0
        self.set_aside_paths: list[Path] = []
        """Files this store renamed ``*.corrupt-<time>``."""

    @property
    def path(self) -> Path:
        return self.directory / STATE_FILE

    def close(self) -> None:
        """Release the directory's lock (also released when the process dies)."""
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None

    # --- loading --------------------------------------------------------------------------

    def load(self) -> dict | None:
        """The saved state, or None when there is none or it was corrupt (then set aside).

        Returns ``{"router": dict, "signing": dict, "q": {dest: {"values": ndarray, ...}}}``
        with ``q`` empty when no Q file was saved or it could not be read.
        """
        self._remove_temporaries()
        state = self._load_state() if self.path.exists() else None
        self._remove_unnamed_q_files()
        return state

    def _load_state(self) -> dict | None:
        """state.json and the Q file it names; None (set aside) when state.json is corrupt."""
        try:
            doc = self._read_state()
        except StateError as exc:
            self.set_aside(self.path, str(exc))
            return None
        state = {"router": doc["router"], "signing": doc["signing"], "q": {}}
        q_file = doc.get("q_file")
        if q_file is not None:
            try:
                state["q"] = self._read_q(q_file, doc["q"])
                self._q_file, self._q_meta = q_file, doc["q"]
            except StateError as exc:
                self.set_aside(self.directory / q_file, str(exc))
        return state

    def _remove_unnamed_q_files(self) -> None:
        """Delete Q files state.json does not name (left by a save that crashed midway, or
        by a state that was set aside)."""
        for p in self.directory.iterdir():
            if _Q_FILE.match(p.name) and p.name != self._q_file:
                p.unlink(missing_ok=True)

    def _read_state(self) -> dict:
        """state.json, checked for its form; raises StateError naming the file."""
        try:
            doc = json.loads(self.path.read_bytes())
        except (OSError, ValueError, RecursionError) as exc:
            raise StateError(f"{self.path}: cannot read it: {exc}") from None
        if not isinstance(doc, dict) or doc.get("format") != FORMAT:
            raise StateError(f"{self.path}: not a mavroute state file (no \"format\": \"{FORMAT}\")")
        if doc.get("version") != FORMAT_VERSION:
            raise StateError(f"{self.path}: format version {doc.get('version')!r}, expected "
                             f"{FORMAT_VERSION}")
        for key, kind in (("router", dict), ("signing", dict), ("q", dict)):
            if not isinstance(doc.get(key), kind):
                raise StateError(f"{self.path}: field {key} must be an object")
        q_file = doc.get("q_file")
        if q_file is not None and not (isinstance(q_file, str) and _Q_FILE.match(q_file)):
            raise StateError(f"{self.path}: field q_file {q_file!r} is not a Q file name")
        return doc

    def _read_q(self, q_file: str, meta: dict) -> dict:
        """The Q-tables of ``q_file`` with their metadata from state.json."""
        path = self.directory / q_file
        try:
            with np.load(path, allow_pickle=False) as arrays:
                tables = {}
                for dest, info in meta.items():
                    entry = {k: v for k, v in info.items() if k != "array"}
                    entry["values"] = np.array(arrays[info["array"]], dtype=float)
                    tables[int(dest)] = entry
        except Exception as exc:  # noqa: BLE001 - numpy and zipfile raise many kinds here
            raise StateError(f"{path}: cannot read the Q-tables: {exc!r}") from None
        return tables

    def set_aside(self, path: Path, why: str) -> Path | None:
        """Rename a bad file ``<name>.corrupt-<UTC time>`` and report it; returns the new path."""
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
        target = path.with_name(f"{path.name}.corrupt-{stamp}")
        k = 1
        while target.exists():
            k += 1
            target = path.with_name(f"{path.name}.corrupt-{stamp}-{k}")
        try:
            os.replace(path, target)
        except OSError as exc:
            logger.error("%s; cannot set it aside (%s): starting without it", why, exc)
            return None
        logger.error("%s; set aside as %s, starting without it", why, target.name)
        self.set_aside_paths.append(target)
        return target

    def _remove_temporaries(self) -> None:
        """Delete temporary files a crash left behind (never read: they may be partial)."""
        for p in self.directory.glob(".*.tmp"):
            p.unlink(missing_ok=True)

    # --- saving ---------------------------------------------------------------------------

    def save(self, state: dict, q: dict | None = None) -> None:
        """Write ``state`` (``{"router": ..., "signing": ...}``) and, when given, new Q-tables.

        ``q`` maps destination -> ``{"values": ndarray, other JSON-able fields}``; None keeps
        the Q file of the previous save. Atomic (see the module docstring); raises OSError
        when the disk refuses.
        """
        q_file, q_meta = self._q_file, self._q_meta
        if q is not None:
            q_file, q_meta = self._write_q(q)
        doc = {"format": FORMAT, "version": FORMAT_VERSION, "saved_unix_s": time.time(),
               "router": state["router"], "signing": state["signing"],
               "q_file": q_file, "q": q_meta}
        _atomic_write(self.path, json.dumps(doc, separators=(",", ":")).encode())
        old, self._q_file, self._q_meta = self._q_file, q_file, q_meta
        if old is not None and old != q_file:
            (self.directory / old).unlink(missing_ok=True)
        self.saves += 1

    def _write_q(self, q: dict) -> tuple[str, dict]:
        """Write a new Q file; returns its name and the metadata state.json keeps for it."""
        name = f"q-{self._generation:08d}.npz"
        self._generation += 1
        arrays, meta = {}, {}
        for dest, table in q.items():
            key = f"q_{int(dest)}"
            arrays[key] = np.asarray(table["values"], dtype=float)
            meta[str(int(dest))] = {**{k: v for k, v in table.items() if k != "values"},
                                    "array": key}
        path = self.directory / name
        tmp = path.with_name(f".{name}.tmp")
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        return name, meta


def _atomic_write(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that a crash leaves the old file or the new one."""
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)


def _fsync_dir(directory: Path) -> None:
    """Make a rename in ``directory`` durable."""
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _lock(path: Path) -> int:
    """Hold an exclusive lock on ``path``; OSError naming the directory when it is taken."""
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        raise OSError(f"state directory {path.parent} is in use by another process "
                      f"(its {path.name} file is locked)") from None
    return fd
