"""Thesis chapter 3 studies on six agents: offsets, robust ordering, divergence, re-formation."""

import jax
import numpy as np
import pytest
from helpers import theta_offset
from scenarios import ROBUST_REF, assert_lane_is_its_solo_run, scenario, simulate, stack
from tests_support import EXACT

import jaxugv
from jaxugv.models.dynamics import THESIS
from jaxugv.sim.metrics import master_distance
from jaxugv.sim.rollout import reformation_tolerance_met, restart_params

W42 = jaxugv.thesis_disturbance(42)
GAMMAS = {"robust10": 10.0, "robust2": 2.0, "robust3": 3.0, "robust7": 7.0, "robust8": 8.0}
SIX = jaxugv.Problem(n_agents=6, n_steps=4000, solver=EXACT)  # every solve to the rounding floor


@pytest.fixture(scope="module")
def robust_batch():
    """One batch: ideal, nominal and robust gamma = 10, 2, 3, 7, 8 (master to (10, 0, pi/6))."""
    names = ["ideal", "nominal", *GAMMAS]
    items = [scenario(6, master_ref=ROBUST_REF), scenario(6, w=W42, master_ref=ROBUST_REF)]
    items += [scenario(6, w=W42, inv_gamma=1 / g, master_ref=ROBUST_REF) for g in GAMMAS.values()]
    params = stack(items)
    traj = jaxugv.simulate_batch(SIX, params)
    metrics = {
        k: np.asarray(v)
        for k, v in jax.vmap(lambda t, p: jaxugv.summarise(t, p, model=THESIS))(
            traj, params
        ).items()
    }
    return names, items, traj, metrics


def test_steady_state_offsets_of_all_six_agents(robust_batch):
    names, _, _, m = robust_batch
    for name, gamma in [("nominal", None), ("robust10", 10.0)]:
        b = names.index(name)
        theta = m["err_theta"][b]
        # SPEC §8: identical theta offset for every agent (the offset depends only on w2 and
        # the theta-channel weights), v error 0 at rest
        assert np.ptp(theta) < 1e-4, theta
        assert abs(np.mean(theta) - theta_offset(W42[1], gamma)) < 5e-4
        assert np.max(np.abs(m["err_v"][b])) < 1e-6
    # the game moves the offset towards zero: |robust 10| < |nominal|
    assert abs(m["err_theta"][names.index("robust10")][0]) < abs(m["err_theta"][1][0])


def test_robust_above_critical_lies_between_ideal_and_nominal(robust_batch):
    names, _, _, m = robust_batch
    c = m["consumption"]
    ideal, nominal, robust = c[names.index("ideal")], c[names.index("nominal")], c[2]
    assert np.all(ideal < robust) and np.all(robust < nominal), (ideal, robust, nominal)


def test_below_critical_gamma_diverges_without_disturbing_the_batch(robust_batch):
    names, items, traj, m = robust_batch
    # SPEC §3: from the thesis' initial states the closed loop diverges at gamma <= 7 and
    # converges at gamma >= 8 (an independent reference implementation)
    for name in ("robust2", "robust3", "robust7"):
        assert np.all(m["status"][names.index(name)] == jaxugv.DIVERGED), name
    assert np.all(m["status"][names.index("robust8")] == jaxugv.CONVERGED)
    b = names.index("robust10")
    assert np.all(m["status"][b] == jaxugv.CONVERGED)
    assert_lane_is_its_solo_run(SIX, traj, b, items[b], names=("s", "u", "status"))
    for leaf in jax.tree.leaves(traj):
        if np.issubdtype(leaf.dtype, np.floating):
            assert not np.any(np.isnan(np.asarray(leaf)))


def test_reformation_restarts_from_the_formed_states():
    params = scenario(6)  # form towards (20, 0, pi/6)
    formed = simulate(SIX, params)
    assert bool(reformation_tolerance_met(formed, 0.02))
    restart = restart_params(params, formed, np.array(ROBUST_REF))
    short = jaxugv.Problem(n_agents=6, n_steps=1500)
    traj = simulate(short, restart)
    np.testing.assert_array_equal(np.asarray(traj.s[0]), np.asarray(formed.s[-1]))
    m = jaxugv.summarise(traj, restart, model=THESIS)
    disc = np.asarray(m["discrepancy"])
    assert disc[0] == 0.0 and np.all(np.isfinite(disc)) and np.all(disc[1:] > 0.1)
    # the followers are back on the circle of radius 3 once the master has arrived
    d = np.asarray(master_distance(traj.s, model=THESIS))
    np.testing.assert_allclose(d[-1, 1:], 3.0, atol=0.05)
