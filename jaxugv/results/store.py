"""Results store of a study run directory: chunk files, manifest, labeled results, reload, merge.

A run directory holds::

    study.json               manifest: fingerprint, the fingerprinted config, axes, points,
                             number of agents and lanes, chunk size
    chunks/chunk_00000.npz   metrics {name: [lanes, N]} of one finished chunk of the computed
                             lanes (plus its lane indices, and its trajectories when they
                             are recorded), each written atomically
    results.npz              every metric [point, agent], coordinates [point], solver health [point]
    metrics.csv              the tidy table of SPEC §9 (one row per point and agent)

Every file is written to a temporary name in its folder and renamed (``os.replace``), so an
interrupted study leaves only whole files: rerun it in the same directory and the finished chunks
are read back instead of recomputed (:class:`RunStore`). The fingerprint (sha256 of the canonical
JSON of what determines the results) guards against resuming a different study. :func:`load`
reads a run back as :class:`StudyResults`; :func:`merge` joins runs (hydra multirun jobs).
Coordinates are the axes of :data:`jaxugv.results.axes.AXES` by column name; missing values are
stored
as ``-1`` (integers, e.g. no seed), ``nan`` (floats, e.g. APF off) or ``""``.
numpy and json files, no pickles (``allow_pickle=False`` everywhere).

The store guards itself:

- *Tampering.* On resume the fingerprint is recomputed from the stored config, and the whole
  manifest (axes, points, lanes, chunk size, version) must equal what this run writes; each chunk
  file carries the fingerprint of its study. Anything else is refused (:class:`StoreError`
  naming the keys that differ) or, for a chunk, recomputed.
- *One writer.* A :class:`RunStore` holds an exclusive ``fcntl.flock`` on ``.store.lock`` in the
  run directory from its creation until :meth:`RunStore.close` (or ``with``, or its garbage
  collection, or the process's exit). The kernel drops the lock when its process dies, so a
  killed run leaves no stale lock; the file stays and names its last holder (pid, host, time).
  A second process waits up to :data:`LOCK_TIMEOUT_S` (``JAXUGV_STORE_LOCK_TIMEOUT`` seconds in
  the environment) for the first to finish, then resumes its chunks, or is refused with a
  :class:`StoreError` naming the holder. Stores of one process share its lock (a rerun in the
  same process, tests), so threads of one process are not kept apart. Over NFS ``flock`` is
  emulated with byte-range locks; where the file system has none, a warning, and no lock.
- *Temporary files* are named ``.NAME.PID@HOST.XXXXXXXX.tmp``. A new store removes the ones of
  its own process (pid and host) and any older than :data:`STALE_TMP_S`: never a fresh one of
  another process, which may be in the middle of its write.
- *A full or read-only directory* is a :class:`StoreError` saying what to free or where to write
  instead (:func:`unwritable`); the failed write's temporary file is removed.
"""

from __future__ import annotations

import contextlib
import csv
import errno
import hashlib
import json
import logging
import math
import os
import shutil
import socket
import tempfile
import threading
import time
import weakref
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

try:
    import fcntl
except ImportError:  # not POSIX: run directories are not locked
    fcntl = None

from jaxugv._types import FAILURE_NAMES, STATUS_NAMES
from jaxugv.results import axes

#: Metrics stored as codes and written to ``metrics.csv`` by name.
NAMED_METRICS = {"status": STATUS_NAMES, "failure": FAILURE_NAMES}

log = logging.getLogger(__name__)

MANIFEST = "study.json"
RESULTS = "results.npz"
CHUNKS = "chunks"
CSV_NAME = "metrics.csv"
LOCK = ".store.lock"
FORMAT_VERSION = 1
#: Seconds a second writer of a run directory waits for the first one before it is refused
#: (``JAXUGV_STORE_LOCK_TIMEOUT`` in the environment overrides it).
LOCK_TIMEOUT_S = 60.0
#: Age (seconds) past which another process's temporary file is taken as left by a kill.
STALE_TMP_S = 3600.0


def csv_columns(metric_names, coordinate_columns=axes.SPEC_COLUMNS) -> tuple[str, ...]:
    """Columns of ``metrics.csv``: SPEC §9's first (the model's ``err_*`` in state order), then
    the study's other coordinate columns (swept axes), identification, the other metrics."""
    errors = [m for m in metric_names if m.startswith("err_")]
    spec = ("consumption", "min_distance", "status")
    ids = ("study", "point", *(["run"] if "run" in coordinate_columns else []))
    extra = [c for c in coordinate_columns if c not in axes.SPEC_COLUMNS and c not in ids]
    rest = [m for m in metric_names if m not in errors and m not in spec]
    return (*axes.SPEC_COLUMNS, "agent", *errors, *spec, *extra, *ids, *rest)


_UMASK = os.umask(0)
os.umask(_UMASK)


class StoreError(ValueError):
    """A run directory cannot be used as asked (another study, unreadable or inconsistent files)."""


# ------------------------------------------------------------------ atomic files, fingerprint
def _owner() -> str:
    """``PID@HOST`` of this process: in its temporary files' names (see :func:`atomic_write`)."""
    return f"{os.getpid()}@{socket.gethostname()}"


def atomic_write(path: Path, write: Callable, *, binary: bool = True) -> None:
    """Call ``write(file)`` on a temp file beside ``path``, then rename it onto ``path``.

    The temp file is ``.NAME.PID@HOST.XXXXXXXX.tmp`` (its writer visible). When anything fails
    (a full disk, a read-only folder: the ``OSError`` is raised as it is) it is removed, so
    ``path`` is left as it was and nothing half-written stays behind.
    """
    path = Path(path)
    prefix = f".{path.name}.{_owner()}."
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=prefix, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb" if binary else "w", **({} if binary else {"newline": ""})) as fh:
            write(fh)
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; give the usual permissions
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _remove_stale_temps(folder: Path) -> None:
    """Remove the temporary files (``.*.tmp``) in ``folder`` that this process (pid and host)
    left, or that are older than :data:`STALE_TMP_S` (left by a kill during a write); keep the
    others: another process may be in the middle of writing them."""
    mine, now = f".{_owner()}.", time.time()
    for tmp in folder.glob(".*.tmp"):
        try:
            stale = now - tmp.stat().st_mtime > STALE_TMP_S
        except FileNotFoundError:  # renamed meanwhile by its writer
            continue
        if mine in tmp.name or stale:
            tmp.unlink(missing_ok=True)


_NO_SPACE = {errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC)}
_READ_ONLY = {errno.EROFS, errno.EACCES, errno.EPERM}
_ELSEWHERE = "write elsewhere (entry points: hydra.run.dir=DIR, hydra.sweep.dir=DIR with -m)"


def unwritable(err: OSError, path=None) -> str | None:
    """One line for a write that failed for want of space (a full disk or quota) or of write
    permission (a read-only file system or folder), saying what to free or where to write
    instead; ``None`` for any other ``OSError``. It names the error's file, else (none, or a
    temporary file) ``path``: what was being written."""
    named = err.filename is not None and not str(err.filename).endswith(".tmp")
    where = err.filename if named else (path or "the run directory")
    why = err.strerror or (os.strerror(err.errno) if err.errno else str(err))
    if err.errno in _NO_SPACE:
        return (
            f"cannot write {where}: {why}: free space (or quota) on its device, or {_ELSEWHERE};"
            " rerun the same command to resume the finished chunks"
        )
    if err.errno in _READ_ONLY:
        return f"cannot write {where}: {why}: make it writable, or {_ELSEWHERE}"
    return None


@contextlib.contextmanager
def _writing(path):
    """Raise a write under ``path`` that fails for want of space or permission as a
    :class:`StoreError` (:func:`unwritable`); any other ``OSError`` as it is."""
    try:
        yield
    except OSError as err:
        message = unwritable(err, path)
        if message is None:
            raise
        raise StoreError(message) from err


def make_dir(path) -> Path:
    """``mkdir -p path``; a directory that cannot be made for want of space or permission is
    a :class:`StoreError` naming it."""
    path = Path(path)
    with _writing(path):
        path.mkdir(parents=True, exist_ok=True)
    return path


def canonical_json(obj) -> str:
    """Key-sorted compact JSON (tuples as lists, ``inf`` as ``Infinity``)."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=True)


def _as_json(obj):
    """``obj`` as it reads back from its JSON (lists for tuples, string keys)."""
    return json.loads(canonical_json(obj))


def fingerprint(config: dict) -> str:
    """sha256 of :func:`canonical_json` of ``config`` (what determines the results)."""
    return hashlib.sha256(canonical_json(config).encode()).hexdigest()


def chunk_lanes(n_lanes: int, chunk_size: int | None, multiple: int = 1) -> int:
    """Lanes per chunk: about ``chunk_size`` at most, balanced so the padded last chunk wastes
    little, rounded up to a multiple of ``multiple`` (the device count ``run_chunked`` shards
    over; it rounds the same way, so chunk ``i`` holds lanes ``i*k .. (i+1)*k - 1`` here and there).

    ``run_chunked`` pads the last chunk by repeating lanes (one compiled shape), so 72 lanes in
    chunks of 64 would compute 128; balanced, they are two chunks of 36.
    """
    n_lanes = max(1, int(n_lanes))
    if chunk_size is None or chunk_size >= n_lanes:
        k = n_lanes
    else:
        k = math.ceil(n_lanes / math.ceil(n_lanes / chunk_size))
    return math.ceil(k / multiple) * multiple


def _diff(old, new, prefix="") -> list[str]:
    """Dotted keys where ``old`` and ``new`` differ (list items by index when equally long)."""
    if isinstance(old, dict) and isinstance(new, dict):
        keys = sorted(set(old) | set(new))
        return sum((_diff(old.get(k), new.get(k), f"{prefix}{k}.") for k in keys), [])
    if isinstance(old, list) and isinstance(new, list) and len(old) == len(new):
        return sum((_diff(a, b, f"{prefix}{i}.") for i, (a, b) in enumerate(zip(old, new))), [])
    return [] if canonical_json(old) == canonical_json(new) else [prefix.rstrip(".")]


def _keys(keys: list[str], shown: int = 8) -> str:
    more = f" and {len(keys) - shown} more" if len(keys) > shown else ""
    return ", ".join(keys[:shown]) + more


# ------------------------------------------------------------------ run directory lock
_HELD: dict[str, list] = {}  # lock file (real path) -> [its fd, stores of this process on it]
_HELD_GUARD = threading.RLock()  # re-entrant: a store's finalizer may run (gc) while it is held
_NO_LOCKS = {errno.ENOLCK, errno.EOPNOTSUPP, getattr(errno, "ENOTSUP", errno.EOPNOTSUPP)}


def _lock_timeout() -> float:
    return float(os.environ.get("JAXUGV_STORE_LOCK_TIMEOUT", LOCK_TIMEOUT_S))


def _lock(run_dir: Path, timeout: float) -> str:
    """Take the lock of ``run_dir`` for this process: at once when one of its stores holds it
    already, else the exclusive ``flock`` of :data:`LOCK`, waiting up to ``timeout`` seconds
    for another process to release it (then :class:`StoreError` naming it). The lock file then
    names this process. Returns the key for :func:`_unlock`."""
    key = os.path.realpath(run_dir / LOCK)
    fd, deadline, waiting = None, time.monotonic() + timeout, False
    try:
        while True:
            with _HELD_GUARD:
                if key in _HELD:  # held by this process (another store, another thread)
                    _HELD[key][1] += 1
                    return key
                fd = os.open(key, os.O_RDWR | os.O_CREAT, 0o666) if fd is None else fd
                if _try_flock(fd, run_dir):
                    since = time.strftime("%Y-%m-%d %H:%M:%S")
                    line = f"pid {os.getpid()} on {socket.gethostname()} since {since}\n"
                    os.ftruncate(fd, 0)
                    os.pwrite(fd, line.encode(), 0)
                    _HELD[key], fd = [fd, 1], None
                    return key
            holder = os.pread(fd, 200, 0).decode(errors="replace").strip() or "not yet named"
            left = deadline - time.monotonic()
            if left <= 0:
                raise StoreError(
                    f"{run_dir} is being written by another process ({holder}): wait for it to"
                    " finish, then rerun the same command to resume its chunks (or set "
                    "JAXUGV_STORE_LOCK_TIMEOUT=SECONDS to wait), stop that process, or "
                    f"{_ELSEWHERE}"
                )
            if not waiting:
                log.warning(
                    "%s is being written by %s: waiting up to %.0f s", run_dir, holder, left
                )
                waiting = True
            time.sleep(min(0.1, left))
    finally:
        if fd is not None:  # not kept: this process had it already, or it was refused
            os.close(fd)


def _try_flock(fd: int, run_dir: Path) -> bool:
    """Take the exclusive ``flock`` of ``fd`` if free (True; also where the file system has no
    locks: a warning); False while another process holds it."""
    if fcntl is None:
        return True
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    except OSError as err:
        if err.errno not in _NO_LOCKS:
            raise
        log.warning("%s: no file locks on this file system (%s): not locked", run_dir, err)
    return True


def _unlock(key: str) -> None:
    """Release one store's share of a lock taken by :func:`_lock` (the last closes the file,
    which releases the ``flock``)."""
    with _HELD_GUARD:
        entry = _HELD.get(key)
        if entry is None:
            return
        entry[1] -= 1
        if entry[1] == 0:
            del _HELD[key]
            os.close(entry[0])


# ------------------------------------------------------------------ chunk store (resume)
class RunStore:
    """The chunk files and manifest of one run directory, locked while the store is open.

    ``manifest`` must hold ``config`` (the fingerprinted dict), ``n_lanes`` and ``chunk_size``;
    the fingerprint is added. An existing manifest is resumed (its finished chunks are served by
    :meth:`skip`) when it is whole and is what this run writes; else :class:`StoreError` naming
    the keys that differ (another study, or an edited ``study.json``), unless ``resume=False``,
    which discards the old run's files. The run directory's lock (module docstring) is taken
    first, waiting up to ``lock_timeout`` seconds (default :data:`LOCK_TIMEOUT_S`), and held
    until :meth:`close`, the end of a ``with`` block, or the store's garbage collection.
    """

    def __init__(
        self,
        run_dir,
        manifest: dict,
        *,
        resume: bool = True,
        record_every: int = 1,
        lock_timeout: float | None = None,
    ):
        self.run_dir = Path(run_dir)
        self.chunk_dir = self.run_dir / CHUNKS
        self.manifest = dict(manifest, version=FORMAT_VERSION)
        self.manifest["fingerprint"] = fingerprint(_as_json(manifest["config"]))
        self.n_lanes = int(manifest["n_lanes"])
        self.chunk_size = int(manifest["chunk_size"])
        self.n_chunks = math.ceil(self.n_lanes / self.chunk_size)
        self.resumed: list[int] = []
        self.record_every = int(record_every)  # of the trajectories saved with the chunks
        timeout = _lock_timeout() if lock_timeout is None else float(lock_timeout)
        with _writing(self.run_dir):
            self.run_dir.mkdir(parents=True, exist_ok=True)
            key = _lock(self.run_dir, timeout)
        self._lock = weakref.finalize(self, _unlock, key)
        try:
            self._open(resume)
        except BaseException:
            self.close()
            raise

    def _open(self, resume: bool) -> None:
        """Resume the stored run (checked), or start afresh; remove stale temporary files."""
        old = read_manifest(self.run_dir)
        if old is not None and resume:
            self._check_resumable(old)
        with _writing(self.run_dir):
            if old is None or not resume:
                shutil.rmtree(self.chunk_dir, ignore_errors=True)
                for name in (RESULTS, CSV_NAME):
                    (self.run_dir / name).unlink(missing_ok=True)
                atomic_write(
                    self.run_dir / MANIFEST,
                    lambda fh: json.dump(self.manifest, fh, indent=1, allow_nan=True),
                    binary=False,
                )
            self.chunk_dir.mkdir(exist_ok=True)
            for folder in (self.run_dir, self.chunk_dir):
                _remove_stale_temps(folder)

    def _check_resumable(self, old: dict) -> None:
        """Refuse (:class:`StoreError`) to resume a stored manifest whose fingerprint is not
        that of its own config (it was edited), whose fingerprint is not this run's (another
        study), or which differs in anything else from what this run writes (its axes,
        points, lanes, chunk size, version: edited, or written by another version)."""
        path, new = self.run_dir / MANIFEST, _as_json(self.manifest)
        stored, now = str(old.get("fingerprint")), self.manifest["fingerprint"]
        advice = "use a new run directory, or resume=false to discard it"
        if fingerprint(old.get("config")) != stored:
            keys = _keys(_diff(old.get("config"), new["config"])) or "none"
            raise StoreError(
                f"{path} was edited: its fingerprint {stored[:12]} is not that of its config "
                f"(keys differing from this run's: {keys}); {advice}"
            )
        if stored != now:
            keys = _keys(_diff(old.get("config"), new["config"]) or ["(format)"])
            raise StoreError(
                f"{self.run_dir} holds another study (fingerprint {stored[:12]} != {now[:12]}; "
                f"differing: {keys}); {advice}"
            )
        keys = _diff(old, new)
        if keys:
            raise StoreError(
                f"{path} is not what this run writes for its config (differing: {_keys(keys)}):"
                f" it was edited, or written by another version; {advice}"
            )

    def close(self) -> None:
        """Release the run directory's lock (once; the store must not write after it)."""
        self._lock()

    def __enter__(self) -> RunStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def lanes(self, index: int) -> np.ndarray:
        """The lane indices of chunk ``index``."""
        start = index * self.chunk_size
        return np.arange(start, min(start + self.chunk_size, self.n_lanes))

    def chunk_path(self, index: int) -> Path:
        return self.chunk_dir / f"chunk_{index:05d}.npz"

    def save(self, index: int, lanes: np.ndarray, metrics: dict, traj=None) -> None:
        """``on_chunk`` of ``run_chunked``: write the chunk's metrics (and trajectory, a
        NamedTuple of arrays, when given) and the study's fingerprint atomically; a full or
        read-only directory raises :class:`StoreError` (nothing half-written is left)."""
        if not self._lock.alive:
            raise StoreError(f"{self.run_dir}: the store was closed; open a new one to write")
        arrays = {f"metric__{k}": np.asarray(v) for k, v in metrics.items()}
        if traj is not None:
            fields = traj._asdict().items()
            arrays.update({f"traj__{k}": np.asarray(v) for k, v in fields if v is not None})
            arrays["record_every"] = np.asarray(self.record_every)
        arrays["fingerprint"] = np.asarray(self.manifest["fingerprint"])
        path = self.chunk_path(index)
        with _writing(path):
            atomic_write(path, lambda fh: np.savez(fh, lanes=np.asarray(lanes), **arrays))

    def skip(self, index: int, trajectory: type | None = None):
        """``skip`` of ``run_chunked``: the stored metrics of a finished chunk, else None.

        A chunk that is unreadable, holds other lanes or was written by another study (its
        fingerprint) is recomputed. ``trajectory`` (the Trajectory class): return
        ``(metrics, trajectory)`` instead, and None for a chunk stored without one, or recorded
        every other number of samples than this store's ``record_every`` (it is recomputed).
        """
        path = self.chunk_path(index)
        if not path.exists():
            return None
        try:
            with np.load(path, allow_pickle=False) as data:
                lanes = data["lanes"]
                metrics = {k[8:]: data[k] for k in data.files if k.startswith("metric__")}
                fields = {k[6:]: data[k] for k in data.files if k.startswith("traj__")}
                every = int(data["record_every"]) if "record_every" in data.files else None
                study = str(data["fingerprint"]) if "fingerprint" in data.files else None
        except Exception as err:  # an unreadable file is recomputed, not trusted
            log.warning("chunk %d unreadable (%s): recomputing it", index, err)
            return None
        if study != self.manifest["fingerprint"]:
            log.warning("chunk %d was written by another study: recomputing it", index)
            return None
        if not np.array_equal(lanes, self.lanes(index)):
            log.warning("chunk %d holds other lanes: recomputing it", index)
            return None
        if trajectory is not None:
            if not fields or every != self.record_every:
                return None
            self.resumed.append(index)
            return metrics, trajectory(**fields)
        self.resumed.append(index)
        return metrics

    def finished(self) -> list[int]:
        """Indices of the chunks on disk."""
        return sorted(int(p.stem[6:]) for p in self.chunk_dir.glob("chunk_*.npz"))


def read_manifest(run_dir: Path) -> dict | None:
    """The stored manifest of ``run_dir`` (None: none); :class:`StoreError` when unreadable."""
    path = Path(run_dir) / MANIFEST
    if not path.exists():
        return None
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as err:
        raise StoreError(f"{path} is not a readable manifest: {err}") from None
    if not isinstance(data, dict):
        raise StoreError(f"{path} is not a readable manifest: not a JSON object")
    return data


# ------------------------------------------------------------------ labeled results
@dataclass(frozen=True)
class StudyResults:
    """Labeled results of a study: ``coords {name: [P]}``, ``metrics {name: [P, N]}``.

    Coordinates: the study's axis columns (``scenario, gamma, seed, apf_radius, apf_intensity``
    and any swept axis, :mod:`jaxugv.results.axes`), ``study, point`` (plus ``run`` after
    :func:`merge`); ``-1`` / ``nan`` mean "none". ``axes`` holds the study's axis values when
    known (from the manifest).
    """

    coords: dict[str, np.ndarray]
    metrics: dict[str, np.ndarray]
    axes: dict[str, list] = field(default_factory=dict)

    @property
    def n_points(self) -> int:
        return int(np.shape(self.metrics["status"])[0])

    @property
    def n_agents(self) -> int:
        return int(np.shape(self.metrics["status"])[1])

    @property
    def agent_counts(self) -> np.ndarray:
        """Agents of every point ``[P]`` (fewer than :attr:`n_agents` where merged runs were
        padded, see :func:`merge`)."""
        if "n_agents" in self.coords:
            return np.asarray(self.coords["n_agents"], dtype=np.int64)
        return np.full(self.n_points, self.n_agents, dtype=np.int64)

    @property
    def health(self) -> dict[str, np.ndarray]:
        """Per-point solver health ``[P]``: worst over the agents (mean for the mean)."""
        m = self.metrics
        return {
            "newton_iters_max": np.max(m["newton_iters_max"], axis=1),
            "newton_iters_mean": np.nanmean(m["newton_iters_mean"], axis=1),
            "residual_max": np.nanmax(m["residual_max"], axis=1),
            "status": np.max(m["status"], axis=1),
        }

    @property
    def points(self) -> list[dict]:
        """The coordinates of every point as plain values (``None`` where missing)."""
        columns = {k: _plain_column(k, v, missing=None) for k, v in self.coords.items()}
        return [{k: c[i] for k, c in columns.items()} for i in range(self.n_points)]

    @property
    def columns(self) -> tuple[str, ...]:
        """The ``metrics.csv`` columns of these results (axes and metrics they hold)."""
        names = [c for c in self.coords if c in axes.BY_COLUMN or c == "run"]
        return csv_columns(list(self.metrics), names)

    def mask(self, **where) -> np.ndarray:
        """Boolean ``[P]``: points whose coordinates equal ``where`` (``None``: missing)."""
        keep = np.ones(self.n_points, dtype=bool)
        for key, value in where.items():
            if key not in self.coords:
                raise KeyError(f"unknown coordinate {key!r}; have {', '.join(self.coords)}")
            c = self.coords[key]
            if key in axes.BY_COLUMN:  # the axis' own array value (None: its missing value)
                axis = axes.BY_COLUMN[key]
                value = axis.to_array([axis.missing if value is None else value])[0]
            if c.dtype.kind == "f" and np.isnan(value):
                keep &= np.isnan(c)
            else:
                keep &= c == value
        return keep

    def take(self, indices) -> StudyResults:
        """The points ``indices`` (an index array or a boolean mask ``[P]``)."""
        return StudyResults(
            {k: v[indices] for k, v in self.coords.items()},
            {k: v[indices] for k, v in self.metrics.items()},
            self.axes,
        )

    def select(self, **where) -> StudyResults:
        """The points whose coordinates equal ``where``, e.g. ``select(scenario="robust")``."""
        return self.take(self.mask(**where))

    def _columns(self, points: slice) -> tuple[np.ndarray, dict[str, list], dict[str, list]]:
        """The ``metrics.csv`` values of ``points`` as columns: ``(the point of every row,
        {coordinate: one value per point}, {agent and metrics: one value per row})``; a row per
        agent of a point, padding left out, a missing coordinate ``""``. :meth:`to_rows` and
        :func:`write_metrics_csv` both read these."""
        present = np.arange(self.n_agents)[None, :] < self.agent_counts[points, None]
        point, agent = np.nonzero(present)
        coords = {k: _plain_column(k, v[points]) for k, v in self.coords.items() if k != "n_agents"}
        rows: dict[str, list] = {"agent": agent.tolist()}
        for name, metric in self.metrics.items():
            names = NAMED_METRICS.get(name)
            flat = metric[points][present]
            # every metric but the named ones as a float (35.0, 0.0 for False), as csv has them
            rows[name] = (
                flat.astype(np.float64).tolist() if names is None else [names[int(v)] for v in flat]
            )
        return point, coords, rows

    def to_rows(self) -> list[dict]:
        """Tidy rows (one per point and agent) with the values of ``metrics.csv``."""
        return list(self.rows())

    def rows(self, block: int = 8192) -> Rows:
        """The rows of :meth:`to_rows` as a lazy sequence (made ``block`` points at a time)."""
        return Rows(self, block)

    def to_dataframe(self):
        """The ``metrics.csv`` rows as a pandas ``DataFrame`` (the same columns, in order;
        ``pip install "jaxugv[analysis]"``)."""
        import pandas as pd

        return pd.DataFrame(self.to_rows(), columns=list(self.columns))

    def to_xarray(self):
        """An xarray ``Dataset``: every metric a variable of dims ``(point, agent)``, every
        coordinate (the axes, ``study``, ``point``) a coordinate along ``point``; statuses and
        failure causes by name (``pip install "jaxugv[analysis]"``)."""
        import xarray as xr

        def named(k, v):
            names = NAMED_METRICS.get(k)
            return v if names is None else np.asarray(names, dtype=object)[np.asarray(v)]

        data = {k: (("point", "agent"), named(k, v)) for k, v in self.metrics.items()}
        coords = {k: ("point", np.asarray(v)) for k, v in self.coords.items() if k != "point"}
        point = np.asarray(self.coords.get("point", np.arange(self.n_points)))
        if len(np.unique(point)) < len(point):  # merged runs: (run, point) is the id
            coords["point_in_run"] = ("point", point)
            point = np.arange(self.n_points)
        coords.update(point=point, agent=np.arange(self.n_agents))
        return xr.Dataset(data, coords=coords, attrs={"axes": canonical_json(self.axes)})


class Rows(Sequence):
    """The ``metrics.csv`` rows of :class:`StudyResults` (dicts), made on access a block of
    points at a time: a study of 10^6 rows is iterated, indexed and counted without holding
    them."""

    def __init__(self, results: StudyResults, block: int = 8192):
        self.results, self.block = results, block
        self._ends = np.cumsum(results.agent_counts)  # the row after each point's last
        self._last: tuple[int, list[dict]] | None = None

    def __len__(self) -> int:
        return int(self._ends[-1]) if len(self._ends) else 0

    def __eq__(self, other) -> bool:  # equal to any sequence of the same rows (a list)
        return isinstance(other, Sequence) and len(self) == len(other) and list(self) == list(other)

    __hash__ = None

    def __add__(self, other) -> list[dict]:  # concatenated as lists are
        return list(self) + list(other)

    def __radd__(self, other) -> list[dict]:
        return list(other) + list(self)

    def __repr__(self) -> str:
        return f"Rows({len(self)} rows of {self.results.n_points} points)"

    def _block(self, start: int) -> list[dict]:
        """The rows of the points ``start, start + 1, ...`` (one block; the last block made is
        kept, so indexing or slicing within a block makes it once)."""
        if self._last is not None and self._last[0] == start:
            return self._last[1]
        point, coords, rows = self.results._columns(slice(start, start + self.block))
        made = [
            {**{k: v[p] for k, v in coords.items()}, **{k: v[r] for k, v in rows.items()}}
            for r, p in enumerate(point.tolist())
        ]
        self._last = (start, made)
        return made

    def __iter__(self):
        for start in range(0, self.results.n_points, self.block):
            yield from self._block(start)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        if not -len(self) <= i < len(self):
            raise IndexError(i)
        i %= len(self)
        p = int(np.searchsorted(self._ends, i, side="right"))  # the point of row i
        start = p - p % self.block  # the first point of its block
        before = int(self._ends[start - 1]) if start else 0  # the rows of earlier blocks
        return dict(self._block(start)[i - before])  # a copy: the block is kept


def _plain_column(name: str, values: np.ndarray, missing="") -> list:
    """The plain values of a coordinate array: Python numbers and strings, an axis' missing
    value (:meth:`jaxugv.results.axes.Axis.to_array`) as ``missing`` (``""``: as
    ``metrics.csv`` writes it; ``None``: :attr:`StudyResults.points`), a non-axis ``nan`` None."""
    if name in axes.BY_COLUMN:
        axis = axes.BY_COLUMN[name]
        absent = np.isnan(values) if axis.dtype == "float" else values == axis.to_array([None])[0]
        return [missing if m else v for v, m in zip(values.tolist(), absent.tolist())]
    if values.dtype.kind == "f":
        return [None if math.isnan(v) else v for v in values.tolist()]
    return values.tolist()


def write_results(run_dir, results: StudyResults) -> Path:
    """Write ``results.npz`` atomically: ``coord__*``, ``metric__*``, ``health__*`` arrays (a
    full or read-only directory: :class:`StoreError`, nothing half-written)."""
    arrays = {f"coord__{k}": np.asarray(v) for k, v in results.coords.items()}
    arrays.update({f"metric__{k}": np.asarray(v) for k, v in results.metrics.items()})
    arrays.update({f"health__{k}": v for k, v in results.health.items()})
    arrays["axes"] = np.asarray(canonical_json(results.axes))
    path = Path(run_dir) / RESULTS
    with _writing(path):
        atomic_write(path, lambda fh: np.savez(fh, **arrays))
    return path


def load(run_dir) -> StudyResults:
    """Read a run directory's ``results.npz`` back as :class:`StudyResults`."""
    path = Path(run_dir) / RESULTS
    if not path.exists():
        raise StoreError(f"{path} not found: the study in {run_dir} has not finished")
    with np.load(path, allow_pickle=False) as data:
        coords = {k[7:]: data[k] for k in data.files if k.startswith("coord__")}
        metrics = {k[8:]: data[k] for k in data.files if k.startswith("metric__")}
        axes = json.loads(str(data["axes"])) if "axes" in data.files else {}
    return StudyResults(coords, metrics, axes)


def _pad_agents(a: np.ndarray, n: int) -> np.ndarray:
    """``a [P, N']`` padded to ``[P, n]`` agents: ``nan`` (floats), ``-1`` (integers), False."""
    fill = False if a.dtype == bool else (-1 if a.dtype.kind in "iu" else np.nan)
    pad = np.full((a.shape[0], n - a.shape[1], *a.shape[2:]), fill, dtype=a.dtype)
    return np.concatenate([a, pad], axis=1)


def _coordinate(run_dir, part: StudyResults, name: str) -> np.ndarray:
    """Coordinate ``name [P]`` of a run: stored, or its study's single value of that axis."""
    if name in part.coords:
        return part.coords[name]
    values = part.axes.get(name, ())
    if name in axes.BY_COLUMN and len(values) == 1:
        return axes.BY_COLUMN[name].to_array(list(values) * part.n_points)
    raise StoreError(f"merge: {run_dir} has no coordinate {name!r}")


def merge(run_dirs: Iterable) -> StudyResults:
    """Join finished runs (e.g. the jobs of a hydra multirun) into one :class:`StudyResults`.

    Points are concatenated in the given order and renumbered (``point``); the coordinate
    ``run`` tells which directory each came from. The runs must share their metrics. Runs with
    fewer agents are padded to the largest count (``nan`` / ``-1``), and the coordinate
    ``n_agents`` records each point's own count (:meth:`StudyResults.to_rows` stops there).

    The jobs of one sharded study (``shard=k num_shards=K``: their manifests equal but for
    ``shard``) are first joined into that study, its points in study order with their own
    ``point`` numbers: every shard must be there exactly once (:func:`join_shards`). A study
    whose shards are all given merges as one run; with a single study the result is what the
    unsharded job writes.
    """
    run_dirs = [Path(d) for d in run_dirs]
    if not run_dirs:
        raise StoreError("merge: no run directories given")
    labels, parts, sharded = join_shards(run_dirs)
    if len(parts) == 1 and sharded[0]:
        return parts[0]  # one sharded study: the unsharded job's results
    return _concatenate(labels, parts)


def _shard(run_dir: Path) -> tuple[tuple[int, int] | None, str]:
    """``((k, K) or None, the study's key)`` from a run's manifest: the canonical JSON of its
    fingerprinted config without ``shard`` and without the digest of the shard's own lanes
    (``params``; the study's config, which they are built from, stays in the key)."""
    manifest = read_manifest(run_dir) or {}
    config = dict(manifest.get("config", {}))
    shard = config.pop("shard", None)
    if shard is not None:
        config.pop("params", None)
    return (None if shard is None else (int(shard[0]), int(shard[1]))), canonical_json(config)


def _differing_keys(a: str, b: str) -> str:
    return _keys(_diff(json.loads(a), json.loads(b)))


def shard_groups(run_dirs: list[Path]) -> list[tuple[Path, list[Path] | None]]:
    """``[(label, shards)]`` in the order first given: each unsharded run as it is (``shards``
    None, label its directory), each sharded study with its shards' directories in shard order
    (label: its first shard given). A shard missing or given twice, or shards of one study with
    different ``num_shards``, raise :class:`StoreError` naming them (a missing shard also names
    the other sharded studies given, with the keys that differ: a job run with another key)."""
    groups: dict[str, list] = {}
    order: list[tuple[Path, str | None]] = []
    for d in run_dirs:
        shard, key = _shard(d)
        if shard is None:
            order.append((d, None))
            continue
        if key not in groups:
            groups[key] = []
            order.append((d, key))
        groups[key].append((shard, d))
    joined = {}
    for key, members in groups.items():
        total = members[0][0][1]
        seen: dict[int, Path] = {}
        for (k, K), d in members:
            if K != total:
                raise StoreError(f"merge: {d} is shard {k} of {K}, {members[0][1]} of {total}")
            if k in seen:
                raise StoreError(f"merge: shard {k} of {K} is given twice: {seen[k]} and {d}")
            seen[k] = d
        missing = sorted(set(range(total)) - set(seen))
        if missing:
            others = [
                f"{m[0][1]} ({_differing_keys(key, g)})" for g, m in groups.items() if g != key
            ]
            hint = f"; shards of another study: {', '.join(others)}" if others else ""
            raise StoreError(
                f"merge: shard{'s' * (len(missing) > 1)} {', '.join(map(str, missing))} of "
                f"{total} of the study in {members[0][1]} "
                f"{'are' if len(missing) > 1 else 'is'} missing{hint}"
            )
        joined[key] = [seen[k] for k in range(total)]
    return [(d, None if key is None else joined[key]) for d, key in order]


def join_shards(run_dirs: list[Path]) -> tuple[list[Path], list[StudyResults], list[bool]]:
    """``(labels, parts, sharded)``: each unsharded run as it is, each sharded study joined
    from its shards (:func:`shard_groups`), its points in study order."""
    labels, parts, sharded = [], [], []
    for label, shards in shard_groups(run_dirs):
        labels.append(label)
        sharded.append(shards is not None)
        if shards is None:
            parts.append(load(label))
            continue
        loaded = [load(d) for d in shards]
        joined = StudyResults(
            {c: np.concatenate([p.coords[c] for p in loaded]) for c in loaded[0].coords},
            {m: np.concatenate([p.metrics[m] for p in loaded]) for m in loaded[0].metrics},
            loaded[0].axes,
        )
        parts.append(joined.take(np.argsort(joined.coords["point"], kind="stable")))
    return labels, parts, sharded


def _concatenate(run_dirs: list, parts: list[StudyResults]) -> StudyResults:
    """Join finished runs: points concatenated and renumbered, ``run`` the run's position."""
    for d, part in zip(run_dirs, parts):
        if set(part.metrics) != set(parts[0].metrics):
            raise StoreError(
                f"merge: {d} has metrics {sorted(part.metrics)}, "
                f"the first run {sorted(parts[0].metrics)}"
            )
    names = [k for k in parts[0].coords if k not in ("point", "run", "n_agents")]
    for part in parts[1:]:  # axes swept in another run, or set differently in each (-m jobs)
        names += [
            k for k in part.coords if k not in names and k not in ("point", "run", "n_agents")
        ]
    single = lambda p, k: tuple(p.axes.get(k, ()))
    names += [
        c
        for c in axes.BY_COLUMN
        if c not in names
        and len({single(p, c) for p in parts}) > 1
        and all(len(single(p, c)) == 1 for p in parts)
    ]
    coords = {
        k: np.concatenate([_coordinate(d, p, k) for d, p in zip(run_dirs, parts)]) for k in names
    }
    coords["point"] = np.arange(sum(p.n_points for p in parts), dtype=np.int64)
    coords["run"] = np.concatenate([np.full(p.n_points, i, np.int64) for i, p in enumerate(parts)])
    n_max = max(p.n_agents for p in parts)
    if any(p.n_agents != n_max for p in parts):
        coords["n_agents"] = np.concatenate([p.agent_counts for p in parts])
    metrics = {
        k: np.concatenate([_pad_agents(p.metrics[k], n_max) for p in parts])
        for k in parts[0].metrics
    }
    merged_axes: dict[str, list] = {}
    for part in parts:
        for k, values in part.axes.items():
            merged_axes.setdefault(k, [])
            merged_axes[k] += [v for v in values if v not in merged_axes[k]]
    return StudyResults(coords, metrics, merged_axes)


# ------------------------------------------------------------------ csv
def _format(value) -> str:
    if isinstance(value, float):
        return "inf" if math.isinf(value) and value > 0 else repr(value)
    return str(value)


def write_csv(path, rows: list[dict], columns) -> None:
    """Write ``rows`` (their ``columns``) to ``path`` atomically (a full or read-only
    directory: :class:`StoreError`, nothing half-written)."""

    def write(fh):
        writer = csv.writer(fh)
        writer.writerow(columns)
        writer.writerows([_format(row[k]) for k in columns] for row in rows)

    with _writing(path):
        atomic_write(Path(path), write, binary=False)


#: Points written per block by :func:`write_metrics_csv` (memory: the block's rows only).
CSV_BLOCK = 8192


def write_metrics_csv(path, results: StudyResults, block: int = CSV_BLOCK) -> None:
    """``metrics.csv`` of ``results`` (:attr:`StudyResults.columns`), the rows of
    :meth:`StudyResults.to_rows` as :func:`write_csv` writes them, written from the arrays
    ``block`` points at a time: no dict per row, memory independent of the study's size."""
    columns = results.columns

    def write(fh):
        writer = csv.writer(fh)
        writer.writerow(columns)
        for start in range(0, results.n_points, block):
            point, coords, rows = results._columns(slice(start, start + block))
            per_point = {k: [_format(v) for v in coords[k]] for k in columns if k in coords}
            text = {k: [per_point[k][p] for p in point.tolist()] for k in per_point}
            text.update({k: [_format(v) for v in rows[k]] for k in columns if k in rows})
            writer.writerows(zip(*(text[k] for k in columns)))

    with _writing(path):
        atomic_write(Path(path), write, binary=False)


def write_metrics_parquet(path, results: StudyResults, block: int = CSV_BLOCK) -> None:
    """``metrics.parquet``: the rows of ``metrics.csv`` (the same columns and order), typed:
    coordinates and counts as numbers (a missing coordinate null), the named metrics as
    strings. One row group per ``block`` points, written atomically; needs pyarrow."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    columns = results.columns
    kinds = {"str": pa.string(), "float": pa.float64(), "int": pa.int64()}
    schema = pa.schema(
        [
            (k, kinds[axes.BY_COLUMN[k].dtype])
            if k in axes.BY_COLUMN
            else (k, pa.string() if k in NAMED_METRICS or k == "study" else pa.float64())
            if k in results.metrics or k == "study"
            else (k, pa.int64())  # agent, point, run
            for k in columns
        ]
    )

    def table(start: int):
        point, coords, rows = results._columns(slice(start, start + block))
        data = {}
        for k in columns:
            if k in coords:
                values = [coords[k][p] for p in point.tolist()]
                if k in axes.BY_COLUMN:  # missing: null, not ""
                    values = [None if v == "" else v for v in values]
                data[k] = values
            else:
                data[k] = rows[k]
        return pa.table(data, schema=schema)

    def write(fh):
        with pq.ParquetWriter(fh, schema) as writer:
            for start in range(0, max(results.n_points, 1), block):
                writer.write_table(table(start))

    with _writing(path):
        atomic_write(Path(path), write)


def write_json(path, obj) -> None:
    """Write ``obj`` as canonical JSON to ``path`` atomically (as :func:`write_csv`)."""
    with _writing(path):
        atomic_write(Path(path), lambda fh: fh.write(canonical_json(obj)), binary=False)


def read_csv(path) -> list[dict]:
    """Read a ``metrics.csv`` (or any table :func:`write_csv` wrote) back, values as strings."""
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))
