"""Lanes-last batching (:mod:`jaxugv.ocp.lanes`): the same values as ``vmap`` of the per-lane code.

Expected values come from plain ``jax.vmap`` of the per-lane functions (the layout jaxugv used
before), never from the lanes-last code itself.
"""

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scenarios import ROBUST_REF, scenario, stack
from tests_support import EXACT

import jaxugv
from jaxugv.models.model import get_model, model_names
from jaxugv.ocp import pmp
from jaxugv.ocp.lanes import lanes_last
from jaxugv.sim.problem import validate_problem

BUILT_IN = [name for name in model_names() if get_model(name).lanes_last]


def _batch(model, b, seed=0):
    """Random per-lane inputs of the residual, ``b`` lanes (leading axis)."""
    rng = np.random.default_rng(seed)
    nx, nu, nw = model.nx, model.nu, model.nw
    arr = lambda *shape, scale=1.0: jnp.asarray(scale * rng.standard_normal((b, *shape)))
    cp = jaxugv.ControllerParams(
        Q=jnp.abs(arr(nx, scale=100.0)) + 1.0,
        R=jnp.abs(arr(nu, scale=10.0)) + 1.0,
        P=jnp.abs(arr(nx, scale=10.0)) + 1.0,
        u_max=jnp.full((b,), 5.0),  # some lanes saturate
        inv_gamma=jnp.abs(arr(scale=0.05)),
        w_bound=jnp.where(jnp.arange(b)[:, None] % 2 == 0, jnp.inf, 0.1) * jnp.ones((b, nw)),
        tp=jnp.full((b,), 0.3),
    )
    return arr(nx, scale=20.0), arr(nx), arr(nx), arr(nx, scale=0.1), cp


@pytest.mark.parametrize("name", BUILT_IN)
def test_declared_vector_fields_broadcast_over_trailing_lanes(name):
    model = get_model(name)
    rng = np.random.default_rng(1)
    b = 7
    s, d = (rng.standard_normal((b, model.nx)) for _ in range(2))
    u, w = rng.standard_normal((b, model.nu)), rng.standard_normal((b, model.nw))
    expected = jax.vmap(model)(s, u, w, d)
    got = model(s.T, u.T, w.T, d.T).T
    np.testing.assert_allclose(got, expected, rtol=1e-15, atol=0)
    rows = model(*(pmp.components(jnp.asarray(x.T)) for x in (s, u, w)), d.T).T  # as the solver
    np.testing.assert_allclose(rows, expected, rtol=1e-15, atol=0)


@pytest.mark.parametrize("name", BUILT_IN)
def test_lanes_last_residual_equals_vmap_nested_and_differentiated(name):
    model = get_model(name)
    plain = partial(pmp.shooting_residual, horizon_steps=4, model=model)
    lanes = lanes_last(plain)
    lam, s0, r, d, cp = _batch(model, 12)
    expected = jax.vmap(plain)(lam, s0, r, d, cp)
    assert float(jnp.max(jnp.abs(expected))) > 1.0  # a residual far from zero: a real check
    got = jax.jit(jax.vmap(lanes))(lam, s0, r, d, cp)
    np.testing.assert_array_equal(got, jax.jit(jax.vmap(plain))(lam, s0, r, d, cp))  # bitwise
    np.testing.assert_allclose(got, expected, rtol=1e-13, atol=1e-10)  # eager: other fusions

    # nested: agents (inner) of lanes (outer), s0 shared by the lanes of one agent row
    nest = lambda f: jax.vmap(jax.vmap(f, in_axes=(0, 0, 0, 0, 0)), in_axes=(0, None, 0, 0, 0))
    split = lambda a: a.reshape(3, 4, *a.shape[1:])
    args = (split(lam), s0[:4], split(r), split(d), jax.tree.map(split, cp))
    np.testing.assert_array_equal(jax.jit(nest(lanes))(*args), jax.jit(nest(plain))(*args))

    # derivatives are those of the per-lane code (custom_jvp), forward and reverse
    jac = lambda f: jax.vmap(jax.jacfwd(f))(lam, s0, r, d, cp)
    np.testing.assert_allclose(jac(lanes), jac(plain), rtol=1e-11, atol=1e-9)
    loss = lambda f, s0: jnp.sum(jax.vmap(f)(lam, s0, r, d, cp) ** 2)
    np.testing.assert_allclose(
        jax.grad(partial(loss, lanes))(s0), jax.grad(partial(loss, plain))(s0), rtol=1e-11
    )


def test_solver_batch_equals_the_lane_first_solve():
    """A vmapped Broyden/Newton solve with the lanes-last residual equals the same solve of a
    copy of the model that does not declare ``lanes_last`` (the lane-first code path)."""
    model = get_model("thesis")
    lane_first = dataclasses.replace(model, name="thesis-lane-first", lanes_last=False)
    lam, s0, r, d, cp = _batch(model, 16, seed=3)
    cp = cp._replace(tp=jnp.full((16,), 0.1), inv_gamma=jnp.zeros(16))
    s0 = s0 + jnp.asarray([[5.0, 0.0, 0.0]])
    r = jnp.broadcast_to(jnp.asarray([20.0, 0.0, np.pi / 6]), s0.shape)
    lam = jnp.zeros_like(s0)

    def solve(m, jac_inv=None):
        one = lambda s, r, l, d, cp, J: pmp.solve_shooting(
            s, r, l, d, cp, jac_inv_guess=J, model=m, horizon_steps=10, lanes_last=True
        )
        return jax.jit(jax.vmap(one))(s0, r, lam, d, cp, jac_inv)

    for jac_inv in (None, solve(model).jac_inv):  # Newton, then Broyden from its Jacobian
        fast, ref = solve(model, jac_inv), solve(lane_first, jac_inv)
        assert np.all(np.asarray(ref.status) == jaxugv.CONVERGED)
        for name in ("status", "lam0", "u0", "iterations", "jac_inv"):  # bit for bit
            np.testing.assert_array_equal(getattr(fast, name), getattr(ref, name), err_msg=name)


def test_closed_loop_default_layout_equals_vmaps_and_true_is_refused_for_other_models():
    """The default (lanes last where the model declares it): a robust
    formation batch equals the ``vmap`` layout's run (``lanes_last=False``) bit for bit; a
    model that does not declare ``lanes_last`` is refused with ``True``, naming it, and
    accepted by default (it runs in the ``vmap`` layout)."""
    items = [
        scenario(3, master_ref=ROBUST_REF),
        scenario(3, w=jaxugv.thesis_disturbance(1), master_ref=ROBUST_REF, inv_gamma=0.1),
    ]
    default = jaxugv.Problem(n_agents=3, n_steps=120, solver=EXACT)
    assert default.solver.lanes_last is None
    fast, ref = (
        jaxugv.simulate_batch(problem, stack(items))
        for problem in (default, default.replace(solver={"lanes_last": False}))
    )
    for name in ("status", "s", "u", "lam", "iterations"):
        np.testing.assert_array_equal(getattr(fast, name), getattr(ref, name), err_msg=name)
    other = dataclasses.replace(get_model("thesis"), name="thesis-lane-first", lanes_last=False)
    with pytest.raises(ValueError, match="thesis-lane-first"):
        jaxugv.simulate(default.replace(model=other, solver={"lanes_last": True}), items[0])
    validate_problem(default.replace(model=other))  # no error
