"""Closed-loop properties: convergence, analytic steady-state offsets, batching, failures."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import theta_offset
from scenarios import ROBUST_REF, assert_lane_is_its_solo_run, scenario, simulate, stack

import jaxugv
from jaxugv.models.dynamics import THESIS
from jaxugv.sim import rollout
from jaxugv.sim.disturbance import constant_draw

W42 = jaxugv.thesis_disturbance(42)


@pytest.fixture(scope="module")
def single_ideal():
    return simulate(jaxugv.Problem(n_agents=1, n_steps=4000), scenario(1))


#: Constant disturbances of single UGVs: the thesis draw, and three per-agent draws
#: (``disturbance.kind = per_agent`` of three agents: one row each, all different)
SINGLE_W = {"thesis_seed_42": W42}
SINGLE_W.update(
    (f"per_agent_{i}", row) for i, row in enumerate(constant_draw("per_agent", 11, 3, (0.2, 0.2)))
)


@pytest.fixture(scope="module")
def single_nominal_batch():
    """Single UGVs, one lane per disturbance of :data:`SINGLE_W`, in one batch of 4000 steps."""
    params = stack([scenario(1, w=w) for w in SINGLE_W.values()])
    return jaxugv.simulate_batch(jaxugv.Problem(n_agents=1, n_steps=4000), params), params


@pytest.fixture(scope="module")
def single_nominal(single_nominal_batch):
    return jax.tree.map(lambda a: a[0], single_nominal_batch[0])  # the thesis draw's lane


def test_single_ugv_ideal_reaches_reference(single_ideal):
    m = jaxugv.summarise(single_ideal, scenario(1), model=THESIS)
    err = np.array([m["err_x"][0], m["err_v"][0], m["err_theta"][0]])
    # SPEC §8: ideal converges to below 1e-6 in every component at t = 40.
    assert np.all(np.abs(err) < 1e-6), err
    assert int(m["status"][0]) == jaxugv.CONVERGED
    # every sample's TPBVP was solved to the stopping rule: max |F| <= tol + rtol max |lam(t_k)|
    solver = jaxugv.Problem(n_agents=1, n_steps=1).solver
    lam = np.max(np.abs(np.asarray(single_ideal.lam)), axis=-1)
    assert np.all(np.asarray(single_ideal.residual) <= solver.tol + solver.rtol * lam)
    # the controls tend to zero (thesis fig. 3.11-3.12)
    assert np.max(np.abs(np.asarray(single_ideal.u[-100:]))) < 1e-6


@pytest.mark.parametrize("lane, name", list(enumerate(SINGLE_W)))
def test_steady_theta_offset_is_minus_r22_w2_over_s0(single_nominal_batch, lane, name):
    """SPEC §8 (:func:`helpers.theta_offset`), for the thesis draw and each per-agent draw."""
    traj, params = single_nominal_batch
    one = lambda tree: jax.tree.map(lambda a: a[lane], tree)  # noqa: E731
    m = jaxugv.summarise(one(traj), one(params), model=THESIS)
    expected = theta_offset(SINGLE_W[name][1])
    # 5e-4: the x-v channel couples in through lam2 u1 sin(theta) with u1 ~ -w1/cos(theta)
    assert abs(float(m["err_theta"][0]) - expected) < 5e-4, (float(m["err_theta"][0]), expected)
    # at rest xdot = v forces v = 0 (the thesis' -0.0051 cannot come from the model)
    assert abs(float(m["err_v"][0])) < 1e-6


def test_single_ugv_nominal_rests_where_the_control_cancels_the_disturbance(single_nominal):
    assert abs(theta_offset(W42[1]) + 0.0516) < 1e-3  # SPEC §8's -0.0516 for seed 42
    assert len({tuple(w) for w in SINGLE_W.values()}) == len(SINGLE_W)  # distinct draws
    # the control at rest cancels the disturbance exactly: u2 = -w2, u1 cos(theta) = -w1
    s_end, u_end = np.asarray(single_nominal.s[-1, 0]), np.asarray(single_nominal.u[-1, 0])
    assert abs(u_end[1] + W42[1]) < 1e-6
    assert abs(u_end[0] * np.cos(s_end[2]) + W42[0]) < 1e-6


def test_newton_and_broyden_closed_loops_agree():
    # Same tolerance on the true residual => the same closed loop up to ~tol-sized differences.
    params = scenario(1, w=W42)
    a = simulate(jaxugv.Problem(n_agents=1, n_steps=300, solver={"method": "newton"}), params)
    b = simulate(jaxugv.Problem(n_agents=1, n_steps=300, solver={"method": "broyden"}), params)
    np.testing.assert_allclose(np.asarray(a.s), np.asarray(b.s), atol=1e-9, rtol=0)
    np.testing.assert_allclose(np.asarray(a.u), np.asarray(b.u), atol=1e-8, rtol=0)


def test_batch_equals_per_item_and_does_not_recompile(monkeypatch):
    traces = []
    traced_simulate = rollout.simulate

    def counting(*args):
        traces.append(1)
        return traced_simulate(*args)

    monkeypatch.setattr(rollout, "simulate", counting)
    problem = jaxugv.Problem(n_agents=2, n_steps=151)  # a structure no other test compiles
    items = [
        scenario(2),
        scenario(2, w=jaxugv.thesis_disturbance(1), master_ref=ROBUST_REF),
        scenario(2, w=jaxugv.thesis_disturbance(2), inv_gamma=1 / 25, Q=(5000.0, 400.0, 100.0)),
    ]
    batch = jaxugv.simulate_batch(problem, stack(items))
    assert len(traces) == 1
    new_values = stack(
        [item._replace(w=item.w + 0.01, inv_gamma=item.inv_gamma + 0.01) for item in items]
    )
    jax.block_until_ready(jaxugv.simulate_batch(problem, new_values))
    assert len(traces) == 1  # new values, same structure: no new trace, no compile
    monkeypatch.setattr(rollout, "simulate", traced_simulate)
    for b, item in enumerate(items):
        assert_lane_is_its_solo_run(problem, batch, b, item, names=("s", "u", "lam", "w_star"))


def test_plain_number_fields_are_shared_by_the_batch():
    # the APF fields keep their plain-number defaults: they must broadcast, not break vmap
    problem = jaxugv.Problem(n_agents=1, n_steps=20)
    items = [scenario(1), scenario(1, w=W42)]
    arrays = [i._replace(apf_radius=0.0, apf_intensity=0.0, topology_radius=0.0) for i in items]
    stacked = jax.tree.map(lambda *a: jnp.stack(a), *arrays)
    params = stacked._replace(apf_radius=1.0, apf_intensity=0.0, topology_radius=10.0)
    traj = jaxugv.simulate_batch(problem, params)
    assert traj.s.shape == (2, 21, 1, 3)
    assert_lane_is_its_solo_run(problem, traj, 1, items[1])


def test_diverged_lane_is_flagged_and_isolated():
    # gamma = 0.01 << critical gamma (~4.1 for the theta channel): no saddle point, the shooting
    # Newton stops converging and the lane must be frozen and flagged, not left to blow up.
    problem = jaxugv.Problem(n_agents=1, n_steps=200)
    good = scenario(1, w=W42, inv_gamma=1 / 25, master_ref=ROBUST_REF)
    bad = scenario(1, w=W42, inv_gamma=1 / 0.01, master_ref=ROBUST_REF)
    params = stack([bad, good])
    batch = jaxugv.simulate_batch(problem, params)
    m = jax.vmap(lambda t, p: jaxugv.summarise(t, p, model=THESIS))(batch, params)
    assert int(m["status"][0, 0]) == jaxugv.DIVERGED
    status = np.asarray(batch.status[0, :, 0])
    first = int(np.argmax(status == jaxugv.DIVERGED))
    # the freeze follows `patience` consecutive failed solves, or the solve at `first` diverged
    # itself (then it iterated: a lane frozen before `first` takes no step) ...
    before = status[max(first - problem.failure.patience, 0) : first]
    solved_at_first = int(batch.iterations[0, first, 0]) > 0
    assert first > 0 and (np.all(before == jaxugv.NOT_CONVERGED) or solved_at_first)
    # ... and holds the state from then on
    assert np.all(np.asarray(batch.s[0, first:]) == np.asarray(batch.s[0, first]))
    assert np.all(status[first:] == jaxugv.DIVERGED)
    assert int(m["status"][1, 0]) == jaxugv.CONVERGED
    for leaf in jax.tree.leaves(batch) + jax.tree.leaves(m):
        if jnp.issubdtype(leaf.dtype, jnp.floating):
            assert not np.any(np.isnan(np.asarray(leaf)))
    assert_lane_is_its_solo_run(problem, batch, 1, good, names=("s", "u", "status"))


def test_formation_converges_to_the_pentagon():
    traj = simulate(jaxugv.Problem(n_agents=6, n_steps=4000), scenario(6))
    m = jaxugv.summarise(traj, scenario(6), model=THESIS)
    for key in ("err_x", "err_v", "err_theta"):
        assert np.max(np.abs(np.asarray(m[key]))) < 1e-6, key
    # followers sit on the pentagon of radius 3 around the master: follower k at angle
    # theta0 + 2 pi k / 5 in the plane (x, x tan(theta)) (SPEC §5, computed here by hand)
    s_end = np.asarray(traj.s[-1])
    p = np.stack([s_end[:, 0], s_end[:, 0] * np.tan(s_end[:, 2])], axis=1)
    theta0 = s_end[0, 2]
    for k in range(1, 6):
        angle = theta0 + 2 * np.pi * k / 5
        offset = 3.0 * np.array([np.cos(angle), np.sin(angle)])
        np.testing.assert_allclose(p[k] - p[0], offset, atol=1e-5)
