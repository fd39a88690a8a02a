"""Metrics on hand-made trajectories, against independent numpy computations."""

import jax.numpy as jnp
import numpy as np
from scenarios import scenario

import jaxugv
from jaxugv.models.dynamics import THESIS
from jaxugv.sim import metrics


def _trajectory(s, u):
    T, N = s.shape[:2]
    zeros = jnp.zeros((T, N))
    return jaxugv.Trajectory(
        s=jnp.asarray(s),
        u=jnp.asarray(u),
        ref=jnp.zeros_like(jnp.asarray(s)),
        lam=jnp.zeros((T, N, 3)),
        w_star=jnp.zeros((T, N, 2)),
        iterations=zeros.astype(jnp.int32),
        residual=zeros,
        status=zeros.astype(jnp.int32),
        apf_force=jnp.zeros((T, N, 2)),
    )


def test_consumption_is_the_thesis_unit_spaced_trapezoid():
    rng = np.random.default_rng(0)
    u = rng.normal(size=(301, 3, 2))
    traj = _trajectory(rng.normal(size=(301, 3, 3)), u)
    m = metrics.summarise(traj, scenario(3), model=THESIS)
    expected = np.trapezoid(np.abs(u[..., 0]), x=np.arange(301), axis=0)
    np.testing.assert_allclose(np.asarray(m["consumption"]), expected, rtol=1e-13)
    np.testing.assert_allclose(np.asarray(m["consumption_time"]), 0.01 * expected, rtol=1e-13)


def test_distances_discrepancy_and_close_samples():
    # master still at (10, 0); follower 1 on the x axis moving from x = 13 to 11;
    # follower 2 at x = 10.2 on the master's x but a different heading (y = x tan theta)
    T = 5
    x1 = np.linspace(13.0, 11.0, T)
    s = np.zeros((T, 3, 3))
    s[:, 0, 0] = 10.0
    s[:, 1, 0] = x1
    s[:, 2, 0] = 10.2
    s[:, 2, 2] = np.arctan(0.3 / 10.2)  # y = 0.3
    m = metrics.summarise(
        _trajectory(s, np.zeros((T, 3, 2))), scenario(3), safety_radius=0.5, model=THESIS
    )
    d01 = x1 - 10.0
    d02 = np.hypot(0.2, 0.3)
    d12 = np.hypot(x1 - 10.2, 0.3)
    np.testing.assert_allclose(np.asarray(m["discrepancy"]), [0.0, np.ptp(d01), 0.0], atol=1e-12)
    expected_min = [min(d01.min(), d02), min(d01.min(), d12.min()), min(d02, d12.min())]
    np.testing.assert_allclose(np.asarray(m["min_distance"]), expected_min, rtol=1e-12)
    close = [
        np.sum(np.minimum(d01, d02) < 0.5),
        np.sum(np.minimum(d01, d12) < 0.5),
        np.sum(np.minimum(d02, d12) < 0.5),
    ]
    np.testing.assert_array_equal(np.asarray(m["close_samples"]), close)


def test_saturated_tail_with_a_stuck_error_flags_divergence():
    T = 400
    u = np.zeros((T, 2, 2))
    u[-150:, 0, 0] = 20.0  # agent 0: F pinned at u_max over the last 150 samples
    u[-150:-1, 1, 1] = -20.0  # agent 1: saturated, but released at the very last sample
    m = metrics.summarise(_trajectory(np.zeros((T, 2, 3)), u), scenario(2), model=THESIS)
    assert np.asarray(m["saturated"]).tolist() == [True, False]  # error 0 throughout: stuck
    # the scenario diverged (agent 0 stuck): every agent's row says so (tests/test_status.py)
    assert np.asarray(m["status"]).tolist() == [jaxugv.DIVERGED, jaxugv.DIVERGED]
    assert np.asarray(m["failed_agent"]).tolist() == [0, 0]
    # a run shorter than two tails is all transient: never pinned
    short = metrics.summarise(
        _trajectory(np.zeros((150, 2, 3)), u[-150:]), scenario(2), model=THESIS
    )
    assert not np.any(np.asarray(short["saturated"]))
