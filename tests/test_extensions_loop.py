"""Closed-loop properties of the issue-9 extensions: which agent failed first and when,
saturation as its own flag, the unicycle's lateral residual (Brockett). (Per-agent disturbances
against the analytic offsets: tests/test_rollout.py's offset test, one lane per draw.)"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scenarios import ROBUST_REF, scenario, simulate, stack
from test_metrics import _trajectory

import jaxugv
from jaxugv.models.dynamics import THESIS
from jaxugv.models.unicycle import UNICYCLE
from jaxugv.sim import metrics


def test_failed_agent_and_time_of_a_diverged_lane():
    problem = jaxugv.Problem(n_agents=2, n_steps=200)
    bad = scenario(2, w=jaxugv.thesis_disturbance(42), inv_gamma=1 / 0.01, master_ref=ROBUST_REF)
    good = scenario(2, w=jaxugv.thesis_disturbance(42), inv_gamma=1 / 25, master_ref=ROBUST_REF)
    params = stack([bad, good])
    traj = jaxugv.simulate_batch(problem, params)
    m = {
        k: np.asarray(v)
        for k, v in jax.vmap(lambda t, p: jaxugv.summarise(t, p, model=THESIS))(
            traj, params
        ).items()
    }
    assert np.all(m["status"][0] == jaxugv.DIVERGED)
    status = np.asarray(traj.status[0])  # [T, N]
    frozen = int(np.argmax(np.all(status == jaxugv.DIVERGED, axis=1)))  # first frozen sample
    # the lane froze after the failing sample: failed_at is that sample's time, the same for
    # every agent of the lane, and the failing agent is one whose solve went bad there
    assert np.all(m["failed_at"][0] == pytest.approx(0.01 * (frozen - 1)))
    agent = int(m["failed_agent"][0, 0])
    assert agent in (0, 1) and np.all(m["failed_agent"][0] == agent)
    assert status[frozen - 1, agent] != jaxugv.CONVERGED
    assert np.all(m["failed_agent"][1] == -1) and np.all(m["failed_at"][1] == -1.0)


def test_saturation_is_its_own_flag_unless_the_error_is_stuck():
    T, tail = 400, 100
    s = np.zeros((T, 2, 3))
    s[:, 0, 0] = np.linspace(-4.0, -1.0, T)  # agent 0 still closing in on r = 0
    s[:, 1, 0] = -2.0  # agent 1 stuck at a constant error
    u = np.zeros((T, 2, 2))
    u[-150:, :, 0] = 20.0  # both pinned at u_max over the last 150 samples
    m = metrics.summarise(_trajectory(s, u), scenario(2), saturation_tail=tail, model=THESIS)
    assert np.asarray(m["saturated"]).tolist() == [True, True]
    # the stuck agent makes the scenario diverge: every agent of it is diverged (issue 21)
    assert np.asarray(m["status"]).tolist() == [jaxugv.DIVERGED, jaxugv.DIVERGED]
    # diverged by saturation alone: the stuck agent, from the start of its pinned tail
    assert np.asarray(m["failed_agent"]).tolist() == [1, 1]
    np.testing.assert_allclose(np.asarray(m["failed_at"]), 0.01 * (T - 150))
    # alone, the agent still closing in is saturated and converged: saturation is no failure
    alone = metrics.summarise(
        _trajectory(s[:, :1], u[:, :1]), scenario(1), saturation_tail=tail, model=THESIS
    )
    assert np.asarray(alone["saturated"]).tolist() == [True]
    assert np.asarray(alone["status"]).tolist() == [jaxugv.CONVERGED]
    assert np.asarray(alone["failure"]).tolist() == [0]


@pytest.fixture(scope="module")
def unicycle_pose():
    problem = jaxugv.Problem(n_agents=1, n_steps=2000, model=UNICYCLE)
    f = lambda v: jnp.asarray(np.asarray(v, dtype=np.float64))
    params = jaxugv.ScenarioParams(
        s0=f(UNICYCLE.initial_states(1)),
        master_ref=f(UNICYCLE.master_ref),
        Q=f([UNICYCLE.Q]),
        R=f([UNICYCLE.R]),
        P=f([UNICYCLE.P]),
        w=f([0.0, 0.0]),
        inv_gamma=f(0.0),
        w_bound=f([np.inf, np.inf]),
        u_max=f(20.0),
        tp=f(0.1),
        ts=f(0.01),
        formation_radius=f(3.0),
    )
    return simulate(problem, params), params


def test_unicycle_pose_stabilisation_leaves_a_lateral_residual(unicycle_pose):
    # SPEC §10 (Brockett): from (0, 0, 0, 0) to (10, 5, 0, 0) with Tp = 0.1 the unicycle drives
    # towards the goal but cannot remove the lateral offset: x, theta (and v) converge, y stops
    # with a residual "of order 0.1-0.5". Why it stays: at rest (v = 0, theta = 0) lam3dot and
    # lam4dot have no y term (lam2 enters them times v), so u = 0 solves the TPBVP for any y:
    # every lateral offset is an equilibrium of the closed loop, and y freezes where v dies out.
    traj, params = unicycle_pose
    m = jaxugv.summarise(traj, params, model=UNICYCLE)
    assert int(m["status"][0]) == jaxugv.CONVERGED
    residual = abs(float(m["err_y"][0]))
    assert 0.1 <= residual <= 0.5, residual  # SPEC §10's band
    # x, theta and v converge: their errors are far below the lateral residual
    for name in ("err_x", "err_theta", "err_v"):
        assert abs(float(m[name][0])) < 1e-4 * residual, (name, float(m[name][0]))
    # y has settled: over the last second it moves by at most int |v sin(theta)| dt (ydot), a
    # product of two converged errors, and that is negligible against the residual
    s = np.asarray(traj.s[:, 0])  # [T, (x, y, theta, v)]
    last = s[-101:]  # the last second (Ts = 0.01)
    drift = np.ptp(last[:, 1])
    bound = 0.01 * np.sum(np.abs(last[:, 3] * np.sin(last[:, 2])))
    assert drift <= 2 * bound + 1e-12 and drift < 1e-6 * residual, (drift, bound)
    # ... and it had already stopped where it is when x was still far from converged (t = 10 s,
    # |err_x| ~ 1e-3): it is a frozen offset, not a slow convergence
    e = np.asarray(traj.ref[:, 0] - traj.s[:, 0])
    assert abs(abs(e[1000, 1]) - residual) < 1e-5 * residual


def test_a_sequence_disturbance_is_applied_interval_by_interval():
    # disturbance="sequence" (the worst-case search's input, SPEC §12): K = 3 equal intervals of
    # the 31 samples; the plant sees sequence[floor(3 k / 31)] at sample k; a bad shape names
    # itself before anything runs
    values = jnp.asarray([[[0.1, -0.05]], [[-0.2, 0.15]], [[0.0, 0.2]]])
    problem = jaxugv.Problem(n_agents=1, n_steps=30, disturbance={"kind": "sequence"})
    traj = simulate(problem, scenario(1)._replace(w_sequence=values))
    k = np.arange(31)
    np.testing.assert_array_equal(np.asarray(traj.w[:, 0]), np.asarray(values)[3 * k // 31, 0])
    with pytest.raises(ValueError, match="w_sequence"):
        simulate(problem, scenario(1))
