"""The service's state on disk (``--state-dir``), for a restart without loss.

What is kept: the router's snapshot (flows, attacked set, the notices remembered for DUPLICATE,
route_version, the ENU origin and the sysids ever heard), the codec's signing state (so that a
restart does not reopen a replay window) and the learned Q-tables (the warm start).

Layout of the directory::

    state.json               the snapshot and the signing state: small, written on its own
    q.json                   the Q index: per destination, its file and metadata
    q-005-00000042.npy       one Q-table (numpy, never pickle) per destination
    lock                     held (flock) while a service uses the directory

``state.json`` is what an ACK waits for: the attacked set, the flows, the notices and the
signing state are durable once it is written, whatever happens to the (much larger) Q-tables.
The Q-tables are written separately and best-effort (:meth:`StateStore.save_q`): only the
destinations whose table changed since it was last written, at most ``max_bytes`` per call.

Every file is written atomically: to a temporary file in the same directory, flushed and
fsynced, then renamed over the old one, and the directory is fsynced; a write that fails
removes its temporary file. ``q.json`` is the commit point of the Q-tables: new Q files are
written under new names first, and an old one is deleted only once the new ``q.json`` no
longer names it. A crash at any moment therefore leaves the previous complete state or the new
one, never a mix.

A ``state.json`` that cannot be read, does not have the expected form or holds a value out of
range (:func:`check_signing_state`) is *set aside*, renamed ``state.json.corrupt-<UTC time>``,
reported, and the service starts clean. A Q file or Q index that cannot be read is set aside
the same way and the state is used without it (Q-values are only a warm start). A directory
written by an older version (one ``q-00000042.npz`` named by ``state.json``) is still read.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import logging
import os
import re
import time
from pathlib import Path

import numpy as np

logger = logging.getLogger(__name__)

STATE_FILE = "state.json"
Q_INDEX_FILE = "q.json"
LOCK_FILE = "lock"
FORMAT = "mavroute-state"
FORMAT_VERSION = 1
Q_FORMAT = "mavroute-q"
_Q_FILE = re.compile(r"^q-(\d{3})-(\d{8})\.npy$")
_LEGACY_Q_FILE = re.compile(r"^q-(\d{8})\.npz$")
MAX_SIGNING_TIMESTAMP = (1 << 48) - 1
"""MAVLink 2 signing timestamps are 48-bit (10 us units since 2015)."""


class StateError(ValueError):
    """A state file that cannot be used; the message names the file and what is wrong."""


def check_signing_state(signing: dict) -> None:
    """Raise ValueError unless ``signing`` is a codec signing state with every value in range.

    ``{"timestamp": 0..2**48-1, "streams": [[sysid 0..255, compid 0..255, link_id 0..255,
    timestamp 0..2**48-1], ...], "leads": [[sysid, compid, link_id, lead 0..2**48-1], ...]}``;
    every key may be missing.

    Examples
    --------
    >>> check_signing_state({"timestamp": 12, "streams": [[250, 190, 0, 11]]})
    >>> check_signing_state({"timestamp": 2 ** 64})
    Traceback (most recent call last):
    ...
    ValueError: signing timestamp 18446744073709551616 is not an integer in 0..281474976710655
    """
    def integer(value, high: int, what: str) -> None:
        if type(value) is not int or not 0 <= value <= high:
            raise ValueError(f"{what} {value!r} is not an integer in 0..{high}")

    if "timestamp" in signing:
        integer(signing["timestamp"], MAX_SIGNING_TIMESTAMP, "signing timestamp")
    for key, what, last in (("streams", "stream", "timestamp"), ("leads", "lead", "lead")):
        streams = signing.get(key, [])
        if not isinstance(streams, list):
            raise ValueError(f"signing {key} must be a list")
        for entry in streams:
            if not isinstance(entry, list) or len(entry) != 4:
                raise ValueError(f"signing {what} {entry!r} is not [sysid, compid, link_id, "
                                 f"{last}]")
            sysid, compid, link_id, value = entry
            integer(sysid, 255, f"signing {what} sysid")
            integer(compid, 255, f"signing {what} compid")
            integer(link_id, 255, f"signing {what} link_id")
            integer(value, MAX_SIGNING_TIMESTAMP, f"signing {what} {last}")


def q_digest(table: dict) -> str:
    """A digest of one Q-table and its metadata: equal digests, nothing to write."""
    h = hashlib.blake2b(digest_size=16)
    values = np.ascontiguousarray(table["values"], dtype=float)
    h.update(repr(values.shape).encode())
    h.update(values.data)
    h.update(json.dumps({k: v for k, v in table.items() if k != "values"},
                        sort_keys=True, default=str).encode())
    return h.hexdigest()


class StateStore:
    """One state directory: :meth:`load` once at start, :meth:`save_state` on every change,
    :meth:`save_q` now and then.

    Parameters
    ----------
    directory : str or Path
        Created when missing.

    Raises
    ------
    OSError
        When the directory cannot be created, or another process holds its lock.

    Attributes
    ----------
    saves : int
        Successful :meth:`save_state` calls.
    bytes_written : int
        Bytes written to the directory's files (state.json, q.json and the Q files).
    q_pending : int
        Changed Q-tables the last :meth:`save_q` left for later (its byte budget ran out).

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
    >>> store.save_q({5: {"values": np.zeros((2, 2)), "destination": 4}})  # unchanged
    0
    >>> store.close()
    """

    def __init__(self, directory: str | os.PathLike):
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self._lock_fd = _lock(self.directory / LOCK_FILE)
        self._q_index: dict[str, dict] = {}  # str(dest) -> {"file", "digest", metadata}
        self._legacy_q_file: str | None = None
        self._generation = 1 + max((int(m.group(2)) for p in self.directory.iterdir()
                                    if (m := _Q_FILE.match(p.name))), default=0)
        self.saves = 0
        self.bytes_written = 0
        self.q_pending = 0
        self.set_aside_paths: list[Path] = []
        """Files this store renamed ``*.corrupt-<time>``."""

    @property
    def path(self) -> Path:
        return self.directory / STATE_FILE

    @property
    def q_index_path(self) -> Path:
        return self.directory / Q_INDEX_FILE

    def close(self) -> None:
        """Release the directory's lock (also released when the process dies)."""
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None

    # --- loading --------------------------------------------------------------------------

    def load(self) -> dict | None:
        """The saved state, or None when there is none or it was corrupt (then set aside).

        Returns ``{"router": dict, "signing": dict, "q": {dest: {"values": ndarray, ...}}}``
        with ``q`` empty when no Q-table was saved or none could be read.
        """
        self._remove_temporaries()
        state = self._load_state() if self.path.exists() else None
        if state is not None:
            state["q"] = self._load_q(state.pop("legacy_q", None))
        else:  # the Q index of a state set aside (or deleted) goes with it
            self.q_index_path.unlink(missing_ok=True)
        self._remove_unnamed_q_files()
        return state

    def _load_state(self) -> dict | None:
        """state.json; None (set aside) when it is corrupt."""
        try:
            doc = self._read_state()
        except StateError as exc:
            self.set_aside(self.path, str(exc))
            return None
        state = {"router": doc["router"], "signing": doc["signing"]}
        if doc.get("q_file") is not None:  # written by an older version
            state["legacy_q"] = (doc["q_file"], doc["q"])
        return state

    def _load_q(self, legacy: tuple[str, dict] | None) -> dict:
        """The Q-tables of q.json (or of an older version's single Q file)."""
        if self.q_index_path.exists():
            try:
                index = self._read_q_index()
            except StateError as exc:
                self.set_aside(self.q_index_path, str(exc))
                return {}
            tables = {}
            for dest, entry in index.items():
                path = self.directory / entry["file"]
                try:
                    values = _read_npy(path)
                except StateError as exc:
                    self.set_aside(path, str(exc))
                    continue
                tables[int(dest)] = {**{k: v for k, v in entry.items()
                                        if k not in ("file", "digest")}, "values": values}
                self._q_index[dest] = entry
            return tables
        if legacy is not None:
            q_file, meta = legacy
            try:
                tables = self._read_legacy_q(q_file, meta)
                self._legacy_q_file = q_file
                return tables
            except StateError as exc:
                self.set_aside(self.directory / q_file, str(exc))
        return {}

    def _remove_unnamed_q_files(self) -> None:
        """Delete Q files no index names (left by a save that crashed midway, or by a state
        that was set aside)."""
        named = {entry["file"] for entry in self._q_index.values()}
        for p in self.directory.iterdir():
            if (_Q_FILE.match(p.name) and p.name not in named) or (
                    _LEGACY_Q_FILE.match(p.name) and p.name != self._legacy_q_file):
                p.unlink(missing_ok=True)

    def _read_state(self) -> dict:
        """state.json, checked for its form and ranges; raises StateError naming the file."""
        try:
            doc = json.loads(self.path.read_bytes())
        except (OSError, ValueError, RecursionError) as exc:
            raise StateError(f"{self.path}: cannot read it: {exc}") from None
        if not isinstance(doc, dict) or doc.get("format") != FORMAT:
            raise StateError(f"{self.path}: not a mavroute state file (no \"format\": \"{FORMAT}\")")
        if doc.get("version") != FORMAT_VERSION:
            raise StateError(f"{self.path}: format version {doc.get('version')!r}, expected "
                             f"{FORMAT_VERSION}")
        for key, kind in (("router", dict), ("signing", dict)):
            if not isinstance(doc.get(key), kind):
                raise StateError(f"{self.path}: field {key} must be an object")
        try:
            check_signing_state(doc["signing"])
        except ValueError as exc:
            raise StateError(f"{self.path}: {exc}") from None
        q_file = doc.get("q_file")
        if q_file is not None:
            if not (isinstance(q_file, str) and _LEGACY_Q_FILE.match(q_file)):
                raise StateError(f"{self.path}: field q_file {q_file!r} is not a Q file name")
            if not isinstance(doc.get("q"), dict):
                raise StateError(f"{self.path}: field q must be an object")
        elif "q" in doc and not isinstance(doc["q"], dict):
            raise StateError(f"{self.path}: field q must be an object")
        return doc

    def _read_q_index(self) -> dict:
        """q.json, checked for its form; raises StateError naming the file."""
        path = self.q_index_path
        try:
            doc = json.loads(path.read_bytes())
        except (OSError, ValueError, RecursionError) as exc:
            raise StateError(f"{path}: cannot read it: {exc}") from None
        if not isinstance(doc, dict) or doc.get("format") != Q_FORMAT or \
                not isinstance(doc.get("tables"), dict):
            raise StateError(f"{path}: not a mavroute Q index")
        for dest, entry in doc["tables"].items():
            if not (isinstance(dest, str) and dest.isdigit() and 1 <= int(dest) <= 255
                    and isinstance(entry, dict) and isinstance(entry.get("file"), str)
                    and (m := _Q_FILE.match(entry["file"])) and int(m.group(1)) == int(dest)):
                raise StateError(f"{path}: entry {dest!r} does not name its Q file")
        return doc["tables"]

    def _read_legacy_q(self, q_file: str, meta: dict) -> dict:
        """The Q-tables of an older version's ``q_file`` with their metadata."""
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

    def save_state(self, state: dict) -> None:
        """Write ``state`` (``{"router": ..., "signing": ...}``) to state.json, on its own.

        Atomic (see the module docstring); raises OSError when the disk refuses, and leaves
        no temporary file behind then.
        """
        doc = {"format": FORMAT, "version": FORMAT_VERSION, "saved_unix_s": time.time(),
               "router": state["router"], "signing": state["signing"]}
        data = json.dumps(doc, separators=(",", ":")).encode()
        _atomic_write(self.path, data)
        self.bytes_written += len(data)
        self.saves += 1
        if self._legacy_q_file is not None and self._q_index:
            (self.directory / self._legacy_q_file).unlink(missing_ok=True)
            self._legacy_q_file = None

    def save_q(self, q: dict, max_bytes: int | None = None) -> int:
        """Write the Q-tables of ``q`` that changed since they were last written.

        Parameters
        ----------
        q : dict
            Every current table: destination -> ``{"values": ndarray, other JSON-able
            fields}``. A destination missing here is dropped from the index.
        max_bytes : int, optional
            Stop writing tables once this many bytes are written (at least one table is
            written, so every table is written in time); the rest are counted in
            :attr:`q_pending` for the next call.

        Returns
        -------
        int
            The bytes of Q files written.

        Raises
        ------
        OSError
            When the disk refuses; the index on disk is unchanged and no temporary file is
            left behind (a Q file already written is named by nothing and deleted at load).
        """
        index = {d: e for d, e in self._q_index.items() if int(d) in q}
        changed = []
        for dest, table in q.items():
            digest = q_digest(table)
            if index.get(str(int(dest)), {}).get("digest") != digest:
                changed.append((int(dest), table, digest))
        # the tables waiting longest first: never written, then the oldest generation
        changed.sort(key=lambda c: int(_Q_FILE.match(index[str(c[0])]["file"]).group(2))
                     if str(c[0]) in index else -1)
        written = 0
        self.q_pending = 0
        new_files = []
        try:
            for k, (dest, table, digest) in enumerate(changed):
                if max_bytes is not None and written and written >= max_bytes:
                    self.q_pending = len(changed) - k
                    break
                name = f"q-{dest:03d}-{self._generation:08d}.npy"
                self._generation += 1
                values = np.ascontiguousarray(table["values"], dtype=float)
                written += _atomic_write_npy(self.directory / name, values)
                new_files.append(name)
                index[str(dest)] = {**{k: v for k, v in table.items() if k != "values"},
                                    "file": name, "digest": digest}
            if not new_files and index.keys() == self._q_index.keys():
                return 0
            _fsync_dir(self.directory)
            data = json.dumps({"format": Q_FORMAT, "tables": index},
                              separators=(",", ":")).encode()
            _atomic_write(self.q_index_path, data)
        except BaseException:
            for name in new_files:
                (self.directory / name).unlink(missing_ok=True)
            raise
        self.bytes_written += written + len(data)
        named = {e["file"] for e in index.values()}
        for entry in self._q_index.values():
            if entry["file"] not in named:
                (self.directory / entry["file"]).unlink(missing_ok=True)
        self._q_index = index
        if self._legacy_q_file is not None:
            (self.directory / self._legacy_q_file).unlink(missing_ok=True)
            self._legacy_q_file = None
        return written

    def save(self, state: dict, q: dict | None = None) -> None:
        """:meth:`save_state`, then with ``q`` :meth:`save_q` (None keeps the saved Q)."""
        self.save_state(state)
        if q is not None:
            self.save_q(q)


def _read_npy(path: Path) -> np.ndarray:
    """One Q-table file, never unpickled; raises StateError naming the file."""
    try:
        values = np.load(path, allow_pickle=False)
        if not isinstance(values, np.ndarray) or values.ndim != 2:
            raise ValueError("not a 2-d array")
        return np.array(values, dtype=float)
    except Exception as exc:  # noqa: BLE001 - numpy raises many kinds here
        raise StateError(f"{path}: cannot read the Q-table: {exc!r}") from None


def _atomic_write(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that a crash leaves the old file or the new one; a
    failure leaves no temporary file."""
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


def _atomic_write_npy(path: Path, values: np.ndarray) -> int:
    """Write one array as a .npy file (temporary, fsync, rename); returns its size."""
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        with open(tmp, "wb") as f:
            np.save(f, values, allow_pickle=False)
            f.flush()
            os.fsync(f.fileno())
            size = f.tell()
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return size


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
