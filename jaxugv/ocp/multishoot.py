"""Multiple shooting for the PMP two-point boundary value problem (SPEC §11).

The TPBVP is the one of :mod:`jaxugv.ocp.pmp`: ``zdot = Z(z)`` for ``z = (s, lam) [2 nx]``
(:func:`jaxugv.ocp.pmp.augmented_field`, with ``(u*, w*)`` at every stage), ``s(0) = s0`` and
``lam(T) = 2 P (s(T) - r)``. The horizon ``[0, Tp]`` is split into ``M`` equal segments of
``horizon_steps // M`` RK4 steps of ``Tp / horizon_steps`` (the same steps as single shooting);
``Phi_j`` is the RK4 flow over segment ``j``.

Unknowns, one vector ``X = (lam0, z_1, ..., z_{M-1})`` of length ``nx + (M - 1) 2 nx``: the
initial costate and the interior nodes ``z_j = (s_j, lam_j)``. Residuals ``G(X)``, same length:

    G_j = z_j - Phi_j(z_{j-1}),  j = 1..M-1,  z_0 = (s0, lam0)     (continuity, 2 nx each)
    G_M = lam_M - 2 P (s_M - r),  z_M = Phi_M(z_{M-1})              (terminal, nx)

``M = 1`` is exactly :func:`jaxugv.ocp.pmp.shooting_residual`. Newton on ``G``: all segments'
end points and state-transition Jacobians ``J_j = dPhi_j/dz`` come from one forward-mode pass
vmapped over segments (:func:`segment_flows`), so a Newton step costs about one horizon
integration with its ``2 nx`` tangents, plus one plain integration per trial step. ``dG/dX`` is
block-bidiagonal (identity on ``z_j``, ``-J_j`` on ``z_{j-1}``, only the ``lam`` columns of the
first block since ``s0`` is fixed; the terminal row is ``dG_M/dz_M J_M``); it is never formed:
a backward Riccati sweep over the segments solves it in ``O(M nx^3)`` with ``nx x nx`` solves
(:func:`_riccati_sweep`), where a dense elimination costs ``O((M 2 nx)^3)``, LAPACK-free. The
short segments are what helps at long horizons: each
``J_j`` is well conditioned where the single-shooting Jacobian (their product) is not. Measured
on the thesis first sample at Tp = 1 (200 steps, :func:`continuation_solve`, 10 stages): M = 20
converges (4 Newton steps per stage), M = 10 stalls from Tp = 0.8 on: with ``u1`` saturated,
``lam2 u1 cos(theta)`` makes theta a stiff mode (rate ``sqrt(|lam2 u1| / (2 R22))``, up to
~250/s) and 0.08 s segments are too long.

Safeguard: backtracking on ``|G|_2`` (the step is halved up to ``line_search`` times, the last
trial taken regardless). The loop is a ``lax.while_loop``; it never raises on numerics, status
as :class:`jaxugv.ocp.pmp.ShootingSolution`. Warm start across samples: :func:`shift_nodes`, and
the segment Jacobians carried for a simplified Newton (``jacobians`` of
:func:`solve_multiple_shooting`); cold start at long horizons: :func:`continuation_solve`
(continuation in ``Tp``).
"""

from __future__ import annotations

from functools import cache, partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from jaxugv._types import Array
from jaxugv.formation.apf import RepulsiveField
from jaxugv.models.dynamics import rk4_step
from jaxugv.models.model import Model
from jaxugv.ocp import lanes, linalg
from jaxugv.ocp.compaction import by_batch_size, compacted
from jaxugv.ocp.costs import terminal_cost
from jaxugv.ocp.options import segments_of
from jaxugv.ocp.pmp import (
    ControllerParams,
    decreased,
    predict,
    residual_norm,
    saddle_point,
    solve_status,
    tolerance,
    traced_augmented_field,
)


class MultipleShootingSolution(NamedTuple):
    """Result of one multiple-shooting solve: the fields of ``ShootingSolution`` plus nodes."""

    lam0: Array  # [nx] costate lam(t_k)
    u0: Array  # [nu] optimal control u*(t_k)
    w0: Array  # [nw] worst-case disturbance w*(t_k)
    residual: Array  # [] max |G(X)| (continuity and terminal)
    iterations: Array  # [] Newton steps taken (summed over stages in continuation_solve)
    status: Array  # [] CONVERGED | NOT_CONVERGED | DIVERGED
    jac_inv: Array  # [nx, nx] inverse of the lam0 Schur complement of dG/dX (see solve_...)
    nodes: Array  # [M - 1, 2 nx] interior nodes z_j = (s_j, lam_j)
    jacobians: Array  # [M, 2 nx, 2 nx] segment Jacobians of the last step (carry them on)


#: The TPBVP field of the segment flows: vectors as rows (see ``augmented_field``'s ``rows``)
_row_field = partial(traced_augmented_field, rows=True)


def _segment_steps(horizon_steps: int, segments: int) -> int:
    return horizon_steps // segments_of(horizon_steps, segments)


def segment_flows(
    Z0: Array,
    r: Array,
    d: Array,
    cp: ControllerParams,
    *,
    horizon_steps: int,
    model: Model,
    field: RepulsiveField | None = None,
    lanes_last: bool = True,
) -> tuple[Array, Array]:
    """End points ``Z_end [M, 2nx]`` and Jacobians ``J [M, 2nx, 2nx]`` of all segment flows.

    ``Z0 [M, 2nx]`` are the segment starts; each segment is ``horizon_steps // M`` RK4 steps of
    ``cp.tp / horizon_steps``. ``2 nx`` forward-mode tangents carried with the primal
    (:func:`_flow_and_jacobian`), vmapped over segments, lanes last where allowed
    (:func:`_segment_functions`)."""
    segments, n2 = Z0.shape
    _, flow_and_jacobian = _segment_functions(segments, horizon_steps, model, field, lanes_last)
    out = jax.vmap(flow_and_jacobian, in_axes=(0, None, None, None))(Z0, r, d, cp)
    return out[:, :n2], out[:, n2:].reshape(segments, n2, n2)


def _flow(z, r, d, cp, field=None, *, steps: int, horizon_steps: int, model: Model) -> Array:
    """``Phi(z)``: one segment, ``steps`` RK4 steps of ``cp.tp / horizon_steps`` of the TPBVP.
    The step is formed inside the loop body, as :func:`jaxugv.ocp.pmp.predict` does, so both
    batch layouts round alike. Components on axis 0: broadcasts over trailing lanes. The field
    passes its vectors as rows (``augmented_field(rows=True)``: one XLA loop per RK4 stage)."""

    def step(z, _):
        dt = cp.tp / horizon_steps
        return rk4_step(_row_field, z, dt, r, d, cp, model, field), None

    return lax.scan(step, z, None, length=steps)[0]


def _flow_and_jacobian(z, r, d, cp, field=None, **flow_kw) -> Array:
    """``[2nx + (2nx)^2]``: ``Phi(z)`` and ``dPhi/dz`` (row-major) of :func:`_flow`, one
    ``jax.jvp`` per basis tangent, vmapped (what ``jax.jacfwd`` does, written out so that
    ``z`` may carry trailing lanes: each lane's tangents are its own basis)."""
    n = z.shape[0]
    lanes = z.shape[1:]
    flow = lambda z: _flow(z, r, d, cp, field, **flow_kw)
    basis = jnp.eye(n, dtype=z.dtype).reshape(n, n, *(1,) * len(lanes))
    tangent = lambda e: jax.jvp(flow, (z,), (jnp.broadcast_to(e, z.shape),))
    end, columns = jax.vmap(tangent, out_axes=(None, 0))(basis)  # columns[i] = dPhi/dz e_i
    return jnp.concatenate([end, jnp.swapaxes(columns, 0, 1).reshape(n * n, *lanes)])


@cache
def _lanes_last_flows(steps: int, horizon_steps: int, model: Model):
    """:func:`_flow` and :func:`_flow_and_jacobian` of one segment (per lane ``(z, r, d, cp)``)
    evaluated lanes-last under ``vmap`` (:func:`jaxugv.ocp.lanes.lanes_last`): the segments and
    every outer batch level become one trailing axis of ``M B`` lanes."""
    kw = dict(steps=steps, horizon_steps=horizon_steps, model=model)
    flow, flow_and_jacobian = partial(_flow, **kw), partial(_flow_and_jacobian, **kw)
    return lanes.lanes_last(flow), lanes.lanes_last(flow_and_jacobian)


def _segment_functions(segments, horizon_steps, model, field, lanes_last) -> tuple:
    """``(flow, flow_and_jacobian)`` of one segment, ``(z, r, d, cp) -> ...``: lanes last
    (:func:`_lanes_last_flows`) where ``lanes_last``, the model declares it and no APF cost term
    is given, as single shooting's residual (measured at Tp = 1, M = 40, B = 64, one core: the
    residual 1.4x and the Jacobian pass 1.2x faster); else ``vmap``'s layout."""
    steps = _segment_steps(horizon_steps, segments)
    if lanes_last and field is None and model.lanes_last:
        return _lanes_last_flows(steps, horizon_steps, model)
    kw = dict(field=field, steps=steps, horizon_steps=horizon_steps, model=model)
    return partial(_flow, **kw), partial(_flow_and_jacobian, **kw)


def _terminal(zM: Array, r: Array, cp: ControllerParams) -> Array:
    nx = r.shape[-1]
    return zM[nx:] - jax.grad(terminal_cost)(zM[:nx], r, cp.P)


def _unpack(X: Array, s0: Array, segments: int) -> Array:
    """``X -> Z0 [M, 2nx]`` (segment starts, ``z_0 = (s0, lam0)``)."""
    nx = s0.shape[-1]
    nodes = X[nx:].reshape(segments - 1, 2 * nx)
    return jnp.concatenate([jnp.concatenate([s0, X[:nx]])[None], nodes])


def _residual(Z0: Array, Z_end: Array, r: Array, cp: ControllerParams) -> Array:
    continuity = Z0[1:] - Z_end[:-1]
    return jnp.concatenate([continuity.ravel(), _terminal(Z_end[-1], r, cp)])


def _full_residual(
    X, *, s0, r, d, cp, segments, horizon_steps, model, field, lanes_last=True
) -> Array:
    """``G(X)`` [n] of the module docstring: every segment integrated (vmapped, lanes last
    where :func:`_segment_functions` allows), no tangents."""
    Z0 = _unpack(X, s0, segments)
    flow, _ = _segment_functions(segments, horizon_steps, model, field, lanes_last)
    return _residual(Z0, jax.vmap(flow, in_axes=(0, None, None, None))(Z0, r, d, cp), r, cp)


#: :func:`_full_residual` behind a ``jit`` boundary, traced once per signature and reused by
#: every call site of a solve (see ``jaxugv.ocp.pmp._traced_residual``).
_traced_full_residual = jax.jit(
    _full_residual, static_argnames=("segments", "horizon_steps", "model", "lanes_last")
)


def _blocks(J: Array) -> tuple[Array, Array, Array, Array]:
    """``J [M, 2nx, 2nx, ...] -> (J_ss, J_sl, J_ls, J_ll)``, the state / costate blocks of every
    segment (trailing axes: lanes)."""
    nx = J.shape[1] // 2
    return J[:, :nx, :nx], J[:, :nx, nx:], J[:, nx:, :nx], J[:, nx:, nx:]


def _riccati_sweep(J: Array, G: Array, C: Array) -> tuple[Array, Array]:
    """The Newton step ``dX = -(dG/dX)^-1 G`` by a backward Riccati sweep over the segments,
    ``O(M nx^3)`` with ``nx x nx`` solves only (pivoted elimination in XLA operations,
    :func:`jaxugv.ocp.linalg.eliminate`: no LAPACK call, safe on split programs), and
    ``jac_inv``, the ``lam0``-rows / terminal-columns block of ``(dG/dX)^-1``.

    The linearised TPBVP is ``dz_j = J_j dz_{j-1} - G_j`` (``dz_0 = (0, dlam0)``) with the
    terminal row ``C dz_M = -G_M``, ``C = [C_s, I]``. Backward, the costate is an affine
    feedback of the state at every node, ``dlam_j = K_j ds_j + k_j``: at the end of the last
    segment ``K = -C_s``, ``k = -G_M``; a node's relation holds at the end of the segment
    before it as ``(K, k + G_l - K G_s)`` (its continuity gap ``G_j = (G_s, G_l)``), and
    through segment ``j`` (blocks ``J_ss, J_sl, J_ls, J_ll``)

        A_j = J_ll - K J_sl,   K_{j-1} = A_j^-1 (K J_ss - J_ls),   k_{j-1} = A_j^-1 k.

    Forward, ``dlam0 = k_0`` (``ds_0 = 0``), then ``ds_j = J_ss ds_{j-1} + J_sl dlam_{j-1} - G_s``
    and ``dlam_j = K_j ds_j + k_j``: the states run through the stable closed-loop map, never
    the product of the ``J_j`` (the ill-conditioned single-shooting sensitivity). ``jac_inv =
    A_1^-1 ... A_M^-1``: for ``M = 1``, single shooting's ``(dF/dlam0)^-1``. Equal to the
    dense elimination of ``dG/dX`` to rounding (``tests/test_multishoot.py``).

    Under ``vmap`` the sweep runs lanes last (:func:`_lanes_last_sweep`): measured at M = 40,
    B = 64 on one core, 2.4x faster than on ``vmap``'s ``[B, M, 2nx, 2nx]`` blocks.
    """
    M, n2, _ = J.shape
    nx = n2 // 2
    dX, jac_inv = _lanes_last_sweep(M, nx)(J.ravel(), G, C.ravel())
    return dX, jac_inv.reshape(nx, nx)


@cache
def _lanes_last_sweep(segments: int, nx: int):
    """:func:`_sweep` of one lane (flattened ``J``, ``G``, flattened ``C``) evaluated lanes
    last under ``vmap`` (:func:`jaxugv.ocp.lanes.lanes_last`)."""
    return lanes.lanes_last(partial(_sweep, segments=segments, nx=nx))


def _sweep(J_flat: Array, G: Array, C_flat: Array, *, segments: int, nx: int):
    """:func:`_riccati_sweep` on arrays whose trailing axes are lanes (components first)."""
    M, n2, lane = segments, 2 * nx, G.shape[1:]
    J = J_flat.reshape(M, n2, n2, *lane)
    C = C_flat.reshape(nx, n2, *lane)
    mm = linalg.matmul
    G_nodes = G[: (M - 1) * n2].reshape(M - 1, n2, *lane)
    gaps = jnp.concatenate([G_nodes, jnp.zeros((1, n2, *lane), G.dtype)])  # segment j's end gap

    def back(carry, segment):
        K, k, T = carry
        (jss, jsl, jls, jll), gap = segment
        k = k + gap[nx:] - mm(K, gap[:nx])
        rhs = jnp.concatenate([mm(K, jss) - jls, k[:, None], T], axis=1)
        X = linalg.eliminate(jll - mm(K, jsl), rhs)
        K, k, T = X[:, :nx], X[:, nx], X[:, nx + 1 :]
        return (K, k, T), (K, k)

    eye = jnp.eye(nx, dtype=G.dtype).reshape(nx, nx, *(1,) * len(lane))
    start = (-C[:, :nx], -G[(M - 1) * n2 :], jnp.broadcast_to(eye, (nx, nx, *lane)))
    (_, k0, jac_inv), (K, k) = lax.scan(back, start, (_blocks(J), gaps), reverse=True)

    def forward(carry, segment):
        ds, dlam = carry
        (jss, jsl, _, _), gap, K, k = segment
        ds = mm(jss, ds) + mm(jsl, dlam) - gap[:nx]
        dlam = mm(K, ds) + k
        return (ds, dlam), jnp.concatenate([ds, dlam])

    blocks = jax.tree.map(lambda a: a[:-1], _blocks(J))
    along = (blocks, G_nodes, K[1:], k[1:])  # segments 1..M-1
    _, nodes = lax.scan(forward, (jnp.zeros((nx, *lane), G.dtype), k0), along)
    return jnp.concatenate([k0, nodes.reshape(-1, *lane)]), jac_inv.reshape(nx * nx, *lane)


def initial_nodes(
    s0: Array,
    lam0: Array,
    r: Array,
    d: Array,
    cp: ControllerParams,
    *,
    segments: int,
    horizon_steps: int,
    model: Model,
    field: RepulsiveField | None = None,
) -> Array:
    """Nodes ``[M-1, 2nx]`` of the single-shooting path from ``(s0, lam0)`` at the segment starts
    (continuity residuals then vanish: the guess is single shooting's)."""
    steps = _segment_steps(horizon_steps, segments)
    path = predict(
        lam0, s0, r, d, cp, horizon_steps=horizon_steps, model=model, keep_path=True, field=field
    )
    return path[steps:horizon_steps:steps]


#: Simplified Newton (:func:`solve_multiple_shooting` with ``jacobians``): a step that leaves
#: more than this fraction of ``|G|_2`` (or fails to reduce it) refreshes segment Jacobians
#: at the next iterate. Measured on the Tp = 1 transient (M = 40, B = 64 single UGVs, 400
#: samples, one pinned core, every block refreshed; exact Newton 283 us per UGV-step, 2.60 steps
#: a sample): 0.01 gives 193 us (3.90 steps, 0.98 refreshes a sample), 0.05 199 us (4.57, 0.83),
#: 0.15 245 us (5.77, 0.69): a refresh costs about 8 plain integrations of the horizon, a step
#: about 2.
CONTRACTION = 0.01
#: The segments a refresh re-forms after a step that reduced ``|G|_2`` by too little: those whose
#: end defect after it (:func:`segment_defects`) exceeds this fraction of the largest. To first
#: order that defect is ``(J_j - dPhi_j/dz) dz_{j-1}``, the error of segment ``j``'s carried
#: Jacobian along the step, so the other blocks still serve. Measured on the Tp = 1 transient
#: above: 22 of a lane's 40 blocks re-formed a sample (1.04 lanes' worth refreshing all; the
#: defects sit mostly in a sample's first segments), in 4.38 steps a sample instead of 3.98.
BLAME = 0.01
#: A refresh round gathers up to this fraction of a batch's blocks (segments x lanes; a lane's
#: refresh round gathered 1/8 of the lanes: :data:`jaxugv.ocp.compaction.SLOT_FRACTION`). A
#: block is a small item, its pass cheap to start (measured at 80-640 blocks: 25 us + 1.2 us a
#: block), and most refreshes need a few hundred of the 2560 blocks of the transient above: in
#: one process, alternately, 1/16 ran 0.957x and 1/32 0.963x the time of 1/8 (median of 5).
BLOCK_SLOT_FRACTION = 16


class _State(NamedTuple):
    X: Array  # [n] unknowns
    G: Array  # [n] residual at X
    jac_inv: Array  # [nx, nx]
    iterations: Array  # []
    jacobians: Array  # [M, 2nx, 2nx] segment Jacobians the next step uses
    stale: Array  # [] bool: refresh them first (at X)
    blame: Array  # [M] segment_defects of the last step's trial: which blocks to refresh
    every: Array  # [] bool: refresh every block (the last trial did not reduce |G|_2)


def _costates(X: Array, s0: Array, segments: int) -> Array:
    """Every costate among the unknowns: ``lam0`` and the nodes' ``lam_j``."""
    nx = s0.shape[-1]
    return jnp.concatenate([X[:nx], _unpack(X, s0, segments)[1:, nx:].ravel()])


def _healthy(state: _State, s0: Array, segments: int, lam_max: float) -> Array:
    """Finite ``G`` and every costate within ``lam_max`` (else the solve is ``DIVERGED``)."""
    lam = _costates(state.X, s0, segments)
    return jnp.all(jnp.isfinite(state.G)) & (jnp.max(jnp.abs(lam)) <= lam_max)


def _linearise(X, s0, r, d, cp, *, segments, kw) -> tuple[Array, Array, Array]:
    """``(J [M, 2nx, 2nx], G, C)``: the segment Jacobians, the residual and the terminal row
    ``C = dG_M / dz_M [nx, 2nx]`` at ``X``, from one pass of :func:`segment_flows`."""
    Z0 = _unpack(X, s0, segments)
    Z_end, J = segment_flows(Z0, r, d, cp, **kw)
    return J, _residual(Z0, Z_end, r, cp), jax.jacfwd(_terminal)(Z_end[-1], r, cp)


def _newton_system(X, s0, r, d, cp, *, segments, kw) -> tuple[Array, Array, Array, Array]:
    """``(dX, jac_inv, G, J)``: the Newton step ``dX = -(dG/dX)^-1 G`` and the ``lam0``-rows /
    terminal-columns block of ``(dG/dX)^-1`` (:func:`_riccati_sweep`) from
    :func:`_linearise`'s ``(J, G, C)``."""
    J, G, C = _linearise(X, s0, r, d, cp, segments=segments, kw=kw)
    dX, jac_inv = _riccati_sweep(J, G, C)
    return dX, jac_inv, G, J


class _Trial(NamedTuple):
    """The backtracking's last trial ``X = X0 + t dX``."""

    t: Array  # [] the next trial's step length
    X: Array  # [n]
    G: Array  # [n] residual at X
    count: Array  # [] trials so far


def _trial_residual(X, s0, r, d, cp, field, *, residual_kw) -> Array:
    """``G`` at a trial ``X`` (:func:`_full_residual`, positional per-lane inputs)."""
    return _traced_full_residual(X, s0=s0, r=r, d=d, cp=cp, field=field, **residual_kw)


def _halving_needed(trial: _Trial, X0, dX, G0, halvings, *problem) -> Array:
    """The last trial did not reduce ``|G|_2`` (or was not finite), and fewer than
    ``halvings`` halvings have been taken."""
    return (trial.count <= halvings) & ~decreased(trial.G, G0)


def _halve(trial: _Trial, X0, dX, G0, halvings, s0, r, d, cp, field, *, residual_kw) -> _Trial:
    """Trials from ``trial`` on (``count = 0``: the full step first), ``t = 1/2, 1/4, ...``
    while :func:`_halving_needed`; ``trial`` itself where it is not."""
    inputs = (X0, dX, G0, halvings)

    def again(c: _Trial):
        return (c.count == 0) | _halving_needed(c, *inputs)

    def halved(c: _Trial):
        X = X0 + c.t * dX
        G = _trial_residual(X, s0, r, d, cp, field, residual_kw=residual_kw)
        return _Trial(0.5 * c.t, X, G, c.count + 1)

    return lax.while_loop(again, halved, trial)


@cache
def _batched_backtrack(segments: int, horizon_steps: int, model: Model, lanes_last: bool):
    """``(X0, dX, G0, halvings, s0, r, d, cp, field) -> _Trial``: :func:`_halve` from the full
    step, one loop a lane; under ``vmap`` from :data:`jaxugv.ocp.compaction.MIN_BATCH` lanes on
    (:func:`jaxugv.ocp.compaction.by_batch_size`) the full step on every lane and the halvings
    on the lanes that need them, gathered (:func:`jaxugv.ocp.compaction.compacted`). A batch's
    step takes halvings on a few of its lanes (measured on the Tp = 1 transient, M = 40,
    B = 64, 400 samples: 265 of 2225 steps, on 14 of the 64 lanes on average, 2.3 trials each),
    which the plain ``vmap`` runs on all: that closed loop 1.16x faster (median of 7, in one
    process), for the residual compiled once more at the slot width (XLA compile 10.0 ->
    13.0-13.6 s), which a smaller batch would pay for nothing."""
    kw = dict(segments=segments, horizon_steps=horizon_steps, model=model, lanes_last=lanes_last)
    halve = partial(_halve, residual_kw=kw)
    compacted_halve = compacted(halve, _halving_needed)

    def per_lane(X0, dX, G0, halvings, *problem):
        start = _Trial(jnp.ones((), G0.dtype), X0, G0, jnp.zeros((), jnp.int32))
        return halve(start, X0, dX, G0, halvings, *problem)

    def large(X0, dX, G0, halvings, s0, r, d, cp, field):  # every leaf [B, ...]
        X = X0 + dX
        G = jax.vmap(partial(_trial_residual, residual_kw=kw))(X, s0, r, d, cp, field)
        first = _Trial(jnp.full(halvings.shape, 0.5, G0.dtype), X, G, jnp.ones_like(halvings))
        problem = (s0, r, d, cp, field)
        return jax.vmap(compacted_halve)(first, X0, dX, G0, halvings, *problem)

    return by_batch_size(per_lane, large)


def _backtracker(s0, r, d, cp, *, segments, horizon_steps, model, field, lanes_last):
    """``backtrack(X0, dX, G0, halvings) -> (X, G)`` at ``X0 + t dX``, ``t = 1, 1/2, ...,
    1/2^halvings``: the first trial whose ``G`` is finite with ``|G|_2 < |G0|_2``, else the last
    one (``halvings`` may be traced; :func:`_batched_backtrack`)."""
    loop = _batched_backtrack(segments, horizon_steps, model, lanes_last)

    def backtrack(X0: Array, dX: Array, G0: Array, halvings: int | Array):
        halvings = jnp.asarray(halvings, jnp.int32)
        last = loop(X0, dX, G0, halvings, s0, r, d, cp, field)
        return last.X, last.G

    return backtrack


def _newton_step(state: _State, s0, r, d, cp, *, segments, backtrack, line_search, kw) -> _State:
    """One backtracked Newton step on ``G(X) = 0``."""
    dX, jac_inv, G, J = _newton_system(state.X, s0, r, d, cp, segments=segments, kw=kw)
    X, G_new = backtrack(state.X, dX, G, line_search)
    its = state.iterations + 1
    return _State(X, G_new, jac_inv, its, J, jnp.array(True), state.blame, state.every)


def segment_defects(G: Array, segments: int) -> Array:
    """``[M]``: ``max |G|`` over each segment's end condition, the continuity at its end node
    (segments ``1..M-1``) or the terminal condition (segment ``M``)."""
    n2 = 2 * (G.shape[0] // (2 * segments - 1))  # G: (M - 1) 2 nx continuity, then nx terminal
    gaps = jnp.max(jnp.abs(G[: (segments - 1) * n2].reshape(segments - 1, n2)), axis=1)
    return jnp.concatenate([gaps, jnp.max(jnp.abs(G[(segments - 1) * n2 :]), keepdims=True)])


class _Block(NamedTuple):
    """One segment's carried Jacobian and whether a refresh re-forms it."""

    J: Array  # [2nx, 2nx]
    stale: Array  # [] bool


def _block_refresh(block: _Block, z0, r, d, cp, field, *, segments, horizon_steps, model,
                   lanes_last) -> _Block:  # fmt: skip
    """Where ``block.stale``: the segment's Jacobian afresh at its start ``z0`` (as
    :func:`segment_flows` forms it); else ``block``."""
    _, flow_and_jacobian = _segment_functions(segments, horizon_steps, model, field, lanes_last)
    n2 = z0.shape[0]
    J = flow_and_jacobian(z0, r, d, cp)[n2:].reshape(n2, n2)
    return _Block(jnp.where(block.stale, J, block.J), jnp.zeros_like(block.stale))


def _compacted_block_refresh(segments: int, horizon_steps: int, model: Model, lanes_last: bool):
    """:func:`_block_refresh` run only on the stale blocks under ``vmap`` (over segments, lanes,
    agents: :func:`jaxugv.ocp.compaction.compacted`, idle batches skipped)."""
    kw = dict(segments=segments, horizon_steps=horizon_steps, model=model, lanes_last=lanes_last)
    stale = lambda block, *inputs: block.stale
    return compacted(partial(_block_refresh, **kw), stale, True, BLOCK_SLOT_FRACTION)


def _refresh(state: _State, s0, r, d, cp, field, live, *, segments, block_refresh) -> _State:
    """Where ``state.stale`` and ``live``: the blamed segments' Jacobians afresh at
    ``state.X`` (:data:`BLAME`; every segment where ``state.every``), by ``block_refresh``
    (:func:`_block_refresh` compacted: under ``vmap`` on those segments of those lanes alone)."""
    blamed = state.every | (state.blame > BLAME * jnp.max(state.blame))
    blocks = _Block(state.jacobians, state.stale & live & blamed)
    Z0 = _unpack(state.X, s0, segments)
    per_segment = (0, 0, None, None, None, None)  # (blocks, Z0), then the lane's r, d, cp, field
    out = jax.vmap(block_refresh, in_axes=per_segment)(blocks, Z0, r, d, cp, field)
    return state._replace(jacobians=out.J)


def _simplified_step(state: _State, s0, r, d, cp, field, live, *, segments, backtrack,
                     line_search, refresh) -> _State:  # fmt: skip
    """One simplified-Newton step: the sweep on the carried segment Jacobians, refreshed first
    where stale (``refresh``, :func:`_refresh`). A step on refreshed Jacobians is backtracked and
    taken as the backtracking leaves it (:func:`_backtracker`; a Newton step where every block
    was refreshed); one on carried Jacobians is taken only if it reduces ``|G|_2``. Either
    marks them stale when ``|G|_2`` fell by less than :data:`CONTRACTION`, and blames the
    segments by its trial's defects (:data:`BLAME`): the next refresh re-forms the blamed
    blocks, or every block after a trial that did not reduce ``|G|_2``. Only a step taken counts
    as an iteration (``max_iter``): a rejected one costs one residual and is followed by a
    refreshed, taken one (a Newton step), so the loop ends within ``2 max_iter + 1`` steps.
    (Measured at Tp = 2, M = 80, all blocks refreshed at once: a sample exact Newton solves in
    18 damped steps went a rejected carried step, 16 Newton steps, a rejected carried step, a
    Newton step and a carried one, and met the cap of 20, rejected steps counted, before its
    last.) The terminal row is evaluated at the last node ``z_{M-1}`` (constant for the
    quadratic terminal cost). ``live``: the loop still runs for this lane (under ``vmap`` a
    finished lane's step is discarded, so it takes no halvings)."""
    fresh = state.stale
    state = refresh(state, s0, r, d, cp, field, live)
    C = jax.jacfwd(_terminal)(_unpack(state.X, s0, segments)[-1], r, cp)
    dX, jac_inv = _riccati_sweep(state.jacobians, state.G, C)
    halvings = jnp.where(fresh & live, line_search, 0)
    X, G = backtrack(state.X, dX, state.G, halvings)
    reduced = decreased(G, state.G)
    taken = reduced | fresh
    keep = lambda new, old: jnp.where(taken, new, old)
    stale = ~reduced | (residual_norm(G) > CONTRACTION * residual_norm(state.G))
    iterations = state.iterations + taken.astype(state.iterations.dtype)
    blame = segment_defects(G, segments)  # of the trial, taken or not
    X, G = keep(X, state.X), keep(G, state.G)
    return _State(X, G, jac_inv, iterations, state.jacobians, stale, blame, ~reduced)


def _going(state: _State, s0, active, *, segments, tol, rtol, max_iter, lam_max) -> Array:
    """The loop condition: ``active``, under ``max_iter`` steps, ``max |G|`` above the
    tolerance, healthy."""
    lam = _costates(state.X, s0, segments)
    unconverged = jnp.max(jnp.abs(state.G)) > tolerance(tol, rtol, lam)
    go = active & (state.iterations < max_iter) & unconverged
    return go & _healthy(state, s0, segments, lam_max)


def _solution(state: _State, s0, d, cp, *, segments, tol, rtol, lam_max, model):
    """The :class:`MultipleShootingSolution` of the last iterate (status by ``solve_status``)."""
    nx = s0.shape[-1]
    res = jnp.max(jnp.abs(state.G))
    met = res <= tolerance(tol, rtol, _costates(state.X, s0, segments))
    status = solve_status(_healthy(state, s0, segments, lam_max), met)
    lam0 = state.X[:nx]
    u0, w0 = saddle_point(s0, lam0, d, cp, model)
    nodes = _unpack(state.X, s0, segments)[1:]
    its, jac_inv = state.iterations, state.jac_inv
    return MultipleShootingSolution(lam0, u0, w0, res, its, status, jac_inv, nodes, state.jacobians)


def solve_multiple_shooting(
    s0: Array,
    r: Array,
    lam_guess: Array,
    d: Array,
    cp: ControllerParams,
    *,
    segments: int,
    nodes_guess: Array | None = None,
    horizon_steps: int = 20,
    max_iter: int = 20,
    tol: float = 1e-10,
    rtol: float = 0.0,
    lam_max: float = 1e8,
    model: Model,
    field: RepulsiveField | None = None,
    active: Array | bool = True,
    line_search: int = 8,
    jacobians: Array | None = None,
    lanes_last: bool = True,
) -> MultipleShootingSolution:
    """Newton on ``G(X) = 0`` (module docstring) from ``(lam_guess, nodes_guess)``.

    ``nodes_guess = None`` takes :func:`initial_nodes` of ``lam_guess``. Stopping rule, status
    and ``active`` as :func:`jaxugv.ocp.pmp.solve_shooting` (``rtol`` scales with the largest
    costate, ``lam0``'s or a node's; ``DIVERGED``: non-finite ``G`` or such a costate beyond
    ``lam_max``). ``jac_inv`` is the ``lam0``-rows / terminal-columns block of
    ``(dG/dX)^-1`` at the last Newton iterate, i.e. the inverse of
    the condensed (nodes eliminated) Jacobian ``dG_M/dlam0``: at a continuous path it equals
    single shooting's inverse Jacobian, so it can seed :func:`jaxugv.ocp.pmp.solve_shooting`'s
    Broyden path (identity if no step was taken; the simplified Newton's: of the Jacobians its
    last step used).

    ``jacobians [M, 2nx, 2nx]`` (e.g. the last sample's ``solution.jacobians``; all zeros: none
    known yet): a **simplified Newton** on them (:func:`_simplified_step`). The receding horizon
    moves the segments little between samples, so the carried Jacobians mostly still contract
    ``G``, and a step costs one plain integration instead of the tangents of
    :func:`segment_flows` (about 8 integrations at Tp = 1). Where a step falls short of
    :data:`CONTRACTION` the blocks it blames are refreshed at the next iterate (those whose end
    defect after it exceeds :data:`BLAME` of the largest; every block after a step that did not
    reduce ``|G|_2``), exactly, as a Newton step forms them; under ``vmap`` on those segments of
    those lanes alone, gathered by :mod:`jaxugv.ocp.compaction`. The root and the stopping rule
    are Newton's, so it converges to the same tolerance. ``None``: exact Newton, Jacobians
    formed at every iterate.

    ``lanes_last``: the segment integrations (plain and with tangents) run with the segments
    and the batch on one trailing axis where the model allows (:func:`_segment_functions`);
    the same values to rounding.
    """
    nx = s0.shape[-1]
    _segment_steps(horizon_steps, segments)
    if nodes_guess is None:
        nodes_guess = initial_nodes(
            s0, lam_guess, r, d, cp, segments=segments, horizon_steps=horizon_steps,
            model=model, field=field,
        )  # fmt: skip
    kw = dict(horizon_steps=horizon_steps, model=model, field=field, lanes_last=lanes_last)
    residual = partial(_traced_full_residual, s0=s0, r=r, d=d, cp=cp, segments=segments, **kw)
    backtrack = _backtracker(s0, r, d, cp, segments=segments, **kw)
    going = partial(
        _going, segments=segments, tol=tol, rtol=rtol, max_iter=max_iter, lam_max=lam_max
    )
    X0 = pack(lam_guess, nodes_guess)
    n2 = 2 * nx
    if jacobians is None:
        step = partial(
            _newton_step, s0=s0, r=r, d=d, cp=cp, segments=segments, backtrack=backtrack,
            line_search=line_search, kw=kw,
        )  # fmt: skip
        J0, stale = jnp.zeros((segments, n2, n2), X0.dtype), jnp.array(True)
    else:
        block_refresh = _compacted_block_refresh(segments, horizon_steps, model, lanes_last)
        step = lambda state: _simplified_step(
            state, s0, r, d, cp, field, going(state, s0, active), segments=segments,
            backtrack=backtrack, line_search=line_search,
            refresh=partial(_refresh, segments=segments, block_refresh=block_refresh),
        )  # fmt: skip
        J0, stale = jacobians, ~jnp.any(jacobians != 0)
    G0, blame0 = residual(X0), jnp.zeros((segments,), X0.dtype)
    state = _State(X0, G0, jnp.eye(nx, dtype=X0.dtype), jnp.int32(0), J0, stale, blame0, stale)
    state = lax.while_loop(lambda state: going(state, s0, active), step, state)
    opts = dict(segments=segments, tol=tol, rtol=rtol, lam_max=lam_max, model=model)
    return _solution(state, s0, d, cp, **opts)


def implicit_root(
    X_solved: Array,
    s0: Array,
    r: Array,
    d: Array,
    cp: ControllerParams,
    *,
    segments: int,
    horizon_steps: int,
    model: Model,
    field: RepulsiveField | None = None,
) -> Array:
    """The root ``X* = (lam0, nodes)`` of ``G`` as a differentiable function of
    ``(s0, r, d, cp, field)``, as :func:`jaxugv.ocp.pmp.implicit_root` for single shooting.

    ``X_solved`` is :func:`solve_multiple_shooting`'s root on stopped inputs (its value is
    returned unchanged); the derivatives are the implicit function theorem's, ``dX*/dtheta =
    -(dG/dX)^-1 dG/dtheta`` (``lax.custom_root``, dense ``dG/dX`` by forward mode): the Newton
    iterations are never differentiated. ``X*[:nx]`` is ``lam*(t_k)``.
    """

    residual = partial(  # vmap's layout: only its dense forward-mode Jacobian is used
        _traced_full_residual, s0=s0, r=r, d=d, cp=cp, segments=segments,
        horizon_steps=horizon_steps, model=model, field=field, lanes_last=False,
    )  # fmt: skip

    def tangent_solve(g, y):
        return linalg.solve_linear(jax.jacfwd(g)(y), y)

    return lax.custom_root(residual, lax.stop_gradient(X_solved), lambda f, x0: x0, tangent_solve)


def pack(lam0: Array, nodes: Array) -> Array:
    """``X = (lam0, z_1, ..., z_{M-1})`` [nx + (M-1) 2nx] from ``lam0 [nx]`` and ``nodes``."""
    return jnp.concatenate([lam0, nodes.ravel()])


def shift_nodes(
    nodes: Array,
    lam0: Array,
    s0: Array,
    r: Array,
    d: Array,
    cp: ControllerParams,
    *,
    ts: float | Array,
    model: Model,
    field: RepulsiveField | None = None,
) -> tuple[Array, Array]:
    """Warm start ``(lam0_guess [nx], nodes_guess [M-1, 2nx])`` for the next sample ``t_k + ts``.

    The horizon recedes by ``ts``: node ``j`` of the next problem sits at ``t_k + ts + j Tp/M``,
    i.e. ``ts`` further along the current solution than the current node. So every node, and
    ``z_0 = (s0, lam0)`` of the solve just done (``s0`` is the state *it* used), is advanced by
    one RK4 step of length ``ts`` of the augmented field; the new ``lam0`` guess is the costate
    part of the advanced ``z_0`` (its state part is replaced by the measured next state).
    """
    step = lambda z: rk4_step(traced_augmented_field, z, ts, r, d, cp, model, field)
    z0 = step(jnp.concatenate([s0, lam0]))
    return z0[s0.shape[-1] :], jax.vmap(step)(nodes)


def continuation_nodes(
    s0: Array,
    lam_guess: Array,
    r: Array,
    d: Array,
    cp: ControllerParams,
    *,
    stages: int,
    segments: int,
    horizon_steps: int,
    model: Model,
    field: RepulsiveField | None = None,
) -> Array:
    """The nodes a continuation's first stage starts from: :func:`initial_nodes` of
    ``lam_guess`` over ``Tp / stages``."""
    cp1 = cp._replace(tp=cp.tp / stages)
    kw = dict(segments=segments, horizon_steps=horizon_steps, model=model, field=field)
    return initial_nodes(s0, lam_guess, r, d, cp1, **kw)


def staged_solve(
    s0: Array,
    r: Array,
    lam_guess: Array,
    d: Array,
    cp: ControllerParams,
    *,
    nodes_guess: Array,
    stages: int,
    cold: Array | bool,
    jacobians: Array | None = None,
    **solver_kw,
) -> MultipleShootingSolution:
    """:func:`solve_multiple_shooting` from ``(lam_guess, nodes_guess, jacobians)``; where
    ``cold`` (may be traced, e.g. a closed loop's first sample) the continuation in the horizon
    instead (SPEC §11): ``Tp_i = cp.tp i / stages``, ``i = 1..stages``, with the same
    ``horizon_steps`` at every stage (the RK4 step scales with ``Tp_i``), stage 1 from
    ``lam_guess`` and ``nodes_guess`` (:func:`continuation_nodes`), no Jacobians known, every
    later stage from the last one's ``lam0``, nodes and Jacobians, the nodes re-used in
    normalised time (node ``j`` stays at ``j Tp_i / M``).

    Restarting the nodes by integrating from the previous ``lam0`` instead fails on the thesis
    transient (measured: from the Tp = 0.4 root, Tp = 0.5 does not converge with M = 10, 20 or
    40): once ``u1`` saturates, ``lam2 u1 cos(theta)`` acts on theta as a stiff quadratic weight
    and the integrated tail explodes, which is what the nodes are there to prevent.

    Both run through one traced solve (a ``fori_loop`` of 1 or ``stages`` solves), so a closed
    loop compiles its solver once, not once more for its first sample (measured at Tp = 1, M =
    40, B = 64: a third less optimised HLO; the program without the continuation's own copy
    compiled 2.0-2.4 s faster). Returns the last
    solve's solution with ``iterations`` summed over the stages (its ``status`` is the last
    stage's); ``solver_kw`` go to :func:`solve_multiple_shooting`. A static ``cold = False``
    traces the one solve alone, no loop.
    """
    if cold is False:
        return solve_multiple_shooting(
            s0, r, lam_guess, d, cp, nodes_guess=nodes_guess, jacobians=jacobians, **solver_kw
        )
    dtype = cp.tp.dtype
    fraction = lambda i: jnp.where(cold, (i + 1).astype(dtype) / stages, jnp.ones((), dtype))

    def solve(i, lam, nodes, J):
        cpi = cp._replace(tp=cp.tp * fraction(i))
        return solve_multiple_shooting(
            s0, r, lam, d, cpi, nodes_guess=nodes, jacobians=J, **solver_kw
        )

    def stage(i, carry):
        sol, its = carry
        new = solve(i, sol.lam0, sol.nodes, None if jacobians is None else sol.jacobians)
        return new, its + new.iterations

    J0 = None if jacobians is None else jnp.where(cold, jnp.zeros_like(jacobians), jacobians)
    shapes = jax.eval_shape(solve, jnp.int32(0), lam_guess, nodes_guess, J0)
    start = jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), shapes)
    start = start._replace(lam0=lam_guess, nodes=nodes_guess)
    if J0 is not None:
        start = start._replace(jacobians=J0)
    count = jnp.where(cold, stages, 1)
    sol, its = lax.fori_loop(0, count, stage, (start, jnp.int32(0)))
    return sol._replace(iterations=its)


def continuation_solve(
    s0: Array,
    r: Array,
    d: Array,
    cp: ControllerParams,
    *,
    segments: int,
    tp_steps: int,
    lam_guess: Array | None = None,
    horizon_steps: int = 20,
    model: Model,
    field: RepulsiveField | None = None,
    **solver_kw,
) -> MultipleShootingSolution:
    """Cold start by continuation in the horizon over ``tp_steps`` stages from ``lam_guess``
    (zeros by default) and its integrated nodes: :func:`staged_solve` with ``cold = True``."""
    kw = dict(segments=segments, horizon_steps=horizon_steps, model=model, field=field)
    lam = jnp.zeros_like(s0) if lam_guess is None else lam_guess
    nodes = continuation_nodes(s0, lam, r, d, cp, stages=tp_steps, **kw)
    return staged_solve(
        s0, r, lam, d, cp, nodes_guess=nodes, stages=tp_steps, cold=True, **kw, **solver_kw
    )
