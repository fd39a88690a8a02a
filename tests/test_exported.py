"""The disk cache of exported chunk programs: a hit skips tracing and changes no bit; anything
that decides the program (structure, code, versions) misses; a corrupt entry falls back."""

import dataclasses
import hashlib
import json
import logging
import os
import subprocess
import sys

import jax
import numpy as np
import pytest
from conftest import ROOT
from scenarios import ROBUST_REF, scenario, stack
from tests_support import base_config

import jaxugv
from jaxugv.runtime import chunks as study
from jaxugv.runtime import exported
from jaxugv.runtime.chunks import run_chunked
from jaxugv.runtime.host import EXPORTED, enable_compilation_cache, export_dir
from jaxugv.studies import run

# The smallest closed loop that still solves the min-max game (lane 0) and plain NMPC (lane 1):
# one agent, three samples, a short Newton (about 2.5 s to compile, 1.3 s to trace).
PROBLEM = jaxugv.Problem(
    n_agents=1, n_steps=3, solver={"horizon_steps": 4, "max_iter": 3, "method": "newton"}
)
W = jaxugv.thesis_disturbance(42)
PARAMS = stack([scenario(1, w=W, inv_gamma=1 / 10, master_ref=ROBUST_REF), scenario(1)])
ARGS = (study.take_lanes(PARAMS, np.arange(2)),)  # one chunk, as run_chunked passes it
STATIC = {"problem": PROBLEM, "metrics_only": True}


@pytest.fixture(scope="module")
def plain():
    """Metrics of the plain jit (no export), one device."""
    metrics, _ = run_chunked(PROBLEM, PARAMS)
    return metrics


@pytest.fixture
def traces(monkeypatch):
    """Counts the traces of the lane function (``compiled_batch`` rebuilt around a counter)."""
    calls = []
    original = study.simulate_metrics

    def counted(*args, **kwargs):
        calls.append(1)
        return original(*args, **kwargs)

    monkeypatch.setattr(study, "simulate_metrics", counted)
    study.compiled_batch.cache_clear()
    yield calls
    study.compiled_batch.cache_clear()


def _plain_fn():
    return study.compiled_batch(PROBLEM, (False,) * len(PARAMS), 1)


def _entries(directory):
    return sorted(directory.glob(f"*{exported.SUFFIX}"))


def test_a_hit_skips_tracing_and_is_bitwise_identical(plain, tmp_path, traces):
    miss, _ = run_chunked(PROBLEM, PARAMS, export_dir=str(tmp_path))
    assert len(traces) == 1 and len(_entries(tmp_path)) == 1
    study.compiled_batch.cache_clear()  # a fresh process, as far as the caches go
    hit, _ = run_chunked(PROBLEM, PARAMS, export_dir=str(tmp_path))
    assert len(traces) == 1  # loaded: the lane function was not traced
    assert len(_entries(tmp_path)) == 1
    assert set(hit) == set(plain) == set(miss)
    for k in plain:  # the same program: every bit equal, nan included
        assert np.array_equal(hit[k], plain[k], equal_nan=True), k
        assert np.array_equal(miss[k], plain[k], equal_nan=True), k
        assert hit[k].dtype == plain[k].dtype, k


def test_a_program_exports_to_the_process_folder_once_it_has_one(tmp_path, traces, monkeypatch):
    # exported.program (the studies' own programs): plain while the process has no compilation
    # cache, exported from the first call after one opens, loaded by a fresh wrapper (a
    # fresh process), the same bits all along
    monkeypatch.setattr(exported, "_PROCESS_DIRECTORY", [None])
    enable_compilation_cache(None)  # off: no folder
    fn = exported.program(_plain_fn(), STATIC)
    off = fn(*ARGS)
    assert len(traces) == 1 and not any(tmp_path.iterdir())
    monkeypatch.setattr(exported, "_PROCESS_DIRECTORY", [str(tmp_path)])  # as a study sets it
    on = fn(*ARGS)
    assert len(_entries(tmp_path)) == 1
    study.compiled_batch.cache_clear()  # a fresh process, as far as the caches go
    traced = len(traces)
    again = exported.program(_plain_fn(), STATIC)(*ARGS)
    assert len(traces) == traced  # loaded: the fresh function was not traced
    for k in off:
        assert np.array_equal(on[k], off[k], equal_nan=True), k
        assert np.array_equal(again[k], off[k], equal_nan=True), k


def test_b_structure_change_misses(tmp_path):
    _, first, hit = exported.load_or_export(_plain_fn(), ARGS, STATIC, tmp_path)
    assert not hit
    _, again, hit = exported.load_or_export(_plain_fn(), ARGS, STATIC, tmp_path)
    assert hit and again == first
    changed = {**STATIC, "problem": PROBLEM.replace(solver={"max_iter": 4})}  # a Problem field
    _, second, hit = exported.load_or_export(_plain_fn(), ARGS, changed, tmp_path)
    assert not hit and second != first and len(_entries(tmp_path)) == 2
    # another agent count: other shapes and another Problem, so another key (not exported)
    two = study.take_lanes(stack([scenario(2), scenario(2)]), np.arange(2))
    wider = {**STATIC, "problem": PROBLEM.replace(n_agents=2)}
    assert exported.entry_key((two,), wider) != exported.entry_key(ARGS, STATIC)
    assert exported.entry_key((two,), STATIC) != exported.entry_key(ARGS, STATIC)
    assert exported.entry_key(ARGS, wider) != exported.entry_key(ARGS, STATIC)


def test_c_code_or_version_change_misses(tmp_path, monkeypatch):
    key = exported.entry_key(ARGS, STATIC)
    _, first, _ = exported.load_or_export(_plain_fn(), ARGS, STATIC, tmp_path)
    monkeypatch.setattr(exported, "source_digest", lambda: "an edited jaxugv")
    assert exported.entry_key(ARGS, STATIC) != key
    _, second, hit = exported.load_or_export(_plain_fn(), ARGS, STATIC, tmp_path)
    assert not hit and second != first
    monkeypatch.undo()
    assert exported.entry_key(ARGS, STATIC) == key
    monkeypatch.setattr(jax, "__version__", "0.0.0")
    assert exported.entry_key(ARGS, STATIC) != key


def test_d_corrupt_entry_falls_back_and_is_overwritten(tmp_path, caplog):
    _, path, _ = exported.load_or_export(_plain_fn(), ARGS, STATIC, tmp_path)
    whole = path.read_bytes()
    path.write_bytes(whole[:-100] + bytes(100))  # damaged payload: the checksum fails
    with caplog.at_level(logging.WARNING, logger="jaxugv.runtime.exported"):
        _, again, hit = exported.load_or_export(_plain_fn(), ARGS, STATIC, tmp_path)
    assert not hit and again == path and "corrupt" in caplog.text
    assert path.read_bytes() == whole  # rewritten whole
    assert exported.load_or_export(_plain_fn(), ARGS, STATIC, tmp_path)[2]
    # a whole file (checksum right) that is no Exported: unreadable, so a miss, no crash
    junk = b"not an exported function"
    path.write_bytes(exported.MAGIC + hashlib.sha256(junk).digest() + junk)
    assert exported._read(path) is None


def test_unexportable_function_or_static_runs_traced(tmp_path, caplog):
    def host(x):
        return x * 2.0

    callback = jax.jit(lambda x: jax.pure_callback(host, jax.typeof(x), x) + 1.0)
    double = jax.jit(lambda x: 2.0 * x)
    x = np.arange(3.0)
    with caplog.at_level(logging.WARNING, logger="jaxugv.runtime.exported"):
        out = exported.cached_export(callback, {"f": "callback"}, tmp_path)(x)
        np.testing.assert_array_equal(out, 2.0 * x + 1.0)  # exact: one multiply, one add
        assert "not exported" in caplog.text
        caplog.clear()
        out = exported.cached_export(double, {"f": object()}, tmp_path)(x)  # no stable key
        np.testing.assert_array_equal(out, 2.0 * x)
        assert "Unkeyable" in caplog.text
    assert not _entries(tmp_path)


def test_sources_edited_while_the_process_runs_refuse_the_cache(tmp_path, caplog, monkeypatch):
    from jaxugv.runtime import sources

    # the snapshot is taken before any other jaxugv module is read (sys.modules keeps the order)
    order = [name for name in sys.modules if name.startswith("jaxugv.")]
    assert order[:2] == ["jaxugv.runtime", "jaxugv.runtime.sources"]
    assert sources.edited_since_start() == []
    key = exported.entry_key(ARGS, STATIC)
    size, mtime = sources.SNAPSHOT["ocp/pmp.py"]
    monkeypatch.setitem(sources.SNAPSHOT, "ocp/pmp.py", (size, mtime - 1))  # as if touched since
    monkeypatch.setitem(sources.SNAPSHOT, "ocp/removed.py", (1, 1))  # as if removed since
    assert sources.edited_since_start() == ["ocp/pmp.py", "ocp/removed.py"]
    with pytest.raises(exported.Unkeyable, match=r"edited since .*ocp/pmp\.py, ocp/removed\.py"):
        exported.entry_key(ARGS, STATIC)
    double = jax.jit(lambda x: 2.0 * x)
    with caplog.at_level(logging.WARNING, logger="jaxugv.runtime.exported"):
        out = exported.cached_export(double, {"f": "double"}, tmp_path)(np.arange(3.0))
    np.testing.assert_array_equal(out, 2.0 * np.arange(3.0))
    assert "ocp/pmp.py" in caplog.text and not _entries(tmp_path)  # traced, nothing written
    monkeypatch.undo()
    assert exported.entry_key(ARGS, STATIC) == key


def test_describe_is_by_value():
    text = exported.describe(PROBLEM)
    assert "0x" not in text and "jaxugv.models.dynamics.ugv" in text  # functions by name
    assert text == exported.describe(dataclasses.replace(PROBLEM))  # an equal copy
    assert text != exported.describe(PROBLEM.replace(solver={"tol": 1e-9}))
    with pytest.raises(exported.Unkeyable):
        exported.describe(object())


def test_code_outside_jaxugv_is_never_keyed():
    """A model of one's own: its source, and what it calls, is not in the key, so a program
    using it must be traced every time, never loaded stale after an edit."""

    def my_field(s, u, w, d):  # noqa: ARG001 (stands for a user's vector field)
        return jaxugv.THESIS.vector_field(s, u, w, d)

    mine = dataclasses.replace(jaxugv.THESIS, name="mine", vector_field=my_field)
    with pytest.raises(exported.Unkeyable, match="test_exported"):
        exported.describe(PROBLEM.replace(model=mine))
    with pytest.raises(exported.Unkeyable):
        exported.describe(type("Local", (), {"__module__": "my_models"}))


# Runs in a child process: XLA_FLAGS must be set before JAX starts.
SHARDED = r"""
import json, sys
sys.path[:0] = [{root!r}, {tests!r}]
import numpy as np
from jaxugv.runtime.chunks import run_chunked
from test_exported import PARAMS, PROBLEM
m, _ = run_chunked(PROBLEM, PARAMS, devices=2, export_dir={directory!r})
print(json.dumps({{k: np.asarray(v, float).tolist() for k, v in m.items()}}))
"""


def test_sharded_program_is_exported_for_its_device_count(plain, tmp_path):
    code = SHARDED.format(root=str(ROOT), tests=str(ROOT / "tests"), directory=str(tmp_path))
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    proc = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=600
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    (entry,) = _entries(tmp_path)
    assert exported._read(entry).nr_devices == 2  # one program for the 2-device mesh
    for key, ref in plain.items():  # as tests/test_sharding.py compares device counts
        if key == "status":
            np.testing.assert_array_equal(got[key], ref)
        elif not key.startswith("newton_iters"):  # counts may differ at the tolerance
            np.testing.assert_allclose(got[key], ref, rtol=1e-10, atol=1e-10, err_msg=key)


def test_entry_points_pass_the_folder_beside_the_compile_cache(monkeypatch, tmp_path):
    assert export_dir(None) is None
    assert export_dir("~/xla") == os.path.join(os.path.expanduser("~/xla"), EXPORTED)
    seen = {}

    def capture(*args, **kwargs):
        seen.update(kwargs)
        raise KeyError("captured")  # stop before anything compiles

    monkeypatch.setattr(run, "enable_compilation_cache", lambda path: None)  # jax's config kept
    monkeypatch.setattr(run, "run_chunked", capture)
    cache = str(tmp_path / "xla")
    cfg = base_config(n_agents=1, t_stop=0.01, plots=False, progress=False)
    with pytest.raises(KeyError, match="captured"):
        run.run({**cfg, "compilation_cache": cache}, tmp_path / "run")
    assert seen["export_dir"] == export_dir(cache)
    with pytest.raises(KeyError, match="captured"):
        run.run({**cfg, "compilation_cache": None}, tmp_path / "run_off")
    assert seen["export_dir"] is None


def test_a_compile_cache_the_process_has_is_kept(tmp_path, caplog):
    """``enable_compilation_cache`` opens its directory only in a process that has no cache:
    JAX keeps the directory of its first compile, so a second directory would only change the
    keys of what follows. The one it keeps keeps its thresholds; the log names the other. The
    studies' exported programs go beside the first one (``exported.process_directory``)."""
    keys = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs")
    before = {key: getattr(jax.config, key) for key in keys}
    first, second = tmp_path / "first", tmp_path / "second"
    folder = exported.process_directory()
    try:
        jax.config.update("jax_compilation_cache_dir", None)
        exported._PROCESS_DIRECTORY[0] = None
        enable_compilation_cache(str(first))
        assert jax.config.jax_compilation_cache_dir == str(first) and first.is_dir()
        assert exported.process_directory() == export_dir(str(first))  # the studies' exports
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.25)
        with caplog.at_level(logging.INFO, logger="jaxugv.runtime.host"):
            enable_compilation_cache(str(second))
        assert jax.config.jax_compilation_cache_dir == str(first) and not second.exists()
        assert jax.config.jax_persistent_cache_min_compile_time_secs == 0.25
        assert f"compilation_cache={second} not opened" in caplog.text
        assert exported.process_directory() == export_dir(str(first))
        enable_compilation_cache(str(first))  # the same directory: kept as it is, quietly
        assert jax.config.jax_persistent_cache_min_compile_time_secs == 0.25
        assert caplog.text.count("not opened") == 1
    finally:
        exported._PROCESS_DIRECTORY[0] = folder
        for key, value in before.items():
            jax.config.update(key, value)


def test_locations_without_tracebacks_change_no_bit(plain):
    """The entry points' MLIR locations without Python tracebacks
    (:func:`jaxugv.runtime.host.lean_locations`) shrink the program's metadata only: the
    results are bitwise those of JAX's default."""
    chunk = study.compiled_batch.__wrapped__(PROBLEM, (False,) * len(PARAMS), 1)
    before = jax.config.jax_traceback_in_locations_limit
    texts, outs = [], []
    try:
        for limit in (10, 0):
            jax.config.update("jax_traceback_in_locations_limit", limit)
            lowered = jax.jit(lambda p: chunk(p)).lower(*ARGS)  # a fresh jit: no cached lowering
            texts.append(lowered.as_text(debug_info=True))
            outs.append(jax.device_get(lowered.compile()(*ARGS)))
    finally:
        jax.config.update("jax_traceback_in_locations_limit", before)
    assert len(texts[1]) < len(texts[0])  # the tracebacks were there, and are gone
    for key, ref in outs[0].items():
        np.testing.assert_array_equal(outs[1][key], ref, err_msg=key)
        np.testing.assert_array_equal(outs[1][key][:2], plain[key], err_msg=key)


def test_lean_locations_keeps_a_limit_set_in_the_environment(monkeypatch):
    """:func:`jaxugv.runtime.host.lean_locations`: 0 by default, the environment's value wins."""
    from jaxugv.runtime import host

    before = jax.config.jax_traceback_in_locations_limit
    try:
        jax.config.update("jax_traceback_in_locations_limit", 7)
        monkeypatch.setenv(host.LOCATIONS_ENV, "7")
        host.lean_locations()
        assert jax.config.jax_traceback_in_locations_limit == 7
        monkeypatch.delenv(host.LOCATIONS_ENV)
        host.lean_locations()
        assert jax.config.jax_traceback_in_locations_limit == 0
    finally:
        jax.config.update("jax_traceback_in_locations_limit", before)
