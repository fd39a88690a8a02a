"""Requirements as robustness values (jaxugv.analysis.requirements): the fold over a closed loop
against the definitions evaluated in numpy on its stored trajectory, the smooth values within
their ``tau log n`` bounds, a gradient that exists, and the refusals."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scenarios import ROBUST_REF, scenario

import jaxugv
from jaxugv.analysis.requirements import Requirement, falsified, robustness, running
from jaxugv.models.dynamics import THESIS
from jaxugv.sim.rollout import fold_samples

TS = 0.01
PROBLEM = jaxugv.Problem(n_agents=3, n_steps=60)
PARAMS = scenario(3, w=jaxugv.thesis_disturbance(7), master_ref=ROBUST_REF)
REQS = [
    Requirement("safety", 0.5),
    Requirement("settling", 1.0, settle_time=0.3),
    Requirement("heading", 0.2, settle_time=0.255),  # between samples: t_k >= 0.255 is k >= 26
]


@pytest.fixture(scope="module")
def traj():
    return jaxugv.simulate(PROBLEM, PARAMS)


def _numpy_rho(req: Requirement, traj) -> float:
    """The module docstring's definitions, in numpy, on the stored trajectory."""
    s, ref = np.asarray(traj.s), np.asarray(traj.ref)
    p = np.stack([s[..., 0], s[..., 0] * np.tan(s[..., 2])], axis=-1)  # thesis position
    if req.name == "safety":
        d = np.linalg.norm(p[:, :, None] - p[:, None, :], axis=-1)
        d[:, np.arange(3), np.arange(3)] = np.inf
        return float(d.min()) - req.threshold
    t = TS * np.arange(s.shape[0])
    late = t >= req.settle_time - 1e-12
    if req.name == "settling":
        pr = np.stack([ref[..., 0], ref[..., 0] * np.tan(ref[..., 2])], axis=-1)
        err = np.linalg.norm(p - pr, axis=-1)
    else:
        err = np.abs(s[..., 2] - ref[..., 2])
    return req.threshold - float(err[late].max())


@pytest.mark.parametrize("req", REQS, ids=lambda r: r.name)
def test_robustness_is_the_definition_in_the_loop_and_on_the_trajectory(traj, req):
    expected = _numpy_rho(req, traj)
    stored = float(robustness(req, traj, THESIS, TS))
    assert stored == pytest.approx(expected, rel=1e-12, abs=1e-12)
    acc0, update, finish = running(req, THESIS, 3, TS)
    acc, _ = jax.jit(lambda p: fold_samples(PROBLEM, p, update, acc0))(PARAMS)
    assert float(finish(acc)) == pytest.approx(expected, rel=1e-12, abs=1e-12)  # in the scan
    assert bool(falsified(jnp.asarray(expected))) == (expected < 0)


@pytest.mark.parametrize("req", REQS, ids=lambda r: r.name)
def test_smooth_values_are_conservative_within_tau_log_n(traj, req):
    exact = float(robustness(req, traj, THESIS, TS))
    T = traj.s.shape[0]
    for tau in (1e-2, 1e-3):
        smooth = float(robustness(req, traj, THESIS, TS, tau=tau))
        # two reductions: over the samples (<= T terms) and over the agents (3); safety's
        # per-agent minimum over the other agents is exact (a min over pairs of the sample)
        bound = tau * (math.log(T) + math.log(3))
        assert exact - bound - 1e-12 <= smooth <= exact + 1e-12, (tau, smooth, exact)


@pytest.mark.slow
def test_the_smooth_value_has_a_gradient_through_the_closed_loop():
    req = Requirement("settling", 1.0, settle_time=0.3)
    acc0, update, finish = running(req, THESIS, 3, TS, tau=1e-2)

    def rho(scale):
        p = PARAMS._replace(w=PARAMS.w * scale)
        return finish(fold_samples(PROBLEM, p, update, acc0, differentiable=True)[0])

    g = float(jax.grad(rho)(1.0))
    h = 1e-4
    fd = (float(rho(1.0 + h)) - float(rho(1.0 - h))) / (2 * h)
    assert abs(fd) > 1e-6  # the disturbance moves the settling error: a gradient to check
    assert math.isfinite(g) and g == pytest.approx(fd, rel=1e-3)


def test_one_agent_is_never_unsafe_and_bad_requirements_are_named():
    one = jaxugv.simulate(jaxugv.Problem(n_agents=1, n_steps=5), scenario(1))
    assert float(robustness(Requirement("safety", 0.5), one, THESIS, TS)) == math.inf
    with pytest.raises(ValueError, match="requirement 'speed'"):
        Requirement("speed", 1.0)
    with pytest.raises(ValueError, match="threshold -1.0 must be > 0"):
        Requirement("safety", -1.0)
    with pytest.raises(ValueError, match="settle_time -0.5 < 0"):
        Requirement("heading", 0.1, settle_time=-0.5)
