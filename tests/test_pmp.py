"""Pontryagin shooting (jaxugv.ocp.pmp, jaxugv.ocp.robust) against closed forms and independent
solutions.

Expected values come from SPEC §2-§3 closed forms, scipy Riccati integration, a direct
transcription optimised by L-BFGS-B, and the independent numpy implementation in
``benchmarks/numpy_reference.py`` -- never from jaxugv's own output.
"""

from __future__ import annotations

import dataclasses
import functools
import re
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxugv
from jaxugv.ocp import pmp
from jaxugv.ocp.lanes import lanes_last
from jaxugv.options import ConfigError

sys.path.insert(0, str(Path(__file__).resolve().parent))
from helpers import (  # noqa: E402
    R_THESIS,
    S0_THESIS,
    THESIS_P,
    THESIS_Q,
    THESIS_R,
    U_MAX,
    broyden_fn,
    direct_J,
    direct_solve,
    newton_fn,
    numpy_reference,
    path_fn,
    pmp_cost,
    residual_fn,
    riccati_S0,
    thesis_controller,
)

from jaxugv.models.dynamics import THESIS

R_REF = jnp.array(R_THESIS)
S_FIRST = jnp.array(S0_THESIS)  # thesis first sample: large error, u1 saturated
S_SMALL = jnp.array([19.0, 0.0, 0.4])  # small error: nothing saturates
S_MID = jnp.array([5.62, 4.98, 0.105])  # mid-transient state of the thesis run (t ~ 0.25 s)
ZERO3 = jnp.zeros(3)


# ------------------------------------------------------------------ 1. closed forms (SPEC §2-§3)
def _random_points(n, seed, lam_scale):
    rng = np.random.default_rng(seed)
    s = rng.uniform([-30, -10, -1.5], [30, 10, 1.5], (n, 3))
    r = rng.uniform([-30, -2, -1.5], [30, 2, 1.5], (n, 3))
    u = rng.uniform(-20, 20, (n, 2))
    w = rng.uniform(-0.5, 0.5, (n, 2))
    d = rng.uniform(-1, 1, (n, 3))
    lam = rng.normal(0.0, lam_scale, (n, 3))
    return s, r, u, w, d, lam


_costate_batch = jax.jit(
    jax.vmap(lambda *a: pmp.costate_rhs(*a, model=THESIS), in_axes=(0, 0, 0, 0, 0, 0, None))
)
_saddle_batch = jax.jit(
    jax.vmap(lambda *a: pmp.saddle_point(*a, model=THESIS), in_axes=(0, 0, 0, None))
)
_control_batch = jax.jit(
    jax.vmap(lambda *a: pmp.optimal_control(*a, model=THESIS), in_axes=(0, 0, 0, None))
)


@pytest.mark.parametrize("with_w", [False, True])
def test_costate_rhs_matches_closed_form(with_w):
    cp = thesis_controller()
    s, r, u, w, d, lam = _random_points(500, seed=1, lam_scale=1e3)
    if not with_w:
        w, d = np.zeros_like(w), np.zeros_like(d)
    got = np.asarray(_costate_batch(s, u, w, lam, r, d, cp))
    Q = np.asarray(THESIS_Q)
    x, v, th = s.T
    expected = np.stack(
        [
            -2 * Q[0] * (x - r[:, 0]),
            -2 * Q[1] * (v - r[:, 1]) - lam[:, 0],
            -2 * Q[2] * (th - r[:, 2]) + lam[:, 1] * u[:, 0] * np.sin(th),
        ],
        axis=1,
    )
    # Roundoff only: terms up to ~1e6 (Q11 * 60), fastmath sin within 4e-16 of numpy's.
    np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-9)


def test_optimal_control_closed_form_with_saturation():
    cp = thesis_controller()
    s, _, _, _, d, lam = _random_points(2000, seed=2, lam_scale=600.0)
    got = np.asarray(_control_batch(s, lam, d, cp))
    u1 = -lam[:, 1] * np.cos(s[:, 2]) / (2 * THESIS_R[0])
    u2 = -lam[:, 2] / (2 * THESIS_R[1])
    unclipped = np.stack([u1, u2], axis=1)
    saturated = np.abs(unclipped) > U_MAX
    # The sample must exercise both branches of the clip, on both channels.
    assert saturated[:, 0].sum() > 100 and (~saturated[:, 0]).sum() > 100
    assert saturated[:, 1].sum() > 100 and (~saturated[:, 1]).sum() > 100
    # Roundoff: |u| <= 20, fastmath cos within 4e-16 of numpy's, scaled by |lam2|/30 < ~1e2.
    np.testing.assert_allclose(got, np.clip(unclipped, -U_MAX, U_MAX), rtol=1e-13, atol=1e-13)
    assert np.all(got[saturated] == np.sign(unclipped[saturated]) * U_MAX)  # exactly on the box


@pytest.mark.parametrize("w_bound", [(np.inf, np.inf), (0.2, 0.3)])
def test_saddle_point_worst_case_disturbance(w_bound):
    inv_gamma = 0.25  # gamma = 4
    cp = thesis_controller(inv_gamma=inv_gamma, w_bound=w_bound)
    s, _, _, _, d, lam = _random_points(1000, seed=3, lam_scale=3.0)
    u, w = (np.asarray(a) for a in _saddle_batch(s, lam, d, cp))
    w_free = inv_gamma * lam[:, 1:] / 2
    expected = np.clip(w_free, -np.asarray(w_bound), np.asarray(w_bound))
    if np.isfinite(w_bound[0]):  # the bound must actually bind somewhere, on both channels
        assert np.all((np.abs(w_free) > np.asarray(w_bound)).sum(0) > 50)
    np.testing.assert_allclose(w, expected, rtol=1e-14, atol=1e-15)  # exact products
    # u* is unaffected by the disturbance player (w enters H additively).
    np.testing.assert_array_equal(u, np.asarray(_control_batch(s, lam, d, thesis_controller())))
    # Plain NMPC (inv_gamma = 0) has no disturbance player.
    w0 = np.asarray(_saddle_batch(s, lam, d, thesis_controller())[1])
    assert np.all(w0 == 0.0)


def _thesis_field_closed_form(z, r, d, inv_gamma, w_bound):
    """``zdot`` of the thesis TPBVP (SPEC §2-§3) in numpy: ``u*``, ``w*``, ``f`` and ``-dH/ds``."""
    Q, R = np.asarray(THESIS_Q), np.asarray(THESIS_R)
    x, v, th, l1, l2, l3 = z.T
    u1 = np.clip(-l2 * np.cos(th) / (2 * R[0]), -U_MAX, U_MAX)
    u2 = np.clip(-l3 / (2 * R[1]), -U_MAX, U_MAX)
    w1, w2 = (np.clip(inv_gamma * lam / 2, -b, b) for lam, b in zip((l2, l3), w_bound))
    f = [v + d[:, 0], u1 * np.cos(th) + w1 + d[:, 1], u2 + w2 + d[:, 2]]
    lamdot = [
        -2 * Q[0] * (x - r[:, 0]),
        -2 * Q[1] * (v - r[:, 1]) - l1,
        -2 * Q[2] * (th - r[:, 2]) + l2 * u1 * np.sin(th),
    ]
    return np.stack(f + lamdot, axis=1)


@pytest.mark.parametrize("layout", ["vmap", "lanes_last"])
def test_row_field_matches_closed_form_and_vector_field(layout):
    """``augmented_field(rows=True)`` (multiple shooting's segment flows) is the TPBVP field:
    the closed form, and the vector form to rounding, with the clips of both players binding;
    a model that does not declare ``lanes_last`` (stacked vectors) likewise."""
    inv_gamma, w_bound = 0.25, (0.2, np.inf)
    cp = thesis_controller(inv_gamma=inv_gamma, w_bound=w_bound)
    s, r, _, _, d, lam = _random_points(1000, seed=4, lam_scale=600.0)
    z = np.concatenate([s, lam], axis=1)
    expected = _thesis_field_closed_form(z, r, d, inv_gamma, w_bound)
    lane_first = dataclasses.replace(THESIS, name="thesis-lane-first", lanes_last=False)
    for model in (THESIS, lane_first):
        got = {}
        for rows in (True, False):
            f = lambda z, r, d, cp: pmp.augmented_field(z, r, d, cp, model, rows=rows)
            f = lanes_last(f) if layout == "lanes_last" and model.lanes_last else f
            got[rows] = np.asarray(jax.jit(jax.vmap(f, in_axes=(0, 0, 0, None)))(z, r, d, cp))
        # Roundoff: terms up to ~1e6 (Q11 * 60), fastmath sin/cos within 4e-16 of numpy's.
        np.testing.assert_allclose(got[True], expected, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(got[True], got[False], rtol=1e-14, atol=1e-10)


# ------------------------------------------------------------------ 2. shooting converges
def test_newton_and_broyden_converge_on_thesis_first_sample():
    cp = thesis_controller()
    residual = residual_fn(20)
    newton = newton_fn(20)(S_FIRST, R_REF, ZERO3, cp)
    # Seed Broyden with the inverse Jacobian of a Newton solve at a nearby state.
    near = newton_fn(20)(S_FIRST + jnp.array([0.01, 0.05, 0.01]), R_REF, ZERO3, cp)
    assert int(near.status) == jaxugv.CONVERGED
    broyden_cold = broyden_fn(20)(S_FIRST, R_REF, ZERO3, near.jac_inv, cp)
    broyden_warm = broyden_fn(20)(S_FIRST, R_REF, near.lam0, near.jac_inv, cp)
    scale = float(jnp.max(jnp.abs(newton.lam0)))  # ~3e4
    for sol in (newton, broyden_cold, broyden_warm):
        assert int(sol.status) == jaxugv.CONVERGED
        F = np.asarray(residual(sol.lam0, S_FIRST, R_REF, cp))  # recomputed independently
        assert np.max(np.abs(F)) < 1e-9
        assert float(sol.residual) < 1e-9
        assert 0 < int(sol.iterations) < 20
        # The TPBVP solution is unique here: all agree to residual / Jacobian level, <1e-12 rel.
        np.testing.assert_allclose(
            np.asarray(sol.lam0), np.asarray(newton.lam0), rtol=0, atol=1e-12 * scale
        )
        # The applied control is u*(s0, lam0) (first sample: u1 pinned at +u_max).
        u = np.asarray(pmp.optimal_control(S_FIRST, sol.lam0, ZERO3, cp, model=THESIS))
        np.testing.assert_allclose(np.asarray(sol.u0), u, rtol=1e-14, atol=0)  # roundoff only
        assert np.asarray(sol.u0)[0] == U_MAX
    # Newton's returned jac_inv inverts the residual's Jacobian, here by central differences
    # (step 1e-2 on lam ~ 4e1..3e4: truncation ~ h^2 F''' and roundoff ~ 1e-12 / h, both < 1e-6).
    h = 1e-2
    J = np.stack(
        [
            (
                np.asarray(residual(newton.lam0 + h * e, S_FIRST, R_REF, cp))
                - np.asarray(residual(newton.lam0 - h * e, S_FIRST, R_REF, cp))
            )
            / (2 * h)
            for e in jnp.eye(3)
        ],
        axis=1,
    )
    np.testing.assert_allclose(np.asarray(newton.jac_inv) @ J, np.eye(3), rtol=0, atol=1e-6)


def test_a_seeded_solve_is_a_newton_solve_then_broyden_from_its_jacobian():
    """``seed`` (the closed loop's first sample) replaces the two solves it used to take, bit
    for bit: Newton from the guess, then Broyden from the same guess with the inverse Jacobian
    Newton ended with; the ``jac_inv_guess`` given is ignored. A lane of the same batch with
    ``seed`` false is the plain Broyden solve from its own ``jac_inv_guess``."""
    cp = thesis_controller()
    starts = jnp.stack([S_FIRST, S_FIRST + jnp.array([0.3, 0.1, 0.05])])
    per_lane = lambda f, *axes: jax.vmap(f, in_axes=(0, None, None, *axes))
    newton = per_lane(newton_fn(20), None)(starts, R_REF, ZERO3, cp)
    broyden = per_lane(broyden_fn(20), 0, None)(starts, R_REF, ZERO3, newton.jac_inv, cp)
    seeded = jax.jit(
        jax.vmap(
            lambda s, M, seed: pmp.solve_shooting(
                s, R_REF, ZERO3, ZERO3, cp, jac_inv_guess=M, seed=seed, model=THESIS
            )
        )
    )(starts, jnp.stack([7.0 * jnp.ones((3, 3)), newton.jac_inv[1]]), jnp.array([True, False]))
    assert np.all(np.asarray(broyden.status) == jaxugv.CONVERGED)
    assert np.all(np.asarray(broyden.iterations) > 0)
    for name in pmp.ShootingSolution._fields:
        np.testing.assert_array_equal(getattr(seeded, name), getattr(broyden, name), err_msg=name)


def test_newton_without_lapack_equals_newton_with_it():
    """The elimination path of split agents (no LAPACK, jaxugv.ocp.linalg) is the same Newton."""
    cp = thesis_controller()
    ref = newton_fn(20)(S_FIRST, R_REF, ZERO3, cp)
    sol = newton_fn(20, lapack=False)(S_FIRST, R_REF, ZERO3, cp)
    assert int(sol.status) == int(ref.status) == jaxugv.CONVERGED
    assert int(sol.iterations) == int(ref.iterations)
    scale = float(jnp.max(jnp.abs(ref.lam0)))
    np.testing.assert_allclose(np.asarray(sol.lam0), np.asarray(ref.lam0), atol=1e-12 * scale)
    # both invert the same Jacobian: M_elim @ M_lapack^-1 = I to rounding (J's cond is ~2 here)
    product = np.asarray(sol.jac_inv) @ np.linalg.inv(np.asarray(ref.jac_inv))
    np.testing.assert_allclose(product, np.eye(3), rtol=0, atol=1e-13)
    # and it calls no LAPACK kernel (whose batched LU deadlocks split CPU programs)
    for lapack, calls in [(True, True), (False, False)]:
        text = newton_fn(20, lapack).lower(S_FIRST, R_REF, ZERO3, cp).as_text()
        assert ("lapack_" in text) == calls


# ------------------------------------------------------------------ 3./4. direct method
H_FINE = 100  # PMP horizon steps for the comparisons (h = 1e-3)
M_DIRECT = 50  # direct intervals, Delta = 2e-3: two PMP steps per interval


def _pmp_solution(s0, cp):
    sol = newton_fn(H_FINE)(s0, R_REF, ZERO3, cp)
    assert int(sol.status) == jaxugv.CONVERGED
    z, u = (np.asarray(a) for a in path_fn(H_FINE)(sol.lam0, s0, R_REF, cp))
    return sol, z, u


def _interval_means(u):
    """Simpson mean of u* over each direct interval (nodes 2k, 2k+1, 2k+2 of the PMP path)."""
    return (u[0:-1:2] + 4 * u[1::2] + u[2::2]) / 6


def test_pmp_matches_direct_method_unsaturated():
    cp = thesis_controller()
    sol, z, u = _pmp_solution(S_SMALL, cp)
    assert np.all(np.abs(u) < 0.5 * U_MAX)  # genuinely unsaturated
    J_pmp = pmp_cost(z, u, R_REF, cp)
    h = float(cp.tp) / H_FINE
    udot = np.diff(u, axis=0) / h
    uddot_max = np.abs(np.diff(u, 2, axis=0)).max() / h**2
    for M in (M_DIRECT,):
        U, J_dir, res = direct_solve(S_SMALL, R_REF, cp, M)
        assert res.proj_grad < 1e-6, res.message  # KKT point (|dJ/dU_k| ~ Delta |u| R ~ 1)
        delta = float(cp.tp) / M
        # Restricting u to piecewise constants costs, to leading order, the control energy of
        # u* - (its interval means): sum_i R_i * Delta^2/12 * ∫ udot_i^2 (the state sees only
        # O(Delta^2)). Both sides are far above the quadrature errors (RK4/Simpson, h^4 ~ 1e-12
        # relative), so the predicted gap must hold to a few %; a wrong PMP solution (even a
        # 1e-3 error in lam) would change the gap at first order.
        gap_pred = float((np.asarray(cp.R) * udot**2).sum() * h * delta**2 / 12)
        assert J_dir - J_pmp == pytest.approx(gap_pred, rel=0.03)
        assert abs(J_dir - J_pmp) / J_pmp < 1e-6  # J agreement: gap ~ 6e-7 relative at M = 50
        # First control: the direct U0 is the mean of u* over [0, Delta], so it differs from
        # u*(t_k) by about udot(0) Delta / 2; allow max|udot| Delta / 2 plus the O(Delta^2) term.
        tol_first = np.abs(udot).max(0) * delta / 2 + uddot_max * delta**2
        assert np.all(np.abs(U[0] - np.asarray(sol.u0)) <= tol_first)
        if M == M_DIRECT:
            # Whole profile vs interval means of u*: they differ at O(Delta^2) (the direct
            # optimum's costate is O(Delta^2) off the PMP one): Delta^2 * max|u''| / 12 ~ 2.4e-4.
            # The mean vs sampled-at-t_k difference this excludes is ~6e-2.
            np.testing.assert_allclose(
                U, _interval_means(u), rtol=0, atol=delta**2 * uddot_max / 12
            )


def test_pmp_matches_direct_method_saturated():
    cp = thesis_controller()
    sol, z, u = _pmp_solution(S_FIRST, cp)
    sat = np.abs(u[:, 0]) >= U_MAX  # u1 pinned at +u_max over the first third of the horizon
    assert 10 < sat.sum() < len(sat) - 10 and np.all(u[sat, 0] == U_MAX)
    J_pmp = pmp_cost(z, u, R_REF, cp)
    U, J_dir, res = direct_solve(S_FIRST, R_REF, cp, M_DIRECT)
    assert res.proj_grad < 1e-6, res.message  # KKT point (|dJ/dU_k| ~ Delta |u| R ~ 1)
    delta = float(cp.tp) / M_DIRECT
    # J ~ 2.3e5 is dominated by the x error the horizon cannot remove; the piecewise-constant
    # gap (~Delta^2 control energy, ~2e-7 rel) and the Simpson error across the saturation kink
    # (h^2 * jump of dL/dt ~ 1e-7 rel) bound the difference well below 1e-6 relative.
    assert abs(J_dir - J_pmp) / J_pmp < 1e-6
    assert J_dir > J_pmp - 1e-7 * J_pmp  # the direct method cannot beat the optimum
    # Interval k covers PMP nodes 2k..2k+2: fully saturated intervals must sit on the bound.
    n_sat = int(np.argmin(sat))  # first unsaturated node
    assert np.all(sat[:n_sat]) and not np.any(sat[n_sat:])
    full = np.arange(M_DIRECT) < (n_sat - 1) // 2  # intervals whose 3 nodes are all saturated
    np.testing.assert_allclose(U[full, 0], U_MAX, rtol=0, atol=1e-9)
    # Elsewhere (except the interval holding the kink, where the mean of a clipped u* is not
    # the clip of the mean: O(Delta) there) the profiles agree to O(Delta^2): 5e-4 (observed
    # ~1e-4; u2's curvature ~1e3, u1's ~1e3 away from the kink, Delta^2 = 4e-6).
    kink = (n_sat - 1) // 2
    smooth = np.ones(M_DIRECT, bool)
    smooth[kink] = False
    np.testing.assert_allclose(U[smooth], _interval_means(u)[smooth], rtol=0, atol=5e-4)
    udot_max = np.abs(np.diff(u[:, 0])).max() * H_FINE / float(cp.tp)
    assert abs(U[kink, 0] - _interval_means(u)[kink, 0]) <= udot_max * delta
    # First control u*(t_k): u1 on the bound in both; u2 within udot Delta / 2 (+ slack).
    assert U[0, 0] == pytest.approx(U_MAX, abs=1e-9)
    udot2 = np.abs(np.diff(u[:, 1])).max() * H_FINE / float(cp.tp)
    assert abs(U[0, 1] - float(sol.u0[1])) <= 0.6 * udot2 * delta


def _smooth_perturbations(n, t, seed):
    """``n`` random smooth ``delta [M, 2]`` (low-order Fourier series), max |delta| = 1."""
    rng = np.random.default_rng(seed)
    T = t[-1] + (t[1] - t[0]) / 2
    out = []
    for _ in range(n):
        a = rng.normal(size=(4, 2))
        b = rng.normal(size=(4, 2))
        k = np.arange(4)[:, None, None]
        delta = (
            a[:, None] * np.cos(np.pi * k * t[None, :, None] / T)
            + b[:, None] * np.sin(np.pi * (k + 1) * t[None, :, None] / T)
        ).sum(0)
        out.append(delta / np.abs(delta).max())
    return out


def test_perturbing_optimal_control_raises_cost_quadratically():
    cp = thesis_controller()
    _, _, u = _pmp_solution(S_SMALL, cp)
    # u* on the fine grid as a piecewise-constant control: its mean over each interval (Simpson
    # on the PMP nodes), O(Delta^2) from the discrete optimum, so the first variation of the
    # discretised J there is tiny. (Sampling u* at the interval starts instead leaves an O(Delta)
    # gradient: the antisymmetric part below is then ~1 and some perturbations lower J.)
    U = _interval_means(u)
    t = (np.arange(M_DIRECT) + 0.5) * float(cp.tp) / M_DIRECT
    J0 = direct_J(U, S_SMALL, R_REF, cp)
    eps = 0.05
    for delta in _smooth_perturbations(5, t, seed=4):
        dJ = {
            e: direct_J(U + e * delta, S_SMALL, R_REF, cp) - J0
            for e in (eps, -eps, 2 * eps, -2 * eps)
        }
        assert all(v > 0 for v in dJ.values())  # dJ ~ 1e-3..1e-2, roundoff of J ~ 1e-13
        # dJ(e) = g e + q e^2 + c e^3 + O(e^4), q ~ ∫ R delta^2 ~ 1. Stationarity: the odd part
        # (g e + c e^3) is below 0.5% of the even part (observed <= 5e-4; ~1 if not optimal).
        odd, even = dJ[eps] - dJ[-eps], dJ[eps] + dJ[-eps]
        assert abs(odd) < 5e-3 * even
        # Quadratic growth: dJ(2 eps) / dJ(eps) = 4 up to the odd part (-2 g / (q eps) <~ 1e-3).
        assert dJ[2 * eps] / dJ[eps] == pytest.approx(4.0, rel=5e-3)
        # The even part is quadratic up to O(eps^2) quartic terms (observed 1e-6 off 4).
        assert (dJ[2 * eps] + dJ[-2 * eps]) / even == pytest.approx(4.0, rel=1e-4)


def test_feasible_perturbations_raise_cost_when_saturated():
    cp = thesis_controller()
    _, _, u = _pmp_solution(S_FIRST, cp)
    U = u[1::2]
    t = (np.arange(M_DIRECT) + 0.5) * float(cp.tp) / M_DIRECT
    on_bound = np.abs(U) >= U_MAX
    assert on_bound[:, 0].sum() > 5
    J0 = direct_J(U, S_FIRST, R_REF, cp)
    for delta in _smooth_perturbations(3, t, seed=5):
        delta = np.where(on_bound, -np.sign(U) * np.abs(delta), delta)  # point into the box
        for eps in (0.05, 0.2):
            # J ~ 2.3e5: the increase (>= ~1e-3) is far above roundoff (~1e-10).
            assert direct_J(np.clip(U + eps * delta, -U_MAX, U_MAX), S_FIRST, R_REF, cp) > J0


# ------------------------------------------------------------------ 5. linear-quadratic cases
# With horizon_steps = 100 (h = 1e-3) the RK4 error of the shooting map is ~(h * rate)^4 with
# rate = sqrt(Q/R) <= sqrt(500/15) ~ 5.8 (or (Q11/R11)^(1/4) ~ 5.1): ~1e-9 at most; the Newton
# tolerance (1e-10 on lam ~ 1e1..1e3) and scipy's 1e-12 are smaller still, so rtol = 2e-8.
LQ_RTOL = 2e-8


def _solve_lq(s0, r, cp):
    sol = newton_fn(H_FINE)(jnp.asarray(s0), jnp.asarray(r), ZERO3, cp)
    assert int(sol.status) == jaxugv.CONVERGED
    _, u = path_fn(H_FINE)(sol.lam0, jnp.asarray(s0), jnp.asarray(r), cp)
    assert np.abs(np.asarray(u)).max() < 0.5 * U_MAX  # linear regime: no saturation anywhere
    return np.asarray(sol.lam0)


@pytest.mark.parametrize("gamma", [None, 10.0])
def test_theta_channel_matches_scalar_riccati(gamma):
    """x = xr, v = 0: lam1 = lam2 = 0, and theta is the scalar LQ (game) ``thetadot = u2 + w2``."""
    cp = thesis_controller(inv_gamma=0.0 if gamma is None else 1.0 / gamma)
    thr, e0 = np.pi / 6, -0.3
    lam = _solve_lq([20.0, 0.0, thr + e0], [20.0, 0.0, thr], cp)
    S0 = riccati_S0(
        0.0,
        1.0,
        THESIS_Q[2],
        THESIS_R[1],
        THESIS_P[2],
        0.1,
        Dw=None if gamma is None else 1.0,
        gamma=gamma,
    )[0, 0]
    np.testing.assert_allclose(lam[:2], 0.0, atol=1e-10)
    np.testing.assert_allclose(lam[2], 2 * S0 * e0, rtol=LQ_RTOL)
    if gamma is not None:  # the game's S grows backward (1/R22 < 1/gamma): clearly not plain LQ
        S_plain = riccati_S0(0.0, 1.0, THESIS_Q[2], THESIS_R[1], THESIS_P[2], 0.1)[0, 0]
        assert S0 > 1.1 * S_plain


@pytest.mark.parametrize("gamma", [None, 10.0])
def test_xv_channel_matches_double_integrator_riccati(gamma):
    """theta0 = thr = 0: lam3 = 0 and (x, v) is the double integrator ``vdot = u1 (+ w1)``."""
    cp = thesis_controller(inv_gamma=0.0 if gamma is None else 1.0 / gamma)
    e0 = np.array([-0.5, -0.3])  # lam2 = 2 (S21 ex + S22 ev) ~ -90: not a cancellation
    lam = _solve_lq([20.0 + e0[0], e0[1], 0.0], [20.0, 0.0, 0.0], cp)
    S0 = riccati_S0(
        [[0, 1], [0, 0]],
        [[0], [1]],
        THESIS_Q[:2],
        THESIS_R[0],
        THESIS_P[:2],
        0.1,
        Dw=None if gamma is None else [[0], [1]],
        gamma=gamma,
    )
    np.testing.assert_allclose(lam[2], 0.0, atol=1e-10)
    np.testing.assert_allclose(lam[:2], 2 * S0 @ e0, rtol=LQ_RTOL)


# ------------------------------------------------------------------ 6. horizon discretisation
@pytest.mark.parametrize("s0", [S_FIRST, S_MID], ids=["first_sample", "mid_transient"])
def test_horizon_steps_converged(s0):
    cp = thesis_controller()
    lam = {H: np.asarray(newton_fn(H)(s0, R_REF, ZERO3, cp).lam0) for H in (10, 20, 100)}
    scale = np.abs(lam[100]).max()
    err = {H: np.abs(lam[H] - lam[100]).max() / scale for H in (10, 20)}
    # Relative to max|lam| (lam1 ~ 3e4 dominates; the small lam3 ~ 4..40 carries absolute errors
    # ~1e-2 at H = 10, i.e. up to 1.5e-3 of itself). SPEC: about 1e-5; observed <= 5e-6.
    assert err[10] < 1e-5 and err[20] < 1e-5
    # RK4 is 4th order: halving h cuts the error ~16x (>= 8 allows for the saturation kink).
    assert err[10] / err[20] > 8


# ------------------------------------------------------------------ 7. numpy reference
CL_STEPS, CL_TS = 50, 0.01  # t_stop = 0.5
CL_W = np.asarray(jaxugv.thesis_disturbance(42))
INV_GAMMAS = np.array([0.0, 0.05])  # nominal, robust (gamma = 20)


@functools.lru_cache(maxsize=1)
def _numpy_closed_loop():
    """Independent numpy closed loop (``benchmarks/numpy_reference.py``), nominal + robust lanes."""
    B = len(INV_GAMMAS)
    return numpy_reference().simulate_numpy(
        np.tile(S0_THESIS, (B, 1)),
        np.tile(R_THESIS, (B, 1)),
        np.tile(THESIS_Q, (B, 1)),
        np.tile(THESIS_R, (B, 1)),
        np.tile(THESIS_P, (B, 1)),
        np.tile(CL_W, (B, 1)),
        INV_GAMMAS,
        u_max=U_MAX,
        Tp=0.1,
        Ts=CL_TS,
        t_stop=CL_STEPS * CL_TS,
        horizon_steps=20,
    )


_simulate = jax.jit(jaxugv.simulate, static_argnums=0)  # one compile per Problem (method)


def _scenario(inv_gamma: float) -> jaxugv.ScenarioParams:
    """One UGV, thesis weights and first sample, seed-42 plant disturbance (SPEC §4)."""
    f64 = lambda a: jnp.asarray(a, jnp.float64)
    return jaxugv.ScenarioParams(
        s0=f64([S0_THESIS]),
        master_ref=f64(R_THESIS),
        Q=f64([THESIS_Q]),
        R=f64([THESIS_R]),
        P=f64([THESIS_P]),
        w=f64(CL_W),
        inv_gamma=f64(inv_gamma),
        w_bound=f64([np.inf] * 2),
        u_max=f64(U_MAX),
        tp=f64(0.1),
        ts=f64(CL_TS),
        formation_radius=f64(3.0),
    )


@pytest.mark.parametrize("method, rtol", [("newton", 0.0), ("broyden", 0.0), ("broyden", 1e-12)])
def test_closed_loop_matches_numpy_reference(method, rtol):
    out = _numpy_closed_loop()
    problem = jaxugv.Problem(n_agents=1, n_steps=CL_STEPS, solver={"method": method, "rtol": rtol})
    for lane, inv_gamma in enumerate(INV_GAMMAS):  # nominal, robust
        traj = _simulate(problem, _scenario(float(inv_gamma)))
        assert np.all(np.asarray(traj.status) == jaxugv.CONVERGED)
        assert out["residual"][:, lane].max() < 1e-10
        # the stopping rule: max |F| <= tol + rtol max |lam| (pmp.tolerance), used when rtol > 0
        lam = np.asarray(traj.lam)[:, 0]
        residual = np.asarray(traj.residual)[:, 0]
        assert np.all(residual <= 1e-10 + rtol * np.abs(lam).max(axis=-1))
        assert (residual.max() > 1e-10) == (rtol > 0)
        # rtol = 1e-12: F to ~3e-8, so lam to 2x that (|J^-1| ~ 1, cond ~2) and u = -B'lam/(2R)
        # (|B| <= 1, R = 15) to a fifteenth of it
        lam_atol = 1e-9 + 2 * rtol * np.abs(lam).max()
        for key in ("s", "u"):
            jx = np.asarray(getattr(traj, key))[:, 0]  # [T, k], agent 0
            assert jx.shape == out[key][:, lane].shape
            # Both solve F = 0 to 1e-10 on lam ~ 3e4; |J^-1| ~ 1 so lam agrees to ~1e-10 and
            # u = -lam cos / 30 to ~1e-11; 50 plant steps of Ts = 0.01 keep states within 1e-11.
            np.testing.assert_allclose(jx, out[key][:, lane], rtol=0, atol=1e-9 + lam_atol / 15)
        np.testing.assert_allclose(lam, out["lam"][:, lane], rtol=1e-12, atol=lam_atol)
        # The game's predicted worst case is w* = inv_gamma (lam2, lam3) / 2 (SPEC §3)
        # (tolerance: inv_gamma / 2 x the lam one).
        np.testing.assert_allclose(
            np.asarray(traj.w_star)[:, 0],
            0.5 * inv_gamma * out["lam"][:, lane, 1:],
            rtol=1e-12,
            atol=0.5 * inv_gamma * lam_atol + 1e-300,
        )
    # The robust lane really differs from the nominal one (the comparison is not vacuous).
    assert np.abs(out["u"][:, 1] - out["u"][:, 0]).max() > 1e-3


# ------------------------------------------------------------------ bad input (last: it clears
# the compile caches, which the tests above share)
@pytest.mark.parametrize(
    "rtol, why", [(-1e-12, "must be >= 0"), (1.0, "must be < 1"), ("1e-12", "must be a number")]
)
def test_a_bad_relative_tolerance_is_named_before_compiling(rtol, why, request):
    jax.clear_caches()  # no executable cached by an earlier test: every compile is seen
    request.getfixturevalue("no_compile")  # from here on a compile raises AssertionError
    with pytest.raises(ConfigError, match=re.escape(f"config key 'solver.rtol' = {rtol!r}: {why}")):
        jaxugv.Problem(n_agents=1, n_steps=2, solver={"rtol": rtol})  # the Problem checks itself
