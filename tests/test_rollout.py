"""Closed-loop properties: convergence, analytic steady-state offsets, batching, failures."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scenarios import ROBUST_REF, scenario, simulate, stack

import jaxugv
from jaxugv.dynamics import planar_position
from jaxugv.formation import formation_references

W42 = jaxugv.thesis_disturbance(42)


@pytest.fixture(scope="module")
def single_ideal():
    return simulate(jaxugv.Problem(n_agents=1, n_steps=4000), scenario(1))


@pytest.fixture(scope="module")
def single_nominal():
    return simulate(jaxugv.Problem(n_agents=1, n_steps=4000), scenario(1, w=W42))


def test_single_ugv_ideal_reaches_reference(single_ideal):
    m = jaxugv.summarise(single_ideal, scenario(1))
    err = np.array([m["err_x"][0], m["err_v"][0], m["err_theta"][0]])
    # SPEC §8: ideal converges to below 1e-6 in every component at t = 40.
    assert np.all(np.abs(err) < 1e-6), err
    assert int(m["status"][0]) == jaxugv.CONVERGED
    # every sample's TPBVP was solved to the Newton tolerance
    assert float(np.max(single_ideal.residual)) <= 1e-10
    # the controls tend to zero (thesis fig. 3.11-3.12)
    assert np.max(np.abs(np.asarray(single_ideal.u[-100:]))) < 1e-6


def _scalar_riccati_S0(q, r, p, T, inv_gamma=0.0):
    """S(0) of -Sdot = q - S^2 (1/r - 1/gamma), S(T) = p (independent of the solver)."""
    sol = solve_ivp(
        lambda t, S: -(q - S**2 * (1.0 / r - inv_gamma)), (T, 0.0), [p], rtol=1e-12, atol=1e-12
    )
    return sol.y[0, -1]


def test_single_ugv_nominal_steady_offsets(single_nominal):
    # SPEC §8: at rest u2 = -w2, so lam3(t_k) = 2 R22 w2; the linear theta channel gives
    # lam3 = 2 S(0) (theta - thr), hence err_theta = thr - theta = -R22 w2 / S(0) (~ -0.0516).
    S0 = _scalar_riccati_S0(200.0, 15.0, 50.0, 0.1)
    expected = -15.0 * W42[1] / S0
    m = jaxugv.summarise(single_nominal, scenario(1, w=W42))
    # 5e-4: the x-v channel couples in through lam2 u1 sin(theta) with u1 ~ -w1/cos(theta)
    assert abs(float(m["err_theta"][0]) - expected) < 5e-4, (float(m["err_theta"][0]), expected)
    assert abs(expected + 0.0516) < 1e-3
    # at rest xdot = v forces v = 0 (the thesis' -0.0051 cannot come from the model)
    assert abs(float(m["err_v"][0])) < 1e-6
    # the control at rest cancels the disturbance exactly: u2 = -w2, u1 cos(theta) = -w1
    s_end, u_end = np.asarray(single_nominal.s[-1, 0]), np.asarray(single_nominal.u[-1, 0])
    assert abs(u_end[1] + W42[1]) < 1e-6
    assert abs(u_end[0] * np.cos(s_end[2]) + W42[0]) < 1e-6


def test_newton_and_broyden_closed_loops_agree():
    # Same tolerance on the true residual => the same closed loop up to ~tol-sized differences.
    params = scenario(1, w=W42)
    a = simulate(jaxugv.Problem(n_agents=1, n_steps=300, method="newton"), params)
    b = simulate(jaxugv.Problem(n_agents=1, n_steps=300, method="broyden"), params)
    np.testing.assert_allclose(np.asarray(a.s), np.asarray(b.s), atol=1e-9, rtol=0)
    np.testing.assert_allclose(np.asarray(a.u), np.asarray(b.u), atol=1e-8, rtol=0)


def test_batch_equals_per_item_and_does_not_recompile():
    problem = jaxugv.Problem(n_agents=2, n_steps=150)
    items = [
        scenario(2),
        scenario(2, w=jaxugv.thesis_disturbance(1), master_ref=ROBUST_REF),
        scenario(2, w=jaxugv.thesis_disturbance(2), inv_gamma=1 / 25, Q=(5000.0, 400.0, 100.0)),
    ]
    batch = jaxugv.simulate_batch(problem, stack(items))
    for b, item in enumerate(items):
        solo = simulate(problem, item)
        for name in ("s", "u", "lam", "w_star"):
            np.testing.assert_allclose(
                np.asarray(getattr(batch, name)[b]), np.asarray(getattr(solo, name)),
                atol=1e-12, rtol=1e-12, err_msg=name,
            )
    compiled_before = jaxugv.simulate_batch._cache_size()
    new_values = stack([item._replace(w=item.w + 0.01, inv_gamma=item.inv_gamma + 0.01)
                        for item in items])
    jax.block_until_ready(jaxugv.simulate_batch(problem, new_values))
    assert jaxugv.simulate_batch._cache_size() == compiled_before


def test_diverged_lane_is_flagged_and_isolated():
    # gamma = 0.01 << critical gamma (~4.1 for the theta channel): no saddle point, the shooting
    # Newton stops converging and the lane must be frozen and flagged, not left to blow up.
    problem = jaxugv.Problem(n_agents=1, n_steps=200)
    good = scenario(1, w=W42, inv_gamma=1 / 25, master_ref=ROBUST_REF)
    bad = scenario(1, w=W42, inv_gamma=1 / 0.01, master_ref=ROBUST_REF)
    params = stack([bad, good])
    batch = jaxugv.simulate_batch(problem, params)
    m = jax.vmap(jaxugv.summarise)(batch, params)
    assert int(m["status"][0, 0]) == jaxugv.DIVERGED
    first = int(np.argmax(np.asarray(batch.status[0, :, 0]) == jaxugv.DIVERGED))
    assert first <= 2 * problem.patience  # flagged soon after the solves stop converging
    assert np.all(np.asarray(batch.s[0, first:]) == np.asarray(batch.s[0, first]))  # frozen
    assert int(m["status"][1, 0]) == jaxugv.CONVERGED
    for leaf in jax.tree.leaves(batch) + jax.tree.leaves(m):
        if jnp.issubdtype(leaf.dtype, jnp.floating):
            assert not np.any(np.isnan(np.asarray(leaf)))
    solo = simulate(problem, good)
    np.testing.assert_allclose(np.asarray(batch.s[1]), np.asarray(solo.s), atol=1e-12, rtol=0)


def test_formation_converges_to_the_pentagon():
    traj = simulate(jaxugv.Problem(n_agents=6, n_steps=4000), scenario(6))
    m = jaxugv.summarise(traj, scenario(6))
    for key in ("err_x", "err_v", "err_theta"):
        assert np.max(np.abs(np.asarray(m[key]))) < 1e-6, key
    # followers sit on the circle of radius 3 around the master, at the slot angles
    p = np.asarray(planar_position(traj.s[-1]))
    dist = np.linalg.norm(p[1:] - p[0], axis=1)
    np.testing.assert_allclose(dist, 3.0, atol=1e-5)
    ref = np.asarray(formation_references(traj.s[-1], traj.ref[-1, 0], 3.0))
    np.testing.assert_allclose(np.asarray(traj.s[-1]), ref, atol=1e-6)
