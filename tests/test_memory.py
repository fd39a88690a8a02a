"""Memory estimate before compiling (jaxugv.runtime.memory, issue 12): a lower bound that refuses a
study
whose chunk cannot fit, with the keys that size it, and lets ordinary studies through."""

import math

import pytest
from tests_support import base_config

import jaxugv
from jaxugv.runtime import memory
from jaxugv.studies import run
from jaxugv.studies.build import make_problem
from jaxugv.studies.config import ConfigError, validate


def test_pairwise_bound_matches_xla_allocation_for_100000_agents():
    """Issue 12 measured XLA failing to allocate 170,044,403,528 bytes for one lane of 100,000
    agents (the [N, N, 2] differences and the mask): the bound is that allocation, not more."""
    problem = jaxugv.Problem(n_agents=100_000, n_steps=1)
    bound = memory.chunk_bytes(problem, 1)
    assert bound <= 170_044_403_528
    assert bound == pytest.approx(170_044_403_528, rel=1e-3)


def test_trajectory_bytes_count_every_recorded_field():
    problem = jaxugv.Problem(n_agents=6, n_steps=4000)
    full = memory.chunk_bytes(problem, 2, metrics_only=False)
    pairwise = memory.chunk_bytes(problem, 2)
    # s, ref, lam (3 x 3), u (2), w*, w (2 x 2), apf force (2), 4 scalars = 21 numbers
    assert full - pairwise == 2 * 8 * 21 * 6 * 4001
    every_10 = memory.chunk_bytes(problem, 2, metrics_only=False, record_every=10)
    assert every_10 - pairwise == 2 * 8 * 21 * 6 * math.ceil(4001 / 10)


def test_check_refuses_what_does_not_fit_and_names_the_keys():
    problem = jaxugv.Problem(n_agents=1000, n_steps=10)
    need = memory.check(problem, chunk=4, n_devices=2, available=10**12)
    assert need == 4 * 17 * 1000**2  # CPU devices share the host: both halves count
    with pytest.raises(
        MemoryError, match=r"n_agents = 1000, chunk_size = 4 lanes \(2 per device\)"
    ):
        memory.check(problem, chunk=4, n_devices=2, available=need - 1)


def test_thesis_study_passes_and_oversized_study_is_refused_before_compiling(monkeypatch, tmp_path):
    thesis = make_problem(validate(base_config()))
    assert memory.chunk_bytes(thesis, 144, metrics_only=False) < 2**30  # the grid: < 1 GiB

    def boom(*args, **kwargs):
        raise AssertionError("compiled before the memory check")

    monkeypatch.setattr(run, "run_chunked", boom)
    cfg = base_config(n_agents=100_000, t_stop=0.01, plots=False, progress=False)
    with pytest.raises(ConfigError) as info:
        run.run(cfg, tmp_path)
    message = str(info.value)
    assert "n_agents = 100000" in message and "chunk_size = 1" in message, message
    assert "GiB" in message
