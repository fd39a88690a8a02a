"""Shared test helpers: thesis controller, an independent Riccati integrator, a direct-method cost.

Everything here that produces an *expected* value (``riccati_S0``, ``direct_cost``) is written
from the equations of SPEC §1-§3 with numpy / scipy / plain jnp, not from jaxugv's solver code.
The ``*_fn`` factories return jitted jaxugv entry points, cached per static shape so that every
test module compiles each distinct shape once (``ControllerParams`` is a traced argument: new
weights, ``inv_gamma`` or ``u_max`` never recompile).
"""

from __future__ import annotations

import functools
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from scipy.integrate import solve_ivp

import jaxugv
from jaxugv.models.dynamics import THESIS
from jaxugv.ocp import pmp

#: Thesis weights and horizon (SPEC §2).
THESIS_Q = (10000.0, 500.0, 200.0)
THESIS_R = (15.0, 15.0)
THESIS_P = (30.0, 50.0, 50.0)
U_MAX = 20.0
TP = 0.1
#: The thesis' first sample (SPEC §5): master initial state and reference of 3.2.1.
S0_THESIS = (5.0, 0.0, 0.0)
R_THESIS = (20.0, 0.0, np.pi / 6)

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def thesis_controller(**overrides) -> jaxugv.ControllerParams:
    """Thesis :class:`jaxugv.ControllerParams` (plain NMPC, no w bound), fields as float64 arrays.

    Any field can be overridden by keyword, e.g. ``thesis_controller(inv_gamma=0.1)``.
    """
    fields = dict(
        Q=THESIS_Q,
        R=THESIS_R,
        P=THESIS_P,
        u_max=U_MAX,
        inv_gamma=0.0,
        w_bound=(np.inf, np.inf),
        tp=TP,
    )
    unknown = set(overrides) - set(fields)
    if unknown:
        raise TypeError(f"unknown ControllerParams fields {unknown}")
    fields.update(overrides)
    return jaxugv.ControllerParams(**{k: jnp.asarray(v, jnp.float64) for k, v in fields.items()})


def theta_offset(w2, gamma=None, Tp=0.1, Q33=200.0, R22=15.0, P33=50.0):
    """SPEC §8's steady heading error under a constant disturbance ``w2``: at rest ``u2 = -w2``,
    so ``lam3 = 2 R22 w2``; on the linear theta channel ``lam3 = 2 S(0) e3``, hence
    ``err_theta = -R22 w2 / S(0)``, with ``S(0)`` of ``-Sdot = Q33 - S^2 (1/R22 - 1/gamma)``,
    ``S(Tp) = P33`` (:func:`riccati_S0`; ``gamma`` None: plain NMPC)."""
    Dw = None if gamma is None else [[1.0]]
    S0 = riccati_S0([[0.0]], [[1.0]], [Q33], [R22], [P33], Tp, Dw=Dw, gamma=gamma)
    return -R22 * np.asarray(w2, dtype=float) / float(S0[0, 0])


def riccati_S0(A, B, Q, R, P, T, Dw=None, gamma=None) -> np.ndarray:
    """``S(0)`` of the differential Riccati equation on ``[0, T]`` (scipy, rtol = atol = 1e-12).

    Cost ``∫ e'Qe + u'Ru - gamma |w|^2 dt + e(T)' P e(T)`` for ``edot = A e + B u + Dw w``:

        -Sdot = Q + A'S + SA - S B R^-1 B' S + S Dw Dw' S / gamma,      S(T) = P,

    so that the value is ``e0' S(0) e0`` and the optimal initial costate ``lam(0) = 2 S(0) e0``.
    ``Q, R, P`` may be given as matrices or as diagonals (1-D); ``Dw = None`` is plain LQ.
    Integrated in reversed time ``tau = T - t`` with DOP853.
    """
    A = np.atleast_2d(np.asarray(A, float))
    n = A.shape[0]
    B = np.asarray(B, float).reshape(n, -1)

    def as_mat(M):
        return np.diag(np.atleast_1d(M).astype(float)) if np.ndim(M) <= 1 else np.asarray(M, float)

    Q, R, P = as_mat(Q), as_mat(R), as_mat(P)
    G = B @ np.linalg.solve(R, B.T)
    if Dw is not None:
        Dw = np.asarray(Dw, float).reshape(n, -1)
        G = G - Dw @ Dw.T / float(gamma)

    def rhs(_, s_flat):
        S = s_flat.reshape(n, n)
        return (Q + A.T @ S + S @ A - S @ G @ S).ravel()  # dS/dtau = -dS/dt

    sol = solve_ivp(rhs, (0.0, float(T)), P.ravel(), method="DOP853", rtol=1e-12, atol=1e-12)
    assert sol.success, sol.message
    S0 = sol.y[:, -1].reshape(n, n)
    return 0.5 * (S0 + S0.T)


# ---------------------------------------------------------------- jitted jaxugv entry points
_D0 = jnp.zeros(3)


@functools.cache
def newton_fn(horizon_steps: int, lapack: bool = True):
    """``jit((s0, r, lam_guess, cp) -> ShootingSolution)``, Newton path (``lapack``: its linear
    algebra, see :func:`jaxugv.ocp.pmp.solve_shooting`)."""
    return jax.jit(
        lambda s0, r, lam, cp: pmp.solve_shooting(
            s0, r, lam, _D0, cp, horizon_steps=horizon_steps, lapack=lapack, model=THESIS
        )
    )


@functools.cache
def broyden_fn(horizon_steps: int):
    """``jit((s0, r, lam_guess, jac_inv_guess, cp) -> ShootingSolution)``, Broyden path."""
    return jax.jit(
        lambda s0, r, lam, M, cp: pmp.solve_shooting(
            s0, r, lam, _D0, cp, jac_inv_guess=M, horizon_steps=horizon_steps, model=THESIS
        )
    )


@functools.cache
def residual_fn(horizon_steps: int):
    """``jit((lam0, s0, r, cp) -> F(lam0) [3])`` (:func:`jaxugv.ocp.pmp.shooting_residual`)."""
    return jax.jit(
        lambda lam, s0, r, cp: pmp.shooting_residual(
            lam, s0, r, _D0, cp, horizon_steps=horizon_steps, model=THESIS
        )
    )


@functools.cache
def path_fn(horizon_steps: int):
    """``jit((lam0, s0, r, cp) -> (z [H+1, 6], u* [H+1, 2]))``: PMP path and u* along it."""

    def f(lam, s0, r, cp):
        z = pmp.predict(
            lam, s0, r, _D0, cp, horizon_steps=horizon_steps, keep_path=True, model=THESIS
        )
        u = jax.vmap(lambda zi: pmp.optimal_control(zi[:3], zi[3:], _D0, cp, model=THESIS))(z)
        return z, u

    return jax.jit(f)


def pmp_cost(z: np.ndarray, u: np.ndarray, r, cp) -> float:
    """``J`` of a PMP path (nodes ``z [H+1, 6]``, ``u* [H+1, 2]``): Simpson's rule on ``L``."""
    z, u = np.asarray(z), np.asarray(u)
    H = z.shape[0] - 1
    assert H % 2 == 0, "Simpson needs an even number of steps"
    Q, R, P = (np.asarray(a) for a in (cp.Q, cp.R, cp.P))
    e = z[:, :3] - np.asarray(r)
    L = (Q * e * e).sum(1) + (R * u * u).sum(1)
    h = float(cp.tp) / H
    return float(
        h / 3 * (L[0] + L[-1] + 4 * L[1:-1:2].sum() + 2 * L[2:-1:2].sum()) + (P * e[-1] ** 2).sum()
    )


# ---------------------------------------------------------------- direct method
def thesis_sdot(s, u):
    """SPEC §1 written out with plain ``jnp.cos`` (no disturbance): ``(v, u1 cos theta, u2)``."""
    return jnp.stack([s[1], u[0] * jnp.cos(s[2]), u[1]])


def direct_cost(U, s0, r, Q, R, P, tp, n_sub: int = 2, sdot=thesis_sdot):
    """Discretised ``J`` for piecewise-constant controls ``U [M, nu]`` on ``M`` equal intervals.

    Independent of jaxugv: the model ``sdot(s, u)`` (default SPEC §1, :func:`thesis_sdot`), RK4
    with ``n_sub`` substeps per interval on the state augmented by the running cost
    ``cdot = L`` (so the quadrature is the RK4 one, 4th order), plus the terminal cost.
    """
    M = U.shape[0]
    h = tp / (M * n_sub)
    nx = s0.shape[0]

    def f(z, u):
        s = z[:nx]
        e = s - r
        L = jnp.sum(Q * e * e) + jnp.sum(R * u * u)
        return jnp.concatenate([sdot(s, u), L[None]])

    def interval(z, u):
        for _ in range(n_sub):
            k1 = f(z, u)
            k2 = f(z + 0.5 * h * k1, u)
            k3 = f(z + 0.5 * h * k2, u)
            k4 = f(z + h * k3, u)
            z = z + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        return z, None

    zT, _ = jax.lax.scan(interval, jnp.concatenate([s0, jnp.zeros(1)]), U)
    e = zT[:nx] - r
    return zT[nx] + jnp.sum(P * e * e)


_direct_value_and_grad = jax.jit(jax.value_and_grad(direct_cost), static_argnames=("n_sub", "sdot"))


def direct_J(U, s0, r, cp) -> float:
    """Value of :func:`direct_cost` (jitted; one compile per ``M``)."""
    return float(
        _direct_value_and_grad(
            jnp.asarray(U), jnp.asarray(s0), jnp.asarray(r), cp.Q, cp.R, cp.P, cp.tp
        )[0]
    )


def direct_solve(s0, r, cp, M: int, U0=None):
    """Minimise :func:`direct_cost` over ``U [M, 2]``, ``|U| <= u_max``, by scipy L-BFGS-B
    from ``U0`` (default zeros).

    Gradients by ``jax.grad``. ``ftol = 0`` so that only the projected-gradient test
    (``gtol = 1e-9``) stops it, or the line search at the roundoff floor of ``J`` (scipy then
    says ``ABNORMAL``; J ~ 2e5 on the thesis sample). Convergence is therefore judged by
    ``res.proj_grad``, the max-norm of the projected gradient (bound-active components whose
    gradient points out of the box count as zero). Returns ``(U, J, OptimizeResult)``.
    """
    from scipy.optimize import minimize

    s0, r = jnp.asarray(s0), jnp.asarray(r)
    u_max = float(cp.u_max)

    def fun(x):
        v, g = _direct_value_and_grad(jnp.asarray(x).reshape(M, 2), s0, r, cp.Q, cp.R, cp.P, cp.tp)
        return float(v), np.asarray(g, dtype=float).ravel()

    res = minimize(
        fun,
        np.zeros(2 * M) if U0 is None else np.clip(np.asarray(U0, float).ravel(), -u_max, u_max),
        jac=True,
        method="L-BFGS-B",
        bounds=[(-u_max, u_max)] * (2 * M),
        options=dict(maxiter=20000, maxfun=40000, ftol=0.0, gtol=1e-9, maxcor=50),
    )
    x, g = res.x, fun(res.x)[1]
    outward = ((x >= u_max) & (g < 0)) | ((x <= -u_max) & (g > 0))
    res.proj_grad = float(np.abs(np.where(outward, 0.0, g)).max())
    return res.x.reshape(M, 2), float(res.fun), res


def numpy_reference():
    """The independent numpy implementation ``benchmarks/numpy_reference.py`` (as a module)."""
    if str(BENCHMARKS) not in sys.path:
        sys.path.insert(0, str(BENCHMARKS))
    import numpy_reference

    return numpy_reference


# ---------------------------------------------------------------- critical gamma (SPEC §3, §11)
# Written from SPEC §1 and §3 alone (numpy / scipy; nothing from jaxugv.ocp.robust or .dynamics).
# The game J - gamma ∫ |w|^2 dt (gamma, not gamma^2, weighs |w|^2) of a linearised channel
# edot = A e + B u + D w has the value e' S e with, in reversed time tau = Tp - t,
#     dS/dtau = Q + A'S + SA - S (B R^-1 B' - D D' / gamma) S,      S(tau = 0) = P.
#: theta channel (SPEC §1: thetadot = u2 + w2): ``(A, B, D)``.
THETA_CHANNEL = ([[0.0]], [[1.0]], [[1.0]])


def xv_channel(theta_ref: float):
    """``(A, B, D)`` of the x-v channel: SPEC §1 linearised at rest (u1 = 0) about heading
    ``theta_ref``: ``edot = (v, u1 cos(theta_ref) + w1)`` (the ``u1 sin`` term vanishes at rest)."""
    return [[0.0, 1.0], [0.0, 0.0]], [[0.0], [np.cos(theta_ref)]], [[0.0], [1.0]]


def game_riccati_escape_time(A, B, D, Q, R, P, gamma: float, T: float, rtol: float = 1e-10):
    """First ``tau`` in ``(0, T]`` at which the game Riccati equation above escapes, ``inf`` if
    ``S`` stays finite on ``[0, T]``. ``Q, R, P`` diagonals (1-D).

    Escape detector: ``S`` is positive definite until it escapes (the game value is at least the
    ``w = 0`` LQ value, ``P > 0``), so ``W = S^-1`` is finite and smooth through the escape,
    ``dW/dtau = G - A W - W A' - W Q W`` (``G = B R^-1 B' - D D' / gamma``), and ``S`` escapes
    exactly where ``det W`` first reaches zero: a terminal event of scipy's DOP853 (``rtol``),
    located without integrating into the pole.
    """
    A = np.atleast_2d(np.asarray(A, float))
    n = A.shape[0]
    B, D = (np.asarray(m, float).reshape(n, -1) for m in (B, D))
    Q, R, P = (np.diag(np.atleast_1d(np.asarray(m, float))) for m in (Q, R, P))
    G = B @ np.linalg.solve(R, B.T) - D @ D.T / float(gamma)
    W0 = np.linalg.inv(P)

    def rhs(_, w):
        W = w.reshape(n, n)
        return (G - A @ W - W @ A.T - W @ Q @ W).ravel()

    def singular(_, w):
        return np.linalg.det(w.reshape(n, n))

    singular.terminal, singular.direction = True, -1
    atol = 1e-3 * rtol * np.abs(W0).max()
    sol = solve_ivp(rhs, (0, T), W0.ravel(), "DOP853", rtol=rtol, atol=atol, events=singular)
    assert sol.status >= 0, sol.message
    return float(sol.t_events[0][0]) if sol.status == 1 else np.inf


def critical_gamma_reference(A, B, D, Q, R, P, T: float, hi: float, tol: float = 1e-9):
    """Smallest ``gamma`` whose game Riccati equation stays finite on ``[0, T]``, to relative
    ``tol``: a certified bracket, ``escapes(g (1 - tol))`` and ``not escapes(g (1 + tol))``.

    ``hi``: a gamma that never escapes (``B R^-1 B' - D D'/hi >= 0``, plain LQ: for the channels
    here ``R / cos^2(theta_ref)``). The root of the escape time ``tau*(gamma) = T`` is found by
    scipy's ``brentq`` (a bracketing method with bisection steps) on ``min(tau*, 2T) - T``,
    continuous and increasing in gamma, over ``[hi 1e-4, hi]``; the boolean escape detector then
    certifies the bracket, which is what a plain bisection to ``tol`` would return, in about a
    third of the ODE solves.
    """
    from scipy.optimize import brentq

    def excess(g):
        return min(game_riccati_escape_time(A, B, D, Q, R, P, g, 2 * T), 2 * T) - T

    g = brentq(excess, hi * 1e-4, hi, xtol=1e-3 * tol * hi, rtol=1e-3 * tol)
    escape = lambda x: game_riccati_escape_time(A, B, D, Q, R, P, x, T) <= T
    assert escape(g * (1 - tol)) and not escape(g * (1 + tol)), g
    return float(g)


def theta_critical_gamma_closed_form(Q33: float, R22: float, P33: float, T: float) -> float:
    """The theta channel in closed form (SPEC §3): ``dS/dtau = Q33 + kappa S^2`` with
    ``kappa = 1/gamma - 1/R22 > 0`` escapes at ``tau* = (pi/2 - atan(P33 sqrt(kappa/Q33))) /
    sqrt(Q33 kappa)``; the critical gamma solves ``tau* = T`` (brentq to 1e-15); ``R22`` as
    ``T -> inf``."""
    from scipy.optimize import brentq

    def excess(g):
        k = 1.0 / g - 1.0 / R22
        return (np.pi / 2 - np.arctan(P33 * np.sqrt(k / Q33))) / np.sqrt(Q33 * k) - T

    return float(brentq(excess, 1e-6 * R22, R22 * (1 - 1e-12), xtol=1e-15 * R22, rtol=1e-15))


def xv_critical_gammas(Q11, Q22, R11, P11, P22, T: float, headings, tol: float = 1e-9):
    """x-v critical gammas ``[len(headings)]`` at horizon ``T`` from one reference computation.

    ``B = cos(theta_ref) D``: the game sees gamma and the heading only through
    ``G = (cos^2(theta_ref) / R11 - 1/gamma) D D'``, so ``1/gamma_c = cos^2(theta_ref) / R11 +
    kappa(T)`` with ``kappa(T) = 1/gamma_c(0) - 1/R11`` (``-> 0`` as ``T -> inf``: the limit
    ``R11 / cos^2``). Relative error at most ``tol / cos^2(theta_ref)``."""
    g0 = critical_gamma_reference(*xv_channel(0.0), [Q11, Q22], [R11], [P11, P22], T, R11, tol)
    kappa = 1.0 / g0 - 1.0 / R11
    return 1.0 / (np.cos(np.asarray(headings, float)) ** 2 / R11 + kappa)


def spec_formation_headings(master_ref, n_agents: int, radius: float) -> np.ndarray:
    """Reference headings ``[N]`` of the formed formation (SPEC §5): the master's own, then
    ``atan(yr / xr)`` of the followers' pentagon slots ``k = 1..N-1`` around it."""
    x0, th0 = float(master_ref[0]), float(master_ref[2])
    k = np.arange(1, n_agents)
    xr = x0 + radius * np.cos(th0 + 2 * np.pi * k / (n_agents - 1))
    yr = x0 * np.tan(th0) + radius * np.sin(th0 + 2 * np.pi * k / (n_agents - 1))
    return np.concatenate([[th0], np.arctan(yr / xr)])
