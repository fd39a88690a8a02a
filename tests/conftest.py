"""Shared test set-up: float64 (via jaxugv), strict rank promotion, repo root importable, and
the ``no_compile`` fixture (XLA's compile entry point raises: "refused before compiling")."""

import sys
from pathlib import Path

import jax
import pytest
from jax._src import compiler

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import jaxugv  # noqa: E402,F401  (enables float64)

jax.config.update("jax_numpy_rank_promotion", "raise")


@pytest.fixture
def no_compile(monkeypatch):
    """Make any XLA compile (a jitted call, an eager jnp op) raise ``AssertionError``: a test
    that claims "before compiling" uses it, so a check that came after a compile fails it."""

    def boom(*args, **kwargs):
        raise AssertionError("compiled before the config was refused")

    monkeypatch.setattr(compiler, "compile_or_get_cached", boom)
