"""Gradients through the closed loop: implicit shooting derivative, finite differences, failures.

**Error of a central difference** ``(J(w + eps v) - J(w - eps v)) / 2 eps`` along a unit vector
``v`` of the log-weights (:func:`fd_error_bound`):

- truncation ``eps^2 |J_vvv| / 6``: the weights enter as ``exp(log w)``, and a unit change of a
  log-weight (a factor e) changes the objective by of order itself, so ``|J_vvv| <= 6 |J|``
  along a unit direction (on the lanes below: about 4 |J| along the steepest coordinate):
  ``eps^2 |J|``;
- rounding ``delta / eps``: ``J`` is a float64 sum of ``n`` positive terms (lanes x agents x
  samples), each the end of a stable closed loop, so ``delta <= n u |J|`` (``u = 2^-53``; the
  Newton tolerance, ``|F| <= 1e-10`` in costate units, moves ``J`` far less).

At ``eps = 1e-5`` on the 3 x 2 x 41 terms below (``J ~ 6e4``): ``6e-6 + 2e-4``, about 4e-5 of
the smallest coordinate derivative (4.2, the APF intensity's) and 2e-7 of a typical directional
one.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree
from scenarios import ROBUST_REF, scenario, stack
from tests_support import EXACT

import jaxugv
from jaxugv.analysis import gradients as G
from jaxugv.models.dynamics import THESIS
from jaxugv.ocp.pmp import ControllerParams, implicit_root, shooting_residual, solve_shooting

APF = dict(apf_radius=jnp.array(1.0), apf_intensity=jnp.array(5.0))
PROBLEM = jaxugv.Problem(n_agents=2, n_steps=40, apf={"placement": "prediction"}, solver=EXACT)
OBJECTIVE = G.Objective(consumption_weight=1.0, safety_weight=100.0, safety_radius=0.5)


def _lane(w):
    return scenario(2, w=w, inv_gamma=1 / 10, master_ref=ROBUST_REF)._replace(**APF)


# The weights (Q, R, P, 1/gamma, m) are set by the tuner; BAD diverges through its plant: a
# disturbance of 1e7 drives |v| past the divergence bound 1e6 within a few samples.
GOOD_1, GOOD_2 = _lane(jaxugv.thesis_disturbance(1)), _lane(jaxugv.thesis_disturbance(2))
BAD = _lane(jnp.array([1e7, 0.0]))


@pytest.fixture(scope="module")
def start():
    return G.weights_of(GOOD_1)


@pytest.fixture(scope="module")
def grad_fn():
    return jax.jit(lambda w, p: G.batch_objective_and_grad(PROBLEM, w, p, OBJECTIVE))


def _cp(log_q):
    return ControllerParams(
        Q=jnp.exp(log_q),
        R=jnp.array([15.0, 15.0]),
        P=jnp.array([30.0, 50.0, 50.0]),
        u_max=jnp.array(20.0),
        inv_gamma=jnp.array(0.1),
        w_bound=jnp.array([jnp.inf, jnp.inf]),
        tp=jnp.array(0.1),
    )


@pytest.mark.slow
def test_implicit_shooting_derivative_equals_unrolled_newton():
    r, d = jnp.array([10.0, 0.0, 0.5]), jnp.zeros(3)
    x = (jnp.array([5.3, 0.7, 0.2]), jnp.log(jnp.array([1e4, 500.0, 200.0])))

    def implicit(s0, log_q):
        cp = _cp(log_q)
        sol = solve_shooting(
            jax.lax.stop_gradient(s0),
            r,
            jnp.zeros(3),
            d,
            jax.lax.stop_gradient(cp),
            max_iter=40,
            model=THESIS,
        )
        return implicit_root(sol.lam0, s0, r, d, cp, horizon_steps=20, model=THESIS)

    def unrolled(s0, log_q):  # plain Newton, every iteration differentiated
        cp = _cp(log_q)
        F = lambda lam: shooting_residual(lam, s0, r, d, cp, horizon_steps=20, model=THESIS)
        newton = lambda lam, _: (lam - jnp.linalg.solve(jax.jacfwd(F)(lam), F(lam)), None)
        lam, _ = jax.lax.scan(newton, jnp.zeros(3), None, length=12)
        return lam, F(lam)

    lam_u, res = jax.jit(unrolled)(*x)
    assert float(jnp.max(jnp.abs(res))) < 1e-9  # fully converged
    np.testing.assert_allclose(jax.jit(implicit)(*x), lam_u, rtol=1e-10, atol=1e-8)
    for argnum in (0, 1):  # jitted: one compile each, instead of op-by-op dispatch
        a = jax.jit(jax.jacrev(implicit, argnums=argnum))(*x)  # reverse mode, as in the loop
        b = jax.jit(jax.jacfwd(lambda *y: unrolled(*y)[0], argnums=argnum))(*x)
        np.testing.assert_allclose(a, b, rtol=1e-7, atol=1e-7 * float(jnp.max(jnp.abs(b))))


EPS = 1e-5  # near the step that minimises the bound: (n u / 2)^(1/3) = 2.4e-5


def fd_error_bound(value: float, eps: float, n_terms: int) -> float:
    """Bound on the error of a central difference of ``J = value`` along a unit vector of the
    log-weights (see the module docstring): truncation plus rounding."""
    return eps**2 * abs(value) + n_terms * np.finfo(np.float64).eps / 2 * abs(value) / eps


def _n_terms(params) -> int:
    return params.s0.shape[0] * PROBLEM.n_agents * (PROBLEM.n_steps + 1)


@pytest.mark.slow
def test_closed_loop_gradient_matches_central_differences(grad_fn, start):
    params = stack([GOOD_1, GOOD_2, GOOD_2])  # the shape of the other tests: no new compile
    check = G.finite_difference_check(
        PROBLEM, start, params, OBJECTIVE, eps=EPS, directions=3,
        value_and_grad=lambda w: grad_fn(w, params),
    )  # fmt: skip
    bound = fd_error_bound(float(grad_fn(start, params).value), EPS, _n_terms(params))
    for g, fd in check["pairs"]:
        assert abs(g - fd) <= bound, (g, fd, bound)
        assert abs(fd) > 10 * bound, (fd, bound)  # resolved: not a trivially zero gradient
    assert check["rel_err"] <= bound / min(abs(fd) for _, fd in check["pairs"])


def test_every_weight_gets_a_gradient(grad_fn, start):
    """Each coordinate of the gradient (every diagonal entry of Q, R, P, 1/gamma and m) equals the
    central difference of the objective along it, to the difference's error bound, and that
    difference is resolved (ten bounds or more): every weight matters, and its gradient says by
    how much."""
    params = stack([GOOD_1, GOOD_2, GOOD_2])
    out = grad_fn(start, params)
    assert not np.any(np.asarray(out.excluded))
    flat, unravel = ravel_pytree(start)
    grad, _ = ravel_pytree(out.grad)
    names = [f"{k}[{i}]" for k, v in start._asdict().items() for i in range(np.size(v))]
    assert len(names) == flat.size == 10  # Q 3, R 2, P 3, 1/gamma, m
    bound = fd_error_bound(float(out.value), EPS, _n_terms(params))
    J = lambda x: float(grad_fn(unravel(x), params).value)
    for i, name in enumerate(names):
        e = jnp.zeros(flat.size).at[i].set(EPS)
        fd = (J(flat + e) - J(flat - e)) / (2 * EPS)
        assert abs(float(grad[i]) - fd) <= bound, (name, float(grad[i]), fd, bound)
        assert abs(fd) > 10 * bound, (name, fd, bound)


def test_diverged_lane_gives_zero_flagged_gradient(grad_fn, start):
    with_bad = grad_fn(start, stack([GOOD_1, BAD, BAD]))
    assert np.asarray(with_bad.excluded).tolist() == [False, True, True]
    assert np.isnan(np.asarray(with_bad.lane_values)[1])  # reported, not averaged in
    alone = grad_fn(start, stack([GOOD_1, GOOD_1, GOOD_1]))  # same shape: no recompile
    np.testing.assert_allclose(float(with_bad.value), float(alone.value), rtol=1e-12)
    for a, b in zip(jax.tree.leaves(with_bad.grad), jax.tree.leaves(alone.grad)):
        assert np.all(np.isfinite(np.asarray(a)))
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-9, atol=1e-12)
    only_bad = grad_fn(start, stack([BAD, BAD, BAD]))
    assert np.isnan(float(only_bad.value))  # no lane left: flagged as such
    for g in jax.tree.leaves(only_bad.grad):
        np.testing.assert_array_equal(np.asarray(g), 0.0)
