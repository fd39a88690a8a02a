"""Compacted batched loops (:mod:`jaxugv.ocp.compaction`): the plain ``vmap``'s results, bit for
bit, with only the lanes in need run, in slots.

Expected values come from plain ``jax.vmap`` of the same per-lane code (compaction off), never
from the compacted code itself.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scenarios import ROBUST_REF

import jaxugv
from jaxugv.models.model import get_model
from jaxugv.ocp import compaction, pmp
from jaxugv.ocp.compaction import compacted, slot_count

LIMIT = 60  # the toy loop's iteration cap


def _halve(state, target):
    """A per-lane loop with a lane-dependent trip count: ``x <- x / 2 + 1e-3 sin x`` until
    ``x <= target`` (or :data:`LIMIT` steps); the state as it is where it stops at once."""
    return jax.lax.while_loop(lambda c: _needs(c, target), _step, state)


def _needs(state, target):
    x, k = state
    return (x > target) & (k < LIMIT)


def _step(state):
    x, k = state
    return x / 2 + 1e-3 * jnp.sin(x), k + 1


def _plain(*args):
    return jax.jit(jax.vmap(_halve))(*args)


def test_slot_count():
    assert [slot_count(b) for b in (1, 6, 31)] == [1, 6, 31]  # small batches: plain vmap
    assert [slot_count(b) for b in (32, 33, 216, 512)] == [4, 8, 28, 64]  # B / 8, whole vectors
    assert [slot_count(b, 16) for b in (31, 640, 2560, 2561)] == [31, 40, 160, 164]  # B / 16


@pytest.mark.parametrize("regime", ["none", "few", "all"])
def test_compacted_loop_equals_the_plain_vmap(regime):
    """No lane in need (the state comes back as it is), 5 of 64 (one round of 8 slots), every
    lane (8 rounds): the same values and trip counts as the plain vmap, bit for bit."""
    rng = np.random.default_rng(7)
    x = jnp.asarray(rng.uniform(1.0, 1e6, 64))
    target = {"none": x + 1.0, "few": jnp.where(jnp.arange(64) % 13 == 0, 1e-3, x), "all": 1e-3}
    target = jnp.broadcast_to(jnp.asarray(target[regime]), (64,))
    state = (x, jnp.zeros(64, jnp.int32))
    wrapped = compacted(_halve, _needs)
    got = jax.jit(jax.vmap(wrapped))(state, target)
    want = _plain(state, target)
    for g, w in zip(got, want):
        np.testing.assert_array_equal(g, w)
    trips = np.asarray(want[1])
    assert {"none": trips.max() == 0, "few": np.sum(trips > 0) == 5, "all": trips.min() > 0}[regime]
    # the rounds run at the slot width: the gathered loop's carry is [8] wide
    jaxpr = str(jax.make_jaxpr(jax.vmap(wrapped))(state, target))
    assert "f64[8]" in jaxpr and "while" in jaxpr


def test_nested_vmaps_are_one_batch():
    """vmap over 8 x 8 (agents inside lanes, as the closed loop batches its solves): merged
    into one batch of 64 lanes, the same values as the plain nested vmap; a shared (unbatched)
    input is broadcast."""
    rng = np.random.default_rng(8)
    x = jnp.asarray(rng.uniform(1.0, 1e6, (8, 8)))
    target = jnp.where(rng.uniform(size=(8, 8)) < 0.1, 1e-3, 2e6)
    state = (x, jnp.zeros((8, 8), jnp.int32))
    inner = lambda f: jax.vmap(f, in_axes=((0, 0), 0))
    got = jax.jit(jax.vmap(inner(compacted(_halve, _needs))))(state, target)
    want = jax.jit(jax.vmap(inner(_halve)))(state, target)
    for g, w in zip(got, want):
        np.testing.assert_array_equal(g, w)
    shared = jax.jit(jax.vmap(compacted(_halve, _needs), in_axes=((0, 0), None)))
    plain = jax.jit(jax.vmap(_halve, in_axes=((0, 0), None)))
    flat = (x.ravel(), jnp.zeros(64, jnp.int32))
    for g, w in zip(shared(flat, 1.0), plain(flat, 1.0)):
        np.testing.assert_array_equal(g, w)


def test_by_batch_size_runs_the_batch_program_from_min_batch_lanes():
    """``by_batch_size(per_lane, large)``: one lane and batches below ``MIN_BATCH`` (nested
    vmaps merged: 4 x 4) run ``vmap(per_lane)``; from ``MIN_BATCH`` lanes (4 x 8, the target
    batched or shared) ``large`` on the whole batch, which gives the same values here."""
    sizes = []

    def large(state, target):
        jax.debug.callback(lambda n: sizes.append(int(n)), state[0].shape[0])
        return jax.vmap(_halve)(state, target)

    both = compaction.by_batch_size(_halve, large)
    nested = lambda f, t_axis: jax.vmap(
        jax.vmap(f, in_axes=((0, 0), t_axis)), in_axes=((0, 0), t_axis)
    )
    rng = np.random.default_rng(9)
    for shape, t_axis in (((), None), ((4, 4), 0), ((4, 8), 0), ((4, 8), None)):
        x = jnp.asarray(rng.uniform(1.0, 1e3, shape))
        state = (x, jnp.zeros(shape, jnp.int32))
        target = jnp.full(shape if t_axis == 0 else (), 0.5)
        run = (lambda f: f) if shape == () else (lambda f: nested(f, t_axis))
        got, want = jax.jit(run(both))(state, target), jax.jit(run(_halve))(state, target)
        jax.effects_barrier()
        for g, w in zip(got, want):
            np.testing.assert_array_equal(g, w)
    assert sizes == [compaction.MIN_BATCH, compaction.MIN_BATCH]


def _robust_batch(b: int):
    """``b`` first-sample TPBVPs of the thesis UGV: the robust start towards ROBUST_REF,
    perturbed per lane, gamma from 2 to 25 (the low ones hard), plant disturbance zero."""
    rng = np.random.default_rng(5)
    s0 = jnp.asarray(np.array([5.0, 0.0, 0.0]) + rng.normal(0.0, 0.5, (b, 3)))
    r = jnp.broadcast_to(jnp.asarray(ROBUST_REF, jnp.float64), (b, 3))
    cp = jaxugv.ControllerParams(
        Q=jnp.broadcast_to(jnp.asarray([1e4, 500.0, 200.0]), (b, 3)),
        R=jnp.broadcast_to(jnp.asarray([15.0, 15.0]), (b, 2)),
        P=jnp.broadcast_to(jnp.asarray([30.0, 50.0, 50.0]), (b, 3)),
        u_max=jnp.full((b,), 20.0),
        inv_gamma=jnp.asarray(1.0 / rng.uniform(2.0, 25.0, b)),
        w_bound=jnp.full((b, 2), jnp.inf),
        tp=jnp.full((b,), 0.1),
    )
    return s0, r, jnp.zeros((b, 3)), cp


def test_newton_phase_of_a_solver_batch_is_the_plain_vmaps(monkeypatch):
    """A batch of 48 solves (6 slots of 8): Newton from zero (every lane: 6 rounds), then
    Broyden from its Jacobians with 3 steps before Newton (a few lanes hand over) give the
    plain vmap's solves bit for bit (compaction off: ``MIN_BATCH`` above the batch)."""
    model = get_model("thesis")
    s0, r, d, cp = _robust_batch(48)
    cold = jnp.zeros_like(s0)

    def solve(lam, jac_inv=None):
        one = lambda s, r, l, d, cp, J: pmp.solve_shooting(
            s, r, l, d, cp, jac_inv_guess=J, model=model, horizon_steps=10, max_iter=6
        )
        return jax.jit(jax.vmap(one))(s0, r, lam, d, cp, jac_inv)

    def both(lam, jac_inv=None):
        fast = solve(lam, jac_inv)
        with monkeypatch.context() as patch:
            patch.setattr(compaction, "MIN_BATCH", 10**9)
            ref = solve(lam, jac_inv)
        for name in ("status", "lam0", "u0", "iterations", "jac_inv", "residual"):
            np.testing.assert_array_equal(getattr(fast, name), getattr(ref, name), err_msg=name)
        return ref

    newton = both(cold)
    assert np.all(np.asarray(newton.iterations) > 0)
    lam = newton.lam0 * (1.0 + 0.2 * jnp.sin(jnp.arange(48.0)))[:, None]  # moved off the root
    broyden = both(lam, newton.jac_inv)
    handed_over = np.asarray(broyden.iterations) > 3  # Broyden's 3 steps did not converge
    assert 0 < handed_over.sum() < 48
