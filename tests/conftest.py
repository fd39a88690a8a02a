"""Shared test set-up: float64 (via jaxugv), strict rank promotion, repo root importable."""

import sys
from pathlib import Path

import jax

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import jaxugv  # noqa: E402,F401  (enables float64)

jax.config.update("jax_numpy_rank_promotion", "raise")
