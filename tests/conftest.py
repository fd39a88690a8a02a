"""Shared test set-up: float64 (via jaxugv), strict rank promotion, repo root importable, a
compilation cache of the session for its command-line runs, and the ``no_compile`` fixture
(XLA's compile entry point raises: "refused before compiling")."""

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
    """One persistent compilation cache for the whole session: the entry points'
    ``compilation_cache`` (``$JAXUGV_COMPILATION_CACHE``) for the command lines it runs, and
    JAX's cache for the in-process tests, as the entry points set it
    (:func:`jaxugv.runtime.host.enable_compilation_cache`: programs that took at least 1 s to
    compile). A fresh directory made by the pytest process, inherited by its xdist workers and
    their subprocesses, removed when it exits: tests in different files and command lines that
    compile the same program compile it once, and never read or write the user's
    ``~/.cache/jaxugv``; a run of the suite sees nothing from an earlier one."""
    if "JAXUGV_COMPILATION_CACHE" not in os.environ:
        directory = tempfile.mkdtemp(prefix="jaxugv-tests-xla-")
        os.environ["JAXUGV_COMPILATION_CACHE"] = directory
        atexit.register(shutil.rmtree, directory, ignore_errors=True)
    enable_compilation_cache(os.environ["JAXUGV_COMPILATION_CACHE"])


_session_compilation_cache()


@pytest.fixture
def no_compile(monkeypatch):
    """Make any XLA compile (a jitted call, an eager jnp op) raise ``AssertionError``: a test
    that claims "before compiling" uses it, so a check that came after a compile fails it."""

    def boom(*args, **kwargs):
        raise AssertionError("compiled before the config was refused")

    monkeypatch.setattr(compiler, "compile_or_get_cached", boom)
