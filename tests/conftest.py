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

jax.config.update("jax_numpy_rank_promotion", "raise")


def _session_compilation_cache() -> None:
    """The entry points' ``compilation_cache`` (``$JAXUGV_COMPILATION_CACHE``) for the command
    lines this session runs: a fresh directory made by the pytest process, inherited by its
    xdist workers and their subprocesses, removed when it exits. The runs share the programs
    they compile among themselves, and never read or write the user's ``~/.cache/jaxugv``: a
    run of the suite sees nothing from an earlier one. (In-process tests keep no persistent
    cache: on this machine writing every program costs more than the hits save.)"""
    if "JAXUGV_COMPILATION_CACHE" not in os.environ:
        directory = tempfile.mkdtemp(prefix="jaxugv-tests-xla-")
        os.environ["JAXUGV_COMPILATION_CACHE"] = directory
        atexit.register(shutil.rmtree, directory, ignore_errors=True)


_session_compilation_cache()


@pytest.fixture
def no_compile(monkeypatch):
    """Make any XLA compile (a jitted call, an eager jnp op) raise ``AssertionError``: a test
    that claims "before compiling" uses it, so a check that came after a compile fails it."""

    def boom(*args, **kwargs):
        raise AssertionError("compiled before the config was refused")

    monkeypatch.setattr(compiler, "compile_or_get_cached", boom)
