"""Metrics-only mode equals the stored-trajectory metrics; chunking changes no result."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scenarios import ROBUST_REF, scenario, stack
from tests_support import EXACT

import jaxugv
from jaxugv.models.dynamics import THESIS
from jaxugv.runtime.chunks import run_chunked

W = jaxugv.thesis_disturbance(42)
PROBLEM = jaxugv.Problem(n_agents=3, n_steps=250, apf={"placement": "prediction"}, solver=EXACT)


def _lanes():
    apf = dict(apf_radius=jnp.array(3.5), apf_intensity=jnp.array(25.0))
    return [
        scenario(3)._replace(**apf),
        scenario(3, w=W, master_ref=ROBUST_REF)._replace(**apf),
        scenario(3, w=W, inv_gamma=1 / 10, master_ref=ROBUST_REF)._replace(**apf),
        scenario(3, w=W, inv_gamma=1 / 0.01, master_ref=ROBUST_REF)._replace(**apf),  # diverges
        scenario(3, w=jaxugv.thesis_disturbance(7), inv_gamma=1 / 25)._replace(**apf),
    ]


@pytest.fixture(scope="module")
def reference():
    """Metrics from stored trajectories, the batch in one call."""
    params = stack(_lanes())
    traj = jaxugv.simulate_batch(PROBLEM, params)
    return params, {
        k: np.asarray(v)
        for k, v in jax.vmap(lambda t, p: jaxugv.summarise(t, p, model=THESIS))(
            traj, params
        ).items()
    }


def _assert_same(a: dict, b: dict, lanes=slice(None), solver_stats=True):
    assert set(a) == set(b)
    for k in a:
        if k.startswith("newton_iters") and not solver_stats:
            continue
        np.testing.assert_allclose(
            np.asarray(a[k], float)[lanes],
            np.asarray(b[k], float)[lanes],
            rtol=1e-10,
            atol=1e-10,
            err_msg=k,
        )


# XLA may round differently for another batch width (vector remainders, FMA contraction). A
# stable lane's physics stays within 1e-10; its Broyden iteration counts do not: the carried
# inverse Jacobian remembers every rounding, and a residual near the tolerance takes one step
# more or less. A diverging lane amplifies the difference (only its status is comparable).
STABLE = [0, 1, 2, 4]


def test_metrics_only_mode_equals_stored_trajectory_metrics(reference):
    params, expected = reference
    metrics, traj = run_chunked(PROBLEM, params, metrics_only=True)
    assert traj is None
    _assert_same(metrics, expected)
    assert set(np.asarray(metrics["status"])[3]) == {jaxugv.DIVERGED}  # the failing lane


@pytest.mark.parametrize("chunk_size", [1, 2, 4])
def test_results_do_not_depend_on_chunk_size(reference, chunk_size):
    params, expected = reference
    seen = []
    metrics, _ = run_chunked(
        PROBLEM,
        params,
        chunk_size=chunk_size,
        on_chunk=lambda i, lanes, m: seen.append(list(lanes)),
    )
    _assert_same(metrics, expected, lanes=STABLE, solver_stats=False)
    assert np.all(metrics["status"][3] == jaxugv.DIVERGED)
    assert sum(seen, []) == list(range(5))  # every lane once, in order


def test_full_mode_returns_the_trajectories(reference):
    params, expected = reference
    metrics, traj = run_chunked(PROBLEM, params, chunk_size=2, metrics_only=False)
    _assert_same(metrics, expected, lanes=STABLE, solver_stats=False)
    assert traj.s.shape == (5, 251, 3, 3)


def test_resume_skips_finished_chunks(reference):
    # The chunks skip() returns are used as they are, at their own lanes, and only the missing
    # chunk runs. So that a stored chunk cannot pass for a recomputed one, the stored chunks are
    # another lane pair's results of a first run (chunk 0 gets lanes 2-3's, chunk 1 lanes 0-1's).
    # The recomputed lane 4 is the first run's (the same compiled program again: bitwise) and
    # the single-call reference's (another program: to the rounding tolerance of _assert_same).
    params, expected = reference
    first, _ = run_chunked(PROBLEM, params, chunk_size=2)
    part = lambda lo, hi: {k: v[lo:hi] for k, v in first.items()}
    stored = {0: part(2, 4), 1: part(0, 2)}
    assert not np.array_equal(first["consumption"][:2], first["consumption"][2:4])
    asked, computed = [], []

    def skip(index):
        asked.append(index)
        return stored.get(index)

    metrics, _ = run_chunked(
        PROBLEM,
        params,
        chunk_size=2,
        skip=skip,
        on_chunk=lambda i, lanes, m: computed.append((i, list(lanes))),
    )
    assert asked == [0, 1, 2]
    assert computed == [(2, [4])]  # only the unfinished chunk ran
    assert set(metrics) == set(first)
    for k in first:
        np.testing.assert_array_equal(metrics[k][:2], first[k][2:4], err_msg=k)
        np.testing.assert_array_equal(metrics[k][2:4], first[k][:2], err_msg=k)
        np.testing.assert_array_equal(metrics[k][4], first[k][4], err_msg=k)
    _assert_same(metrics, expected, lanes=[4], solver_stats=False)
