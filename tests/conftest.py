"""Shared test set-up: float64 (via jaxugv), strict rank promotion, repo root importable, a
compilation cache kept from run to run for the in-process tests and the command lines they
start, and the ``no_compile`` fixture (XLA's compile entry point raises: "refused before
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
from jaxugv.runtime.host import EXPORTED, enable_compilation_cache  # noqa: E402

jax.config.update("jax_numpy_rank_promotion", "raise")


#: The suite's persistent compilation cache, kept from one run of the suite to the next
#: (``$JAXUGV_TEST_XLA_CACHE``; ``off``: none). Never the user's ``~/.cache/jaxugv``.
TEST_XLA_CACHE = os.environ.get("JAXUGV_TEST_XLA_CACHE", "~/.cache/jaxugv-tests/xla")
PERSISTENT = TEST_XLA_CACHE.lower() not in ("", "off", "none", "null")
EXPORTED_CAP = 1024**3  # bytes of serialized programs kept (the oldest go first)


def _command_line_cache() -> None:
    """The entry points' ``compilation_cache`` (``$JAXUGV_COMPILATION_CACHE``) for the command
    lines this session runs, set by the pytest process and inherited by its xdist workers and
    their subprocesses: :data:`TEST_XLA_CACHE`, so a rerun finds their compiled and exported
    programs (keyed by jaxugv's source: an edit traces again; the oldest beyond
    :data:`EXPORTED_CAP` removed here), or with it off a fresh directory removed at exit."""
    if "JAXUGV_COMPILATION_CACHE" in os.environ:
        return
    if not PERSISTENT:
        directory = tempfile.mkdtemp(prefix="jaxugv-tests-xla-")
        atexit.register(shutil.rmtree, directory, ignore_errors=True)
    else:
        directory = os.path.expanduser(TEST_XLA_CACHE)
        _keep_newest(Path(directory) / EXPORTED, EXPORTED_CAP)
    os.environ["JAXUGV_COMPILATION_CACHE"] = directory


def _keep_newest(folder: Path, cap: int) -> None:
    """Remove the oldest files of ``folder`` (by modification time) beyond ``cap`` bytes."""
    files = sorted(folder.glob("*"), key=lambda f: f.stat().st_mtime, reverse=True)
    total = 0
    for file in files:
        total += file.stat().st_size
        if total > cap:
            file.unlink(missing_ok=True)


def _in_process_cache() -> None:
    """The in-process tests' programs in :data:`TEST_XLA_CACHE` too, set before anything
    compiles: a rerun of unchanged code loads what an earlier run compiled, a change compiles
    what it changed (JAX's key: the HLO without locations, compile options, jaxlib, device,
    XLA flags). Every program is kept, the eager ops' too (about 1,100 compiles under 0.1 s,
    40 s of a slow file set's 190 s when warm). The in-process study runs keep this cache
    (:func:`jaxugv.runtime.host.enable_compilation_cache`). Keys stable from run to run need
    no GPU cache folders in the compile options: JAX writes their paths there. At most 2 GiB,
    the least recently used programs evicted (with ``filelock``, which JAX needs for that)."""
    if not PERSISTENT:
        return
    enable_compilation_cache(TEST_XLA_CACHE)
    jax.config.update("jax_persistent_cache_enable_xla_caches", "none")
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_compilation_cache_max_size", 2 * 1024**3)


_command_line_cache()
_in_process_cache()


@pytest.fixture
def no_compile(monkeypatch):
    """Make any XLA compile (a jitted call, an eager jnp op) raise ``AssertionError``: a test
    that claims "before compiling" uses it, so a check that came after a compile fails it."""

    def boom(*args, **kwargs):
        raise AssertionError("compiled before the config was refused")

    monkeypatch.setattr(compiler, "compile_or_get_cached", boom)
