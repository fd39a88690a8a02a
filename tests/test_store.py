"""Results store: resume after an interruption, fingerprint guard, reload, merge, de-duplication;
the store guarding itself (edited manifests, one writer, temp files, full or read-only dirs).

Tiny problems (1-2 agents, 20 steps); every run here uses chunks of 2 lanes so that the compiled
shapes are shared between tests (a lane's result does not depend on its chunk's other lanes).
"""

import csv
import errno
import fcntl
import gc
import json
import logging
import os
import re
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import jax
import numpy as np
import pytest
from contracts import (
    PHYSICS,
    TAKE_LANES,
    Finished,
    InterruptContract,
    SweepPoint,
    SweepPointContract,
    point_metrics,
)
from tests_support import base_config

import jaxugv
from jaxugv.results import store
from jaxugv.results.store import read_csv
from jaxugv.runtime import chunks as study
from jaxugv.runtime import host as runtime
from jaxugv.runtime.chunks import run_chunked
from jaxugv.sim.metrics import MetricOptions
from jaxugv.studies import merge as merge_cli
from jaxugv.studies.build import (
    make_problem,
    point_params,
    stack_params,
    study_points,
    unique_points,
)
from jaxugv.studies.config import ConfigError, validate
from jaxugv.studies.run import run


def _cfg(**kw):
    defaults = dict(scenario="robust", n_agents=1, t_stop=0.2, plots=False, chunk_size=2)
    return base_config(**{**defaults, **kw})


@pytest.fixture
def count_calls(monkeypatch):
    """Widths of the chunks ``run_chunked`` computes (it gathers each one with ``take_lanes``
    right before its compiled call; a skipped chunk is never gathered)."""
    calls = []
    original = study.take_lanes

    def counted(params, lanes):
        calls.append(len(lanes))
        return original(params, lanes)

    monkeypatch.setattr(study, "take_lanes", counted)
    return calls


SIX_GAMMAS = [2.0, 4.0, 10.0, 25.0, 50.0, 100.0]  # 6 lanes = 3 chunks of 2


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted run of the six-gamma study."""
    out = tmp_path_factory.mktemp("reference")
    return out, run(_cfg(gamma=SIX_GAMMAS), out)


@pytest.fixture(scope="module")
def half(tmp_path_factory):
    """Job 1 of 2 of the six-gamma study, uninterrupted (lanes 3..5: chunks of 2 + 1)."""
    out = tmp_path_factory.mktemp("half1")
    return out, run(_cfg(gamma=SIX_GAMMAS, shard=1, num_shards=2), out)


@pytest.fixture(params=["whole", "shard 1 of 2"])
def finished_study(request, reference, half):
    """The six-gamma study (3 chunks) and one of its two shards (2 chunks)."""
    out = (reference if request.param == "whole" else half)[0]
    shard = {} if request.param == "whole" else {"shard": 1, "num_shards": 2}
    files = ("metrics.csv", "results.npz")
    return Finished(out, files, lambda d: run(_cfg(gamma=SIX_GAMMAS, **shard), d), TAKE_LANES)


class TestResume(InterruptContract):
    pass


@pytest.fixture
def sweep_point(reference):
    """gamma = 25 of the six-gamma sweep, alone: a chunk of 1 lane, not 2, bit for bit."""
    _, sweep = reference
    index = next(p.index for p in sweep["points"] if p.gamma == 25.0)
    solo = lambda d: point_metrics(run(_cfg(gamma=25.0), d), 0)
    return SweepPoint(point_metrics(sweep, index), solo)


class TestSweepPoint(SweepPointContract):
    pass


def test_another_study_in_the_run_dir_is_refused_unless_resume_false(
    reference, tmp_path, count_calls
):
    ref_dir, _ = reference
    cfg = _cfg(gamma=SIX_GAMMAS)
    run(cfg, tmp_path)
    other = [*SIX_GAMMAS[:-1], 200.0]
    with pytest.raises(store.StoreError, match=r"study\.axes\.gamma"):
        run(_cfg(gamma=other), tmp_path)
    count_calls.clear()
    fresh = run(_cfg(gamma=other, resume=False), tmp_path)
    assert count_calls == [2, 2, 2]  # discarded the old chunks, computed everything
    assert fresh["resumed_chunks"] == 0
    assert {r["gamma"] for r in read_csv(tmp_path / "metrics.csv")} == {f"{g!r}" for g in other}
    # the five shared gammas give the same numbers as before
    old = {r["gamma"]: r for r in read_csv(ref_dir / "metrics.csv")}
    for row in read_csv(tmp_path / "metrics.csv"):
        if row["gamma"] in old:
            assert row == {**old[row["gamma"]], "point": row["point"]}


def test_reload_round_trips(reference):
    ref_dir, ref = reference
    loaded = jaxugv.load(ref_dir)
    assert loaded.n_points == 6 and loaded.n_agents == 1
    assert loaded.axes["gamma"] == SIX_GAMMAS
    columns = ref["columns"]  # the metrics.csv columns of the run
    assert [{k: r[k] for k in columns} for r in loaded.to_rows()] == [
        {k: r[k] for k in columns} for r in ref["rows"]
    ]
    for k, v in ref["results"].metrics.items():
        np.testing.assert_array_equal(loaded.metrics[k], v, err_msg=k)
        assert loaded.metrics[k].dtype == v.dtype
    robust10 = loaded.select(scenario="robust", gamma=10.0)
    assert robust10.n_points == 1 and robust10.points[0]["seed"] == 42
    assert robust10.points[0]["apf_radius"] is None
    assert loaded.select(gamma=3.0).n_points == 0
    with pytest.raises(KeyError, match="colour"):
        loaded.select(colour="red")
    # per-point health in the file equals the worst agent of the csv rows
    with np.load(ref_dir / store.RESULTS) as data:
        for p in range(6):
            rows = [r for r in read_csv(ref_dir / "metrics.csv") if int(r["point"]) == p]
            worst = max(float(r["residual_max"]) for r in rows)
            assert data["health__residual_max"][p] == worst
            assert data["health__newton_iters_max"][p] == max(
                float(r["newton_iters_max"]) for r in rows
            )


def test_merge_joins_runs(reference, tmp_path):
    ref_dir, _ = reference
    run(_cfg(gamma=[3.0, 7.0]), tmp_path / "b")
    merged = store.merge([ref_dir, tmp_path / "b"])
    assert merged.n_points == 8
    assert merged.coords["run"].tolist() == [0] * 6 + [1] * 2
    assert merged.coords["point"].tolist() == list(range(8))
    assert merged.coords["gamma"].tolist() == [*SIX_GAMMAS, 3.0, 7.0]
    assert merged.axes["gamma"] == [*SIX_GAMMAS, 3.0, 7.0]
    # the command line writes the merged table
    assert merge_cli.main([str(tmp_path / "m"), str(ref_dir), str(tmp_path / "b")]) == 0
    rows = read_csv(tmp_path / "m" / "metrics.csv")
    b_rows = read_csv(tmp_path / "b" / "metrics.csv")
    expected = [{**r, "point": str(6 + i), "run": "1"} for i, r in enumerate(b_rows)]
    assert len(rows) == 8 and rows[6:] == expected  # `run` tells the merged runs apart
    assert jaxugv.load(tmp_path / "m").n_points == 8


def test_merge_pads_runs_with_fewer_agents(reference, tmp_path):
    ref_dir, ref = reference  # one agent
    two = run(_cfg(gamma=[10.0, 25.0], n_agents=2), tmp_path / "two")
    merged = store.merge([ref_dir, tmp_path / "two"])
    n_ref = ref["results"].n_points
    assert (ref["results"].n_agents, merged.n_agents) == (1, 2)
    assert merged.agent_counts.tolist() == [1] * n_ref + [2] * two["results"].n_points
    assert np.all(np.isnan(merged.metrics["err_x"][:n_ref, 1]))  # padding, never a row
    rows = merged.to_rows()
    assert len(rows) == len(ref["rows"]) + len(two["rows"])
    assert [r["err_x"] for r in rows] == [r["err_x"] for r in ref["rows"] + two["rows"]]


def test_unique_points_of_the_thesis_grid():
    cfg = base_config(
        scenario=["ideal", "nominal", "robust"],
        gamma=[2.0, 4.0, 10.0, 25.0],
        apf={"radius": [1.0, 2.0, 3.5], "intensity": [5.0, 10.0, 17.5, 25.0], "placement": "cost"},
    )
    points = study_points(validate(cfg))
    first, inverse = unique_points(points)
    assert len(points) == 144 and len(first) == 72  # 12 ideal + 12 nominal + 48 robust
    assert len(points) * 6 == 864
    assert list(first) == sorted(first)  # first occurrences, in order
    for i, p in enumerate(points):
        q = points[first[inverse[i]]]
        assert (p.scenario, p.gamma, p.seed, p.apf_radius, p.apf_intensity) == (
            q.scenario,
            q.gamma,
            q.seed,
            q.apf_radius,
            q.apf_intensity,
        )
    # a Monte-Carlo grid: the ideal points collapse across seeds too
    cfg["seed"] = [0, 1, 2]
    first, _ = unique_points(study_points(validate(cfg)))
    assert len(first) == 12 + 3 * (12 + 48)


def test_dedup_gives_the_rows_of_the_full_computation(tmp_path, count_calls):
    cfg = _cfg(scenario=["ideal", "nominal", "robust"], gamma=[10.0, 25.0], seed=[1, 2])
    cfg["n_agents"] = 2
    result = run(cfg, tmp_path)
    assert len(result["lanes"]) == 7  # 1 ideal + 2 nominal + 4 robust of 12 points
    assert sum(count_calls) == 8  # 7 lanes in chunks of 2 (the last one padded)
    # every point computed, without de-duplication, in chunks of the same width
    s = validate(cfg)
    points = study_points(s)
    params = stack_params([point_params(s, p) for p in points])
    options = MetricOptions(safety_radius=s.apf.min_search_radius)
    full, _ = run_chunked(make_problem(s), params, chunk_size=2, metric_options=options)
    assert len(result["rows"]) == 12 * 2
    for row in result["rows"]:
        b, a = row["point"], row["agent"]
        for k in PHYSICS:
            np.testing.assert_allclose(row[k], full[k][b, a], rtol=1e-10, atol=1e-10, err_msg=k)
        assert row["status"] == jaxugv.STATUS_NAMES[int(full["status"][b, a])]


def test_chunk_lanes_balances_the_padding():
    assert store.chunk_lanes(72, 64) == 36
    assert store.chunk_lanes(72, 256) == 72
    assert store.chunk_lanes(6012, 128) == 128
    assert store.chunk_lanes(7, None) == 7
    for n in range(1, 60):
        for c in range(1, 20):
            k = store.chunk_lanes(n, c)
            chunks = -(-n // k)
            assert k <= c and chunks == -(-n // c)  # no more chunks than asked for
            assert chunks * k - n < chunks  # padding below one lane per chunk


@pytest.mark.slow
def test_merge_of_jobs_that_set_an_axis_differently_records_it(tmp_path):
    # hydra -m Tp=0.1,0.12: each job has one Tp (no column of its own); the merged results tell
    # the points apart by a Tp coordinate taken from each job's manifest axes, and by `run`
    for tp in (0.1, 0.12):
        run(_cfg(gamma=[10.0, 25.0], Tp=tp), tmp_path / f"tp{tp}")
    merged = store.merge([tmp_path / "tp0.1", tmp_path / "tp0.12"])
    assert merged.coords["Tp"].tolist() == [0.1, 0.1, 0.12, 0.12]
    assert merged.select(Tp=0.12, gamma=25.0).n_points == 1
    assert {"Tp", "run"} <= set(merged.columns)
    assert merged.select(gamma=None).n_points == 0  # None is gamma's missing value: inf


# ------------------------------------------------------------------ the store guards itself
# (numpy only: no JAX compile)
def _manifest(gammas=(2.0, 4.0, 10.0), chunk=2) -> dict:
    """A small manifest shaped like ``jaxugv.studies.run._manifest``'s."""
    return {
        "config": {"study": {"axes": {"gamma": list(gammas)}}, "chunk_size": chunk},
        "n_lanes": len(gammas),
        "chunk_size": chunk,
        "axes": {"gamma": list(gammas)},
        "points": [{"gamma": g, "lane": i} for i, g in enumerate(gammas)],
    }


def _metrics(lanes) -> dict:
    return {"err_x": np.asarray(lanes, dtype=float)[:, None]}


def _held(run_dir) -> bool:
    """Whether this process holds the lock of ``run_dir``."""
    return os.path.realpath(run_dir / store.LOCK) in store._HELD


def _edit_manifest(run_dir, edit) -> None:
    path = run_dir / store.MANIFEST
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))


def _refit(data):  # a consistent forgery: the fingerprint recomputed from the edited config
    data["fingerprint"] = store.fingerprint(data["config"])


@pytest.mark.parametrize(
    "edit, refused",
    [
        (
            lambda d: d["points"][1].update(gamma=99.0),
            r"not what this run writes.*points\.1\.gamma",
        ),
        (lambda d: d["axes"].update(gamma=[99.0]), r"differing: axes\.gamma"),
        (lambda d: d.update(n_lanes=2), r"differing: n_lanes"),
        (lambda d: d.update(version=0), r"differing: version"),
        (
            lambda d: d["config"]["study"]["axes"]["gamma"].__setitem__(0, 99.0),
            r"was edited: its fingerprint \w+ is not that of its config.*study\.axes\.gamma\.0",
        ),
        (lambda d: d.update(fingerprint="0" * 64), r"was edited.*differing from this run's: none"),
        (
            lambda d: (d["config"].update(chunk_size=3), _refit(d)),
            r"holds another study.*differing: chunk_size",
        ),
    ],
    ids=["point", "axes", "n_lanes", "version", "config", "fingerprint", "forged"],
)
def test_an_edited_manifest_is_refused_naming_what_differs(tmp_path, edit, refused):
    with store.RunStore(tmp_path, _manifest()) as first:
        first.save(0, first.lanes(0), _metrics(first.lanes(0)))
    with store.RunStore(tmp_path, _manifest()) as again:  # unedited: resumed
        assert again.skip(0) is not None
    _edit_manifest(tmp_path, edit)
    with pytest.raises(store.StoreError, match=refused) as raised:
        store.RunStore(tmp_path, _manifest())
    assert not _held(tmp_path) and raised.tb  # a refused store releases the lock at once
    with store.RunStore(tmp_path, _manifest(), resume=False) as fresh:  # discards it
        assert fresh.skip(0) is None and fresh.finished() == []
    with store.RunStore(tmp_path, _manifest()):
        pass  # the rewritten manifest resumes again


def test_a_chunk_of_another_study_is_recomputed(tmp_path):
    with store.RunStore(tmp_path / "a", _manifest()) as a:
        a.save(0, a.lanes(0), _metrics(a.lanes(0)))
        assert a.skip(0) is not None
    with store.RunStore(tmp_path / "b", _manifest(gammas=(3.0, 4.0, 10.0))) as b:
        shutil.copy(a.chunk_path(0), b.chunk_path(0))  # the same lanes, another study
        assert b.skip(0) is None and b.resumed == []


_HOLDER = """
import json, sys, time
from jaxugv.results import store
from jaxugv.studies import merge as merge_cli
held = store.RunStore(sys.argv[1], json.loads(sys.argv[2]))
print("locked", flush=True)
time.sleep(120)
"""


def test_a_second_writer_waits_then_is_refused_naming_the_holder(tmp_path, caplog):
    holder = subprocess.Popen(
        [sys.executable, "-c", _HOLDER, str(tmp_path), json.dumps(_manifest())],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        t0 = time.monotonic()
        who = rf"another process \(pid {holder.pid} on {re.escape(socket.gethostname())} since"
        with pytest.raises(store.StoreError, match=who + r".*rerun the same command.*hydra\.run"):
            store.RunStore(tmp_path, _manifest(), lock_timeout=0.3)
        assert time.monotonic() - t0 >= 0.3  # it waited
        assert "waiting up to" in caplog.text
        # the holder is killed while we wait: the kernel drops its lock, none stays stale
        threading.Timer(0.5, holder.kill).start()
        with store.RunStore(tmp_path, _manifest(), lock_timeout=60) as resumed:
            assert holder.poll() is not None  # it got the lock only once the holder died
            assert resumed.finished() == []  # ... and resumed the holder's manifest
        assert f"pid {os.getpid()} on" in (tmp_path / store.LOCK).read_text()
    finally:
        holder.kill()
        holder.wait()


def _locked_elsewhere(run_dir) -> bool:
    """Whether another open file description (as another process has) cannot take the lock."""
    fd = os.open(run_dir / store.LOCK, os.O_RDWR)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return False
    except BlockingIOError:
        return True
    finally:
        os.close(fd)


def test_stores_of_one_process_share_its_lock_until_the_last_is_closed(tmp_path):
    first = store.RunStore(tmp_path, _manifest())
    second = store.RunStore(tmp_path, _manifest(), lock_timeout=0)  # re-entered, no wait
    assert _locked_elsewhere(tmp_path)
    second.close()
    second.close()  # once only
    assert _locked_elsewhere(tmp_path)
    with pytest.raises(store.StoreError, match="closed"):
        second.save(0, second.lanes(0), _metrics(second.lanes(0)))
    first.save(0, first.lanes(0), _metrics(first.lanes(0)))
    del first
    gc.collect()  # a store dropped without close() releases its share too
    assert not _locked_elsewhere(tmp_path) and not _held(tmp_path)


def test_only_own_or_old_temporary_files_are_removed(tmp_path, monkeypatch):
    written = []
    replace = os.replace
    monkeypatch.setattr(os, "replace", lambda src, dst: (written.append(src), replace(src, dst)))
    store.RunStore(tmp_path, _manifest()).close()
    mine = f".{os.getpid()}@{socket.gethostname()}."
    assert mine in Path(written[0]).name and Path(written[0]).name.startswith(".study.json.")
    old = time.time() - store.STALE_TMP_S - 60
    files = {}
    for folder in (tmp_path, tmp_path / store.CHUNKS):
        for kind, owner in (("mine", mine), ("other", ".1@elsewhere."), ("old", ".1@elsewhere.")):
            files[folder, kind] = folder / f".chunk_00000.npz{owner}{kind}.tmp"
            files[folder, kind].write_bytes(b"partial")
        os.utime(files[folder, "old"], (old, old))
    store.RunStore(tmp_path, _manifest()).close()
    left = {key for key, path in files.items() if path.exists()}
    assert left == {(tmp_path, "other"), (tmp_path / store.CHUNKS, "other")}


def _no_space(fh=None, *args, **kwargs):
    if hasattr(fh, "write"):
        fh.write(b"half a file")
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


def _temp_files(run_dir) -> list:
    return sorted(run_dir.rglob("*.tmp"))


def test_a_full_disk_is_a_store_error_and_leaves_nothing_half_written(tmp_path, monkeypatch):
    health = ("status", "newton_iters_max", "newton_iters_mean", "residual_max")
    results = store.StudyResults({"point": np.arange(1)}, {k: np.zeros((1, 1)) for k in health})
    advice = r"No space left on device: free space .* hydra\.run\.dir=DIR.*resume"
    with store.RunStore(tmp_path, _manifest()) as run_store:
        monkeypatch.setattr(np, "savez", _no_space)
        with pytest.raises(store.StoreError, match=r"chunk_00000\.npz: " + advice):
            run_store.save(0, run_store.lanes(0), _metrics(run_store.lanes(0)))
        with pytest.raises(store.StoreError, match=r"results\.npz: " + advice):
            store.write_results(tmp_path, results)
        monkeypatch.setattr(csv, "writer", lambda fh: SimpleNamespace(writerow=_no_space))
        with pytest.raises(store.StoreError, match=r"metrics\.csv: " + advice):
            store.write_csv(tmp_path / "metrics.csv", [], ["a"])
        with pytest.raises(store.StoreError, match=r"metrics\.csv: " + advice):
            store.write_metrics_csv(tmp_path / "metrics.csv", results)
        assert _temp_files(tmp_path) == [] and run_store.finished() == []
    assert not (tmp_path / store.RESULTS).exists() and not (tmp_path / "metrics.csv").exists()


@pytest.mark.parametrize("code", [errno.EROFS, errno.EACCES])
def test_a_read_only_run_dir_is_a_store_error(tmp_path, monkeypatch, code):
    def read_only(src, dst):
        raise OSError(code, os.strerror(code), str(dst))

    monkeypatch.setattr(os, "replace", read_only)
    with pytest.raises(store.StoreError, match=r"cannot write .*study\.json: .*make it writable"):
        store.RunStore(tmp_path, _manifest())
    assert _temp_files(tmp_path) == [] and not _held(tmp_path)
    opened = os.open

    def no_lock_file(path, *args, **kwargs):  # the lock file is the first write of a store
        if str(path).endswith(store.LOCK):
            raise OSError(code, os.strerror(code), str(path))
        return opened(path, *args, **kwargs)

    monkeypatch.setattr(os, "open", no_lock_file)
    with pytest.raises(store.StoreError, match=r"\.store\.lock: .*hydra\.run\.dir=DIR"):
        store.RunStore(tmp_path / "new", _manifest())


def test_other_os_errors_are_raised_as_they_are(tmp_path, monkeypatch):
    def broken(fh, *args, **kwargs):
        raise OSError(errno.EIO, os.strerror(errno.EIO))

    monkeypatch.setattr(np, "savez", broken)
    with store.RunStore(tmp_path, _manifest()) as run_store:
        with pytest.raises(OSError, match="Input/output") as raised:
            run_store.save(0, run_store.lanes(0), _metrics(run_store.lanes(0)))
        assert not isinstance(raised.value, store.StoreError)
    assert store.unwritable(raised.value) is None
    assert _temp_files(tmp_path) == []


def test_entry_points_turn_unwritable_errors_into_one_line(tmp_path, caplog):
    log = logging.getLogger("test_store")
    with pytest.raises(SystemExit, match=r"^cannot write /x/y: No space left on device: free"):
        with runtime.reported_errors(log, tmp_path):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), "/x/y")
    with pytest.raises(OSError, match="Input/output"):
        with runtime.reported_errors(log, tmp_path):
            raise OSError(errno.EIO, os.strerror(errno.EIO))


_HYDRA_APP = """
import errno, logging, sys
import hydra
from jaxugv.runtime.host import run_entry_point

def read_only(self):  # hydra's log file in a read-only run directory
    raise OSError(errno.EROFS, "Read-only file system", self.baseFilename)

if sys.argv.pop(1) == "read-only":
    logging.FileHandler._open = read_only

@hydra.main(config_path=None, config_name=None, version_base="1.3")
def main(cfg):
    print("task ran")

run_entry_point(main)
"""


def test_a_run_dir_hydra_cannot_write_is_one_line_naming_it(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}

    def app(*args):
        cmd = [sys.executable, "-c", _HYDRA_APP, *args, f"hydra.run.dir={tmp_path / 'run'}"]
        return subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=120)

    proc = app("read-only")
    assert proc.returncode == 1 and "task ran" not in proc.stdout
    [line] = proc.stderr.strip().splitlines()
    assert re.fullmatch(
        f"run directory: cannot write {re.escape(str(tmp_path / 'run'))}/[^/]+\\.log: Read-only"
        r" file system: make it writable, or write elsewhere \(entry points: hydra\.run\.dir=DIR,"
        r" hydra\.sweep\.dir=DIR with -m\)",
        line,
    ), line
    assert app("writable").stdout.strip() == "task ran"
    other = app("writable", "nosuch=1")  # any other error: reported by hydra, as before
    assert other.returncode == 1 and "Traceback" not in other.stderr
    assert "Could not override 'nosuch'" in other.stderr and "HYDRA_FULL_ERROR" in other.stderr


def _load_arrays(run_dir: Path) -> dict:
    with np.load(run_dir / "results.npz") as data:
        return {k: data[k] for k in data.files}


def test_shards_merge_into_the_unsharded_study(reference, half, tmp_path, count_calls):
    """``shard=k num_shards=3``: job k runs the k-th block of the 6 distinct lanes (2 each);
    ``merge`` of the three is the unsharded study, bit for bit (rows, arrays, point numbers),
    and so is the merge of the two halves of ``num_shards=2``, in any order. (A shard resumes
    like the whole study: :class:`TestResume`.)"""
    ref_dir, ref = reference
    dirs = [tmp_path / f"shard{k}" for k in range(3)]
    for k, d in enumerate(dirs):
        part = run(_cfg(gamma=SIX_GAMMAS, shard=k, num_shards=3), d)
        assert [p.gamma for p in part["points"]] == SIX_GAMMAS[2 * k : 2 * k + 2]
    assert count_calls == [2, 2, 2]  # every lane computed once, in its own shard
    out = tmp_path / "merged"
    assert merge_cli.main([str(out), str(tmp_path / "shard*")]) == 0  # a glob, quoted
    assert (out / "metrics.csv").read_bytes() == (ref_dir / "metrics.csv").read_bytes()
    merged, single = _load_arrays(out), _load_arrays(ref_dir)
    assert sorted(merged) == sorted(single)
    for key, value in single.items():
        np.testing.assert_array_equal(merged[key], value, err_msg=key)

    run(_cfg(gamma=SIX_GAMMAS, shard=0, num_shards=2), tmp_path / "half0")
    halves = store.merge([half[0], tmp_path / "half0"])  # any order
    for key, value in ref["results"].metrics.items():
        np.testing.assert_array_equal(halves.metrics[key], value, err_msg=key)
    assert halves.coords["point"].tolist() == list(range(6)) and "run" not in halves.coords


def test_a_merge_of_shards_names_the_missing_the_repeated_and_another_study(tmp_path):
    dirs = [tmp_path / f"s{k}" for k in range(3)]
    for k in (0, 2):
        run(_cfg(gamma=SIX_GAMMAS, shard=k, num_shards=3), dirs[k])
    run(_cfg(gamma=SIX_GAMMAS, shard=1, num_shards=3, t_stop=0.1), dirs[1])  # another study
    with pytest.raises(store.StoreError, match=r"shard 1 of 3 of the study in .*s0 is missing"):
        store.merge([dirs[0], dirs[2]])
    with pytest.raises(store.StoreError, match=r"shard 0 of 3 is given twice"):
        store.merge([dirs[0], dirs[0], dirs[2]])
    another = r"is missing; shards of another study: .*s1 \(.*t_stop"
    with pytest.raises(store.StoreError, match=another):
        store.merge(dirs)


@pytest.mark.parametrize(
    ("keys", "message"),
    [
        ({"shard": 3, "num_shards": 3}, "config key 'shard' = 3: must be < num_shards = 3"),
        ({"num_shards": 0}, "config key 'num_shards' = 0: must be >= 1"),
        ({"shard": 0, "num_shards": 7}, "'num_shards' = 7: must be <= the study's 6 distinct"),
    ],
)
def test_bad_shards_are_refused_before_compiling(keys, message, tmp_path, request):
    jax.clear_caches()  # no executable cached by an earlier test: every compile is seen
    request.getfixturevalue("no_compile")
    with pytest.raises(ConfigError, match=re.escape(message)):
        run(_cfg(gamma=SIX_GAMMAS, **keys), tmp_path)
    assert not list(tmp_path.iterdir())  # nothing written
