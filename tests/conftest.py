"""Shared test set-up: float64 (via jaxugv), strict rank promotion, repo root importable, a
compilation cache kept from run to run for the in-process tests and the command lines they
start (with the studies' exported programs), and the ``no_compile`` fixture (XLA's compile
entry point raises: "refused before compiling")."""

import atexit
import os
import shutil
import sys
import tempfile
from pathlib import Path

import jax
import pytest
import tests_support
from jax._src import compiler
from tests_support import ROOT

sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import jaxugv  # noqa: E402,F401  (enables float64)
from jaxugv.runtime.host import enable_compilation_cache  # noqa: E402

jax.config.update("jax_numpy_rank_promotion", "raise")


#: The suite's persistent compilation cache, kept from one run of the suite to the next
#: (``$JAXUGV_TEST_XLA_CACHE``; ``off``: none). Never the user's ``~/.cache/jaxugv``.
TEST_XLA_CACHE = os.environ.get("JAXUGV_TEST_XLA_CACHE", "~/.cache/jaxugv-tests/xla")
PERSISTENT = TEST_XLA_CACHE.lower() not in ("", "off", "none", "null")
CACHE_CAP = 3 * 1024**3  # bytes kept at the start of a session (the least recently used go)


#: JAX's settings of the suite's cache: its directory, keys stable from run to run (no GPU
#: cache folders in the compile options: JAX writes their paths there), every program kept, the
#: eager ops' too (about 1,100 compiles under 0.1 s, 40 s of a slow file set's 190 s when
#: warm). A rerun of unchanged code loads what an earlier run compiled, a change compiles what
#: it changed (JAX's key: the HLO without locations, compile options, jaxlib, device, XLA flags).
CACHE_SETTINGS = {
    "jax_compilation_cache_dir": os.path.expanduser(TEST_XLA_CACHE),
    "jax_persistent_cache_enable_xla_caches": "none",
    "jax_persistent_cache_min_compile_time_secs": 0.0,
}


def _use_the_cache() -> None:
    """The suite's cache for the in-process tests (set before anything compiles; their study
    runs keep it: :func:`jaxugv.runtime.host.enable_compilation_cache`) and, through the
    environment the pytest process leaves to its xdist workers and their subprocesses, for
    the scripts and command lines they start: ``JAX_*`` variables, and the entry points'
    ``compilation_cache`` (``$JAXUGV_COMPILATION_CACHE``), so a rerun also loads their
    exported programs (keyed by jaxugv's source: an edit traces again). The pytest process
    trims the cache to :data:`CACHE_CAP` once per session: JAX's own size cap rescans the
    whole directory under a lock at every write. With the cache off, the command lines share
    a fresh directory of the session, removed at exit. Settings: :data:`CACHE_SETTINGS`."""
    if not PERSISTENT:
        if "JAXUGV_COMPILATION_CACHE" not in os.environ:
            directory = tempfile.mkdtemp(prefix="jaxugv-tests-xla-")
            atexit.register(shutil.rmtree, directory, ignore_errors=True)
            os.environ["JAXUGV_COMPILATION_CACHE"] = directory
        return  # the in-process studies keep no cache (tests_support.STUDY_CACHE)
    directory = CACHE_SETTINGS["jax_compilation_cache_dir"]
    if "JAXUGV_COMPILATION_CACHE" not in os.environ:  # the pytest process: once per session
        _keep_recent(Path(directory), CACHE_CAP)
        os.environ["JAXUGV_COMPILATION_CACHE"] = directory
    Path(directory).mkdir(parents=True, exist_ok=True)
    for key, value in CACHE_SETTINGS.items():
        os.environ[key.upper()] = str(value)
        jax.config.update(key, value)
    enable_compilation_cache(directory)  # opened above: sets the studies' export folder
    tests_support.STUDY_CACHE = directory  # and the in-process studies' compilation_cache


def _keep_recent(folder: Path, cap: int) -> None:
    """Remove the files under ``folder`` least recently written or read (a read moves the
    access time at least once a day) beyond ``cap`` bytes in all."""
    stats = [(file, file.stat()) for file in folder.rglob("*") if file.is_file()]
    stats.sort(key=lambda item: max(item[1].st_atime, item[1].st_mtime), reverse=True)
    total = 0
    for file, stat in stats:
        total += stat.st_size
        if total > cap:
            file.unlink(missing_ok=True)


_use_the_cache()


@pytest.fixture
def no_compile(monkeypatch):
    """Make any XLA compile (a jitted call, an eager jnp op) raise ``AssertionError``: a test
    that claims "before compiling" uses it, so a check that came after a compile fails it."""

    def boom(*args, **kwargs):
        raise AssertionError("compiled before the config was refused")

    monkeypatch.setattr(compiler, "compile_or_get_cached", boom)
