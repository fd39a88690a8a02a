"""Pontryagin NMPC: Hamiltonian, costate equation, shooting on the initial costate (SPEC §2).

Over the horizon ``[t_k, t_k + Tp]`` the necessary conditions of thesis 2.2.1/2.2.3 are

    H      = (s - r)' Q (s - r) + u' R u + lam' f(s, u, w, d)
    u*     = clip(-R^-1 B(s)' lam / 2, -u_max, u_max),   B = df/du
    sdot   = f(s, u*, w*, d),     lamdot = -dH/ds (s, u*, w*, lam)
    lam(T) = 2 P (s(T) - r)

``u*`` is exact under saturation because ``R`` is diagonal and ``H`` quadratic in ``u`` (separable
box-constrained minimisation). ``w*`` is the disturbance player of :mod:`jaxugv.ocp.robust` (zero
for
plain NMPC). The costate right-hand side is ``jax.grad`` of ``H`` with ``u, w`` held (envelope
theorem), so any running cost added to ``H`` enters the costate equation automatically.

Shooting: guess ``lam(t_k)``, integrate ``z = (s, lam)`` forward with ``horizon_steps`` RK4
steps of ``Tp / horizon_steps``, and drive the boundary residual ``F = lam(T) - 2P(s(T) - r)``
to zero: Newton with the ``nx x nx`` Jacobian from forward-mode autodiff, optionally preceded by
Broyden steps on an inverse Jacobian carried from the previous sample (see
:func:`solve_shooting`). The loops are ``lax.while_loop`` capped at ``max_iter``; they never
raise: failure is reported in :class:`ShootingSolution.status`.

Precision: float64 throughout (enabled on import of :mod:`jaxugv`); the costate reaches ~3e4 in
the thesis transient, so float32 would floor the residual near 1e-3, far above the 1e-10
tolerance.
"""

from __future__ import annotations

from functools import cache, partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from jaxugv._types import CONVERGED, DIVERGED, NOT_CONVERGED, Array, Rows, Vector
from jaxugv.formation.apf import RepulsiveField, repulsive_potential
from jaxugv.models.dynamics import rk4_step
from jaxugv.models.model import Model
from jaxugv.ocp import lanes, linalg
from jaxugv.ocp.compaction import compacted
from jaxugv.ocp.costs import running_cost, terminal_cost
from jaxugv.ocp.robust import worst_case_disturbance


class ControllerParams(NamedTuple):
    """Dynamic controller parameters of one agent (weights as diagonals)."""

    Q: Array  # [nx] running state weight
    R: Array  # [nu] control weight
    P: Array  # [nx] terminal weight
    u_max: Array  # [] control saturation |u_i| <= u_max
    inv_gamma: Array  # [] 1/gamma of the min-max game; 0 = plain NMPC
    w_bound: Array  # [nw] box on the predicted disturbance; inf = unbounded
    tp: Array  # [] prediction horizon Tp (s)


class ShootingSolution(NamedTuple):
    """Result of one shooting solve at a sample ``t_k``."""

    lam0: Array  # [nx] costate lam(t_k)
    u0: Array  # [nu] optimal control u*(t_k), the one applied
    w0: Array  # [nw] worst-case disturbance w*(t_k) of the game
    residual: Array  # [] max |F(lam0)|
    iterations: Array  # [] Newton steps taken
    status: Array  # [] CONVERGED | NOT_CONVERGED | DIVERGED
    jac_inv: Array  # [nx, nx] inverse shooting Jacobian (estimate) at lam0, seeds the next solve


def components(x: Array) -> Rows:
    """The rows ``(x[0], ..., x[k-1])`` of a vector ``x [k, ...]``: one component of every lane
    each (a scalar per lane under ``vmap``, ``[B]`` lanes last)."""
    return tuple(x[i] for i in range(x.shape[0]))


def _vector(x: Vector) -> Array:
    """A vector from its rows (:func:`components`); an array is returned as it is."""
    return jnp.stack(x) if isinstance(x, tuple) else x


def vector_field(model: Model, s: Vector, u: Vector, w: Vector, d: Array) -> Array:
    """``f(s, u, w, d)`` for vectors given as arrays or as rows (:func:`components`). A model
    that declares ``lanes_last`` reads its arguments by component and takes the rows as they
    are; any other model gets the stacked vectors."""
    if model.lanes_last:
        return model(s, u, w, d)
    return model(_vector(s), _vector(u), _vector(w), d)


def hamiltonian(
    s: Vector,
    u: Vector,
    w: Vector,
    lam: Array,
    r: Array,
    d: Array,
    cp: ControllerParams,
    model: Model,
    field: RepulsiveField | None = None,
) -> Array:
    """``H = L(s, u) [+ U_apf(p(s))] + lam' f(s, u, w, d)``.

    The ``-gamma|w|^2`` term of the game is constant in ``s`` and ``u`` and left out. ``field``
    (optional) adds the APF repulsive potential of the predicted planar position against
    neighbours held at ``t_k`` (the ``cost`` placement of :mod:`jaxugv.formation.apf`). ``s, u,
    w``: arrays, or rows (:func:`components`), as the solver's field passes them.
    """
    L = running_cost(s, u, r, cp.Q, cp.R)
    if field is not None:
        L = L + repulsive_potential(model.position(_vector(s)), field.points, field.mask, field.apf)
    return L + jnp.sum(lam * vector_field(model, s, u, w, d))


def _costate_projections(model: Model, s: Vector, u: Vector, w: Vector, lam: Array, d: Array):
    """``(f_s' lam, f_u' lam, f_w' lam)`` by one reverse pass through ``lam' f`` (elementwise),
    each shaped as its argument (arrays or rows)."""
    lam_f = lambda s, u, w: jnp.sum(lam * vector_field(model, s, u, w, d))
    return jax.grad(lam_f, argnums=(0, 1, 2))(s, u, w)


def saddle_point(
    s: Vector, lam: Array, d: Array, cp: ControllerParams, model: Model
) -> tuple[Vector, Vector]:
    """The pair ``(u*, w*)`` minimising / maximising the joint Hamiltonian at ``(s, lam)``.

    ``u* = clip(-B' lam / (2 R), -u_max, u_max)`` with ``B' lam = d(lam' f)/du``, and ``w*`` as in
    :func:`jaxugv.ocp.robust.worst_case_disturbance`; exact because ``f`` is affine in ``u`` and
    ``w``. Shaped as ``s``: arrays, or rows (:func:`components`; a per-lane scalar is then
    shaped as a row: ``[]``, lanes last ``[1, B] -> [B]``).
    """
    u_max, inv_gamma, R, w_bound = cp.u_max, cp.inv_gamma, cp.R, cp.w_bound
    if isinstance(s, tuple):
        R, w_bound = components(R), components(w_bound)
        u_max, inv_gamma = (jnp.reshape(x, jnp.shape(s[0])) for x in (u_max, inv_gamma))
    u0, w0 = jax.tree.map(jnp.zeros_like, R), jax.tree.map(jnp.zeros_like, w_bound)
    _, b_lam, d_lam = _costate_projections(model, s, u0, w0, lam, d)
    u = jax.tree.map(lambda b, R: jnp.clip(-0.5 * b / R, -u_max, u_max), b_lam, R)
    w = jax.tree.map(lambda g, bound: worst_case_disturbance(g, inv_gamma, bound), d_lam, w_bound)
    return u, w


def optimal_control(s: Array, lam: Array, d: Array, cp: ControllerParams, model: Model) -> Array:
    """``u* = argmin_{|u_i| <= u_max} H`` (see :func:`saddle_point`)."""
    return saddle_point(s, lam, d, cp, model)[0]


def costate_rhs(
    s: Vector,
    u: Vector,
    w: Vector,
    lam: Array,
    r: Array,
    d: Array,
    cp: ControllerParams,
    model: Model,
    field: RepulsiveField | None = None,
) -> Array:
    """Euler-Lagrange equation ``lamdot = -dH/ds`` by autodiff of :func:`hamiltonian` (an
    array; ``s, u, w`` arrays or rows)."""
    return -_vector(jax.grad(hamiltonian, argnums=0)(s, u, w, lam, r, d, cp, model, field))


def augmented_field(
    z: Array,
    r: Array,
    d: Array,
    cp: ControllerParams,
    model: Model,
    field: RepulsiveField | None = None,
    rows: bool = False,
) -> Array:
    """``zdot`` of the TPBVP for ``z = (s, lam) [2 nx]``, with ``(u*, w*)`` at every stage.

    Components on axis 0, so it broadcasts over trailing lanes (:mod:`jaxugv.ocp.lanes`).

    ``rows``: ``s``, ``u*`` and ``w*`` travel as rows (:func:`components`) between the saddle
    point, the costate's reverse pass and ``f``. A component's cotangent is then a row, not a
    vector padded from it, and XLA fuses each RK4 stage into one loop: measured lanes last on
    2560 lanes, a 5-step segment flow 1.2-1.3x faster, its Jacobian pass 1.26x (multiple
    shooting takes it). The same equations; the rounding moves because XLA's CPU code contracts
    ``a b + c`` into fused multiply-adds along its fusions. Single shooting keeps the vector
    form: one rounding step there moves the thesis job's critical-gamma point ``gamma = 7`` (a
    chaotic edge) from diverged to converged, and so the rows of its refinement.
    """
    nx = r.shape[0]
    s, lam = z[:nx], z[nx:]
    if rows:
        s = components(s)
    u, w = saddle_point(s, lam, d, cp, model)
    lamdot = costate_rhs(s, u, w, lam, r, d, cp, model, field)
    return jnp.concatenate([vector_field(model, s, u, w, d), lamdot])


#: :func:`augmented_field` behind a ``jit`` boundary, for the integrators: an RK4 step calls it
#: four times with the same argument types, and JAX traces it once for all four (trace + lower
#: 2.4 -> 1.7 s for a robust 2 x 3-agent closed loop; XLA inlines the calls: the same program).
traced_augmented_field = jax.jit(augmented_field, static_argnames=("model", "rows"))


def predict(
    lam0: Array,
    s0: Array,
    r: Array,
    d: Array,
    cp: ControllerParams,
    *,
    horizon_steps: int,
    model: Model,
    keep_path: bool = False,
    field: RepulsiveField | None = None,
) -> Array:
    """Integrate ``z = (s, lam)`` from ``(s0, lam0)`` over ``Tp`` with ``horizon_steps`` RK4 steps.

    Returns ``z(T) [2 nx]``, or the whole path ``[H + 1, 2 nx]`` when ``keep_path``.

    The step ``dt = Tp / horizon_steps`` is formed inside the loop body: XLA folds its constants
    into the RK4 weights there (``0.5 dt``, ``dt / 6``) the same way whatever the batch layout,
    so the lanes-last residual (:mod:`jaxugv.ocp.lanes`) rounds bit for bit like ``vmap``'s.
    Hoisted out of the loop, ``dt`` is folded in one layout and not in the other.
    """
    z0 = jnp.concatenate([s0, lam0])

    def step(z, _):
        z = rk4_step(traced_augmented_field, z, cp.tp / horizon_steps, r, d, cp, model, field)
        return z, (z if keep_path else None)

    zT, path = lax.scan(step, z0, None, length=horizon_steps)
    return jnp.concatenate([z0[None], path]) if keep_path else zT


def shooting_residual(
    lam0: Array,
    s0: Array,
    r: Array,
    d: Array,
    cp: ControllerParams,
    *,
    horizon_steps: int,
    model: Model,
    field: RepulsiveField | None = None,
) -> Array:
    """Boundary residual ``F(lam0) = lam(T) - dpsi/ds(s(T)) = lam(T) - 2 P (s(T) - r)`` [nx]."""
    nx = s0.shape[0]
    zT = predict(lam0, s0, r, d, cp, horizon_steps=horizon_steps, model=model, field=field)
    return zT[nx:] - jax.grad(terminal_cost)(zT[:nx], r, cp.P)


#: :func:`shooting_residual` behind a ``jit`` boundary: a solve evaluates ``F`` at several places
#: (first guess, Broyden, Newton's Jacobian and step, line search); JAX traces a jitted function
#: once per argument signature and reuses the jaxpr, so the RK4 horizon is traced once per solve
#: instead of once per call site (tracing time; XLA inlines the calls, the program is unchanged).
_traced_residual = jax.jit(shooting_residual, static_argnames=("horizon_steps", "model"))


@cache
def _lanes_last_residual(horizon_steps: int, model: Model):
    """``(lam0, s0, r, d, cp) -> F`` of one lane, evaluated lanes-last under ``vmap``
    (:func:`jaxugv.ocp.lanes.lanes_last`): for a model whose vector field broadcasts over trailing
    lanes (``Model.lanes_last``) and no APF cost term. The same values bit for bit, faster on
    the CPU."""
    return lanes.lanes_last(partial(shooting_residual, horizon_steps=horizon_steps, model=model))


def implicit_root(
    lam_solved: Array,
    s0: Array,
    r: Array,
    d: Array,
    cp: ControllerParams,
    *,
    horizon_steps: int,
    model: Model,
    field: RepulsiveField | None = None,
) -> Array:
    """``lam*`` as a differentiable function of ``(s0, r, d, cp, field)``.

    ``lam_solved`` is the iterative solver's root of ``F(., s0, r, d, cp) = 0``
    (:func:`solve_shooting` on stopped inputs); its value is returned unchanged, its derivatives
    are those of the implicit function theorem, ``dlam*/dtheta = -(dF/dlam)^-1 dF/dtheta``
    (``jax.lax.custom_root``, 3x3 Jacobian by forward mode): the iterations are never
    differentiated.
    """

    def residual(lam):
        return _traced_residual(
            lam, s0, r, d, cp, horizon_steps=horizon_steps, model=model, field=field
        )

    def tangent_solve(g, y):
        return linalg.solve_linear(jax.jacfwd(g)(y), y)  # safe in sharded CPU programs

    return lax.custom_root(residual, lax.stop_gradient(lam_solved), lambda f, x0: x0, tangent_solve)


def tolerance(tol: float, rtol: float, costate: Array) -> Array | float:
    """The stopping threshold on ``max |F|``: ``tol + rtol max |lam|`` (``rtol = 0``: ``tol``).

    ``F`` is in costate units, so an absolute ``tol`` asks for ever more relative digits as the
    costate grows (thesis transient: ``|lam| ~ 3e4``, so ``tol = 1e-10`` is ``3e-15`` relative,
    at the rounding floor, and costs Broyden steps). With ``rtol`` the costate error is bounded
    by ``|J^-1| (tol + rtol |lam|)`` and the control's by ``|B| / (2 R)`` times that."""
    return tol + rtol * jnp.max(jnp.abs(costate)) if rtol else tol


def reachable_tolerance(P, error) -> float:
    """The smallest ``tol`` float64 can meet for a start at state error ``error``: one rounding
    unit of the terminal costate ``2 P (s(T) - r)`` the residual compares with,
    ``eps max|2 P error|`` (a lower bound: the running cost only adds to ``|lam|``)."""
    scale = 2.0 * np.max(np.abs(np.asarray(P, np.float64) * np.asarray(error, np.float64)))
    return float(np.finfo(np.float64).eps * scale)


def solve_status(healthy: Array, met: Array) -> Array:
    """A solve's status: ``DIVERGED`` unless ``healthy`` (finite, costate within ``lam_max``),
    else ``CONVERGED`` where the stopping threshold is ``met``, else ``NOT_CONVERGED``."""
    return jnp.where(~healthy, DIVERGED, jnp.where(met, CONVERGED, NOT_CONVERGED)).astype(jnp.int32)


class _SolverState(NamedTuple):
    lam: Array  # [nx] current iterate
    F: Array  # [nx] residual at lam
    M: Array  # [nx, nx] inverse-Jacobian (estimate)
    iterations: Array  # [] steps taken
    broyden_ok: Array  # [] False once a Broyden step was rejected (hand over to Newton)


def residual_norm(F: Array) -> Array:
    """``|F|_2``, the norm the safeguards compare (also multiple shooting's)."""
    return jnp.sqrt(jnp.sum(F * F))


def decreased(F: Array, F0: Array) -> Array:
    """Whether the trial residual ``F`` is finite and ``|F|_2 < |F0|_2`` (the safeguards' test)."""
    return jnp.all(jnp.isfinite(F)) & (residual_norm(F) < residual_norm(F0))


def _healthy(state: _SolverState, lam_max: float) -> Array:
    """Finite residual and ``max |lam| <= lam_max`` (else the solve is ``DIVERGED``)."""
    return jnp.all(jnp.isfinite(state.F)) & (jnp.max(jnp.abs(state.lam)) <= lam_max)


def _keep_going(active, limit: int, tol: float, rtol: float, lam_max: float, broyden=False):
    """The ``while_loop`` condition: ``active``, under ``limit`` steps, ``max |F|`` above
    :func:`tolerance`, healthy (and, for Broyden, no step rejected yet)."""

    def cond(state: _SolverState) -> Array:
        unconverged = jnp.max(jnp.abs(state.F)) > tolerance(tol, rtol, state.lam)
        go = active & (state.iterations < limit) & unconverged & _healthy(state, lam_max)
        return go & state.broyden_ok if broyden else go

    return cond


def _newton_direction(J: Array, F: Array, lapack: bool) -> tuple[Array, Array]:
    """``(dl, J^-1)`` with ``dl = -J^-1 F``: LAPACK, or one pivoted elimination on ``[F | I]``."""
    if lapack:
        return -jnp.linalg.solve(J, F), jnp.linalg.inv(J)
    eye = jnp.eye(F.shape[0], dtype=F.dtype)
    X = linalg.eliminate(J, jnp.concatenate([F[:, None], eye], axis=1))
    return -X[:, 0], X[:, 1:]


def _backtrack(evaluate, lam0: Array, dl: Array, F0: Array, halvings: int):
    """``(lam, F)`` at ``lam0 + t dl``, ``t = 1, 1/2, ..., 1/2^halvings``: the first ``t`` with
    :func:`decreased` residual, else the last trial (``halvings = 0``: the full step)."""
    lam = lam0 + dl
    F = evaluate(lam)
    if not halvings:
        return lam, F

    def halve(c):
        t, _, _, k = c
        lam = lam0 + 0.5 * t * dl
        return 0.5 * t, lam, evaluate(lam), k + 1

    def no_decrease(c):
        return (c[3] < halvings) & ~decreased(c[2], F0)

    _, lam, F, _ = lax.while_loop(no_decrease, halve, (jnp.ones((), F0.dtype), lam, F, 0))
    return lam, F


def _newton_step(state: _SolverState, *, residual, evaluate, line_search: int, lapack: bool):
    """``lam <- lam - J^-1 F`` with ``J = dF/dlam`` by forward mode (backtracked if asked)."""
    J, F = jax.jacfwd(lambda l: (residual(l),) * 2, has_aux=True)(state.lam)
    dl, J_inv = _newton_direction(J, F, lapack)
    lam, F_new = _backtrack(evaluate, state.lam, dl, F, line_search)
    return _SolverState(lam, F_new, J_inv, state.iterations + 1, state.broyden_ok)


def _newton_phase(state, s0, r, d, cp, field, active, *, stopping, layout, line_search, lapack):
    """Newton steps from ``state`` until :func:`_keep_going` stops them (``stopping`` its
    ``(limit, tol, rtol, lam_max)``); the state as it is where it stops at once.
    :func:`solve_shooting` wraps it in :func:`~jaxugv.ocp.compaction.compacted`: under ``vmap``
    only the lanes that need Newton steps take them (most leave Broyden converged)."""
    residual, evaluate = _residuals(s0, r, d, cp, field=field, **layout)
    body = partial(
        _newton_step, residual=residual, evaluate=evaluate, line_search=line_search, lapack=lapack
    )
    return lax.while_loop(_keep_going(active, *stopping), body, state)


def _broyden_update(M: Array, dl: Array, m_df: Array) -> Array:
    """Good Broyden by Sherman-Morrison: ``M + (dl - M dF) dl' M / (dl' M dF)`` (held where the
    denominator vanishes); ``m_df = M dF``."""
    denom = dl @ m_df
    safe = jnp.abs(denom) > 1e-300
    return M + jnp.where(safe, jnp.outer(dl - m_df, dl @ M) / jnp.where(safe, denom, 1.0), 0.0)


def _broyden_step(state: _SolverState, *, evaluate, line_search: int) -> _SolverState:
    """``lam <- lam - M F`` and :func:`_broyden_update` of ``M``; safeguarded (``line_search``): a
    step that does not reduce ``|F|_2`` is rejected and hands over to Newton.

    A fresh state (``iterations = -1``, :func:`_fresh`) takes no step: its call evaluates
    ``F`` at the guess, so a solve's first residual comes from the loop's own call site. XLA
    compiles every call site of the horizon's RK4 scan apart (measured: one site fewer, the
    cold ``run.py scenario=robust`` program's XLA compile 2.20-2.57 -> 1.92-2.24 s in two sets
    of 3 rounds; the same values bit for bit)."""
    fresh = _is_fresh(state)
    dl = -state.M @ state.F
    lam = jnp.where(fresh, state.lam, state.lam + dl)
    F = evaluate(lam)
    M = jnp.where(fresh, state.M, _broyden_update(state.M, dl, state.M @ (F - state.F)))
    ok = fresh | decreased(F, state.F) if line_search else jnp.array(True)
    keep = lambda new, old: jnp.where(ok, new, old)
    return _SolverState(
        keep(lam, state.lam), keep(F, state.F), keep(M, state.M), state.iterations + 1, ok
    )


def _fresh(lam: Array, M: Array) -> _SolverState:
    """A solve's start at the guess ``lam`` before its residual is known (``F`` zero,
    ``iterations = -1``): the first :func:`_broyden_step` evaluates ``F``."""
    return _SolverState(lam, jnp.zeros_like(lam), M, jnp.int32(-1), jnp.array(True))


def _is_fresh(state: _SolverState) -> Array:
    """Whether ``state`` is :func:`_fresh` (its residual not evaluated yet)."""
    return state.iterations < 0


def _broyden_phase(state, s0, r, d, cp, field, active, limit, *, stopping, layout, line_search):
    """:func:`_broyden_step` s from ``state`` while :func:`_keep_going` (Broyden's, up to
    ``limit`` steps in all; ``stopping`` the ``(limit, tol, rtol, lam_max)`` of the solve), the
    first call of a :func:`_fresh` state on every lane."""
    _, evaluate = _residuals(s0, r, d, cp, field=field, **layout)
    body = partial(_broyden_step, evaluate=evaluate, line_search=line_search)
    going = _keep_going(active, limit, *stopping[1:], broyden=True)
    return lax.while_loop(lambda state: _is_fresh(state) | going(state), body, state)


def _residuals(s0, r, d, cp, *, horizon_steps, model, field, lanes_last):
    """``(residual, evaluate)``: ``F(lam)`` as the Jacobian differentiates it, and as the plain
    evaluations take it (lanes last where the model and the absent APF cost term allow)."""

    def residual(lam):
        return _traced_residual(
            lam, s0, r, d, cp, horizon_steps=horizon_steps, model=model, field=field
        )

    if lanes_last and field is None and model.lanes_last:
        lanes_residual = _lanes_last_residual(horizon_steps, model)
        return residual, lambda lam: lanes_residual(lam, s0, r, d, cp)
    return residual, residual


def _solution(state: _SolverState, s0, d, cp, *, tol, rtol, lam_max, model) -> ShootingSolution:
    """The :class:`ShootingSolution` of the last iterate, classified by :func:`solve_status`."""
    res = jnp.max(jnp.abs(state.F))
    status = solve_status(_healthy(state, lam_max), res <= tolerance(tol, rtol, state.lam))
    u0, w0 = saddle_point(s0, state.lam, d, cp, model)
    return ShootingSolution(state.lam, u0, w0, res, state.iterations, status, state.M)


def solve_shooting(
    s0: Array,
    r: Array,
    lam_guess: Array,
    d: Array,
    cp: ControllerParams,
    *,
    jac_inv_guess: Array | None = None,
    horizon_steps: int = 20,
    max_iter: int = 20,
    tol: float = 1e-10,
    rtol: float = 0.0,
    lam_max: float = 1e8,
    model: Model,
    field: RepulsiveField | None = None,
    active: Array | bool = True,
    seed: Array | bool = False,
    line_search: int = 0,
    lanes_last: bool = True,
    lapack: bool = True,
) -> ShootingSolution:
    """Solve the TPBVP at one sample on ``lam(t_k)``, warm-started at ``lam_guess``.

    Stopping rule: ``max |F| <= tol`` (absolute, on the true residual; plus ``rtol max |lam|``
    when ``rtol > 0``, :func:`tolerance`) or ``max_iter`` steps.

    - **Newton** (``jac_inv_guess is None``): ``lam <- lam - J^-1 F`` with ``J = dF/dlam`` from
      forward-mode autodiff at every iterate (quadratic convergence; the reference method).
    - **Broyden, then Newton** (``jac_inv_guess`` given, e.g. the previous sample's): at most
      ``max_iter // 2`` "good" Broyden steps update the inverse Jacobian by Sherman-Morrison,
      ``M <- M + (dl - M dF) dl' M / (dl' M dF)``, one residual and no derivative each. The
      receding horizon moves the solution little between samples, so the carried ``M`` is
      accurate and convergence superlinear. A lane Broyden leaves unconverged continues with
      exact Newton steps up to ``max_iter`` in all, so the status is Newton's verdict. Under
      ``vmap`` only those lanes take them, gathered into a few slots
      (:mod:`jaxugv.ocp.compaction`; the values are the plain ``vmap``'s).
    - **Safeguards** (``line_search > 0``; off by default, the thesis/SPEC behaviour): a Broyden
      step that does not reduce ``|F|_2`` is rejected (iterate and ``M`` kept) and hands over to
      Newton, and a Newton step that does not reduce it is halved up to ``line_search`` times
      (backtracking; the last trial is taken regardless; trials are not counted in
      ``iterations``). Under saturation ``F`` is only piecewise smooth (``u*`` is clipped) and a
      full step across a kink can throw the costate far off: tuned, often-saturated formations
      that the plain iteration flags ``DIVERGED`` are solved with ``line_search = 4``. It also
      moves the closed-loop stability edge of the game: from the thesis' initial states gamma =
      7 then survives, where SPEC §3's reference (and the default) diverge.

    Status: ``CONVERGED`` when the tolerance is met; ``DIVERGED`` when a value is non-finite or
    ``|lam| > lam_max`` (a costate escaping, e.g. a min-max game below its critical gamma); else
    ``NOT_CONVERGED`` (the last iterate is still returned, as a real-time NMPC would apply it).
    The returned ``jac_inv`` seeds the next sample's Broyden solve. ``active = False`` takes no
    step at all (a frozen lane of a batch must not keep the vmapped loop iterating).

    ``seed`` (Broyden only; the first sample's cold start): ``jac_inv_guess`` is replaced by the
    inverse Jacobian of a Newton solve from ``lam_guess``, and the Broyden solve then starts
    from ``lam_guess`` with it. Both solves run through one traced body (a loop over the two
    phases), so a closed loop compiles the solver once, not once more for its first sample.

    ``lanes_last`` (batched by ``vmap``): the residual evaluations outside the Jacobian run on
    ``[nx, B]`` arrays (:func:`_lanes_last_residual`) when the model declares ``lanes_last``
    and no APF cost term is given; faster on the CPU, the same values bit for bit
    (``tests/test_lanes.py``; see :func:`predict` for the one thing that takes).

    ``lapack = False``: Newton's ``J^-1 F`` and ``J^-1`` come from one pivoted elimination in
    XLA operations (:func:`jaxugv.ocp.linalg.eliminate` on ``[J | F, I]``) instead of LAPACK, for
    programs whose agents are split over several CPU devices, where jaxlib's batched LU can
    deadlock on the shared thread pool (see :mod:`jaxugv.ocp.linalg`). Equal to rounding.
    """
    layout = dict(horizon_steps=horizon_steps, model=model, lanes_last=lanes_last)
    eye = jnp.eye(lam_guess.shape[-1], dtype=lam_guess.dtype)
    stopping = (max_iter, tol, rtol, lam_max)
    options = dict(stopping=stopping, layout=layout, line_search=line_search)
    needs = lambda state, *inputs: _keep_going(inputs[-1], *stopping)(state)  # inputs[-1]: active
    newton = compacted(partial(_newton_phase, lapack=lapack, **options), needs)
    inputs = (s0, r, d, cp, field, jnp.asarray(active))
    if jac_inv_guess is None:
        _, evaluate = _residuals(s0, r, d, cp, field=field, **layout)
        start = _SolverState(lam_guess, evaluate(lam_guess), eye, jnp.int32(0), jnp.array(True))
        state = newton(start, *inputs)
    else:
        broyden = partial(_broyden_phase, **options)

        def solve(M, broyden_steps):
            """Broyden from the guess (its residual first), then Newton where it stopped short."""
            return newton(broyden(_fresh(lam_guess, M), *inputs, broyden_steps), *inputs)

        def phase(i, state):
            """Phase 0 of a seeded solve: Newton alone from the identity; then Broyden from the
            inverse Jacobian it ends with (``state.M``)."""
            seeding = seed & (i == 0)
            return solve(jnp.where(seeding, eye, state.M), jnp.where(seeding, 0, max_iter // 2))

        if seed is False:
            state = solve(jac_inv_guess, max_iter // 2)
        else:
            phases = jnp.where(seed, 2, 1)
            state = lax.fori_loop(0, phases, phase, _fresh(lam_guess, jac_inv_guess))
    return _solution(state, s0, d, cp, tol=tol, rtol=rtol, lam_max=lam_max, model=model)
