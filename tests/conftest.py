"""Shared test set-up: float64 (via jaxugv), strict rank promotion, repo root importable, a
compilation cache of the session for its command-line runs, a persistent one for the in-process
tests, and the ``no_compile`` fixture (XLA's compile entry point raises: "refused before
compiling")."""

import atexit
import os
import shutil
import sys
import tempfile
from pathlib import Path

import jax
import pytest
from jax._src import compiler

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import jaxugv  # noqa: E402,F401  (enables float64)
from jaxugv.runtime.host import enable_compilation_cache  # noqa: E402

jax.config.update("jax_numpy_rank_promotion", "raise")


def _session_compilation_cache() -> None:
    """The entry points' ``compilation_cache`` (``$JAXUGV_COMPILATION_CACHE``) for the command
    lines this session runs: a fresh directory made by the pytest process, inherited by its
    xdist workers and their subprocesses, removed when it exits. The runs share the programs
    they compile among themselves, and never read or write the user's ``~/.cache/jaxugv``: a
    run of the suite sees nothing from an earlier one (the tests of cold and warm starts rely
    on it)."""
    if "JAXUGV_COMPILATION_CACHE" not in os.environ:
        directory = tempfile.mkdtemp(prefix="jaxugv-tests-xla-")
        os.environ["JAXUGV_COMPILATION_CACHE"] = directory
        atexit.register(shutil.rmtree, directory, ignore_errors=True)


#: JAX's persistent compilation cache of the in-process tests, kept from one run of the suite
#: to the next (``$JAXUGV_TEST_XLA_CACHE``; ``off`` disables it).
TEST_XLA_CACHE = os.environ.get("JAXUGV_TEST_XLA_CACHE", "~/.cache/jaxugv-tests/xla")


def _persistent_test_cache() -> None:
    """The in-process tests' programs in :data:`TEST_XLA_CACHE`, set before anything compiles:
    a rerun of unchanged code loads what an earlier run compiled, a change compiles what it
    changed (JAX's key: the HLO without locations, compile options, jaxlib, device, XLA flags).
    Every program is kept, the eager ops' too (about 1,100 compiles under 0.1 s, 40 s of a
    slow file set's 190 s when warm). The in-process study runs keep this cache
    (:func:`jaxugv.runtime.host.enable_compilation_cache`). Keys stable from run to run need
    no GPU cache folders in the compile options: JAX writes their paths there. Never the
    user's cache; at most 2 GiB, the least recently used programs evicted (with ``filelock``,
    which JAX needs for that)."""
    if TEST_XLA_CACHE.lower() in ("", "off", "none", "null"):
        return
    enable_compilation_cache(TEST_XLA_CACHE)
    jax.config.update("jax_persistent_cache_enable_xla_caches", "none")
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_compilation_cache_max_size", 2 * 1024**3)


_session_compilation_cache()
_persistent_test_cache()


@pytest.fixture
def no_compile(monkeypatch):
    """Make any XLA compile (a jitted call, an eager jnp op) raise ``AssertionError``: a test
    that claims "before compiling" uses it, so a check that came after a compile fails it."""

    def boom(*args, **kwargs):
        raise AssertionError("compiled before the config was refused")

    monkeypatch.setattr(compiler, "compile_or_get_cached", boom)
