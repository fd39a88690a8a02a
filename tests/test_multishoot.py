"""Multiple shooting (jaxugv.ocp.multishoot, SPEC §11) against single shooting and a Riccati
solution.

Reference values come from :func:`jaxugv.ocp.pmp.solve_shooting` / :func:`jaxugv.ocp.pmp.predict`
(the
same discretisation: identical RK4 steps, so agreement is to rounding, not to discretisation
error) and from scipy's Riccati integration (``riccati_S0``), never from multishoot itself.
"""

from __future__ import annotations

import functools
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxugv
from jaxugv.models.dynamics import THESIS, rk4_step
from jaxugv.ocp import multishoot as ms
from jaxugv.ocp import pmp

sys.path.insert(0, str(Path(__file__).resolve().parent))
from helpers import (  # noqa: E402
    R_THESIS,
    S0_THESIS,
    direct_J,
    direct_solve,
    newton_fn,
    path_fn,
    pmp_cost,
    riccati_S0,
    thesis_controller,
)

R_REF = jnp.array(R_THESIS)
S_FIRST = jnp.array(S0_THESIS)  # thesis first sample: u1 saturated
S_SMALL = jnp.array([19.0, 0.0, 0.4])  # small error: nothing saturates
ZERO3 = jnp.zeros(3)
LONG = dict(horizon_steps=200, segments=20)  # Tp = 1: 10 RK4 steps of 5 ms per segment
M_LONG_DIRECT = 100  # direct intervals at Tp = 1: 10 ms, two RK4 substeps of 5 ms


@functools.cache
def ms_fn(horizon_steps: int, segments: int):
    """``jit((s0, r, lam_guess, cp) -> MultipleShootingSolution)``, nodes from integration."""
    return jax.jit(
        lambda s0, r, lam, cp: ms.solve_multiple_shooting(
            s0, r, lam, ZERO3, cp, segments=segments, horizon_steps=horizon_steps, model=THESIS
        )
    )


@functools.cache
def ms_nodes_fn(horizon_steps: int, segments: int):
    """``jit((s0, r, lam_guess, nodes_guess, cp) -> MultipleShootingSolution)``."""
    return jax.jit(
        lambda s0, r, lam, nodes, cp: ms.solve_multiple_shooting(
            s0,
            r,
            lam,
            ZERO3,
            cp,
            segments=segments,
            horizon_steps=horizon_steps,
            nodes_guess=nodes,
            model=THESIS,
        )
    )


@functools.cache
def initial_nodes_fn(horizon_steps: int, segments: int):
    return jax.jit(
        lambda s0, lam, r, cp: ms.initial_nodes(
            s0, lam, r, ZERO3, cp, segments=segments, horizon_steps=horizon_steps, model=THESIS
        )
    )


@functools.cache
def continuation_fn(horizon_steps: int, segments: int, tp_steps: int):
    return jax.jit(
        lambda s0, r, cp: ms.continuation_solve(
            s0,
            r,
            ZERO3,
            cp,
            segments=segments,
            tp_steps=tp_steps,
            horizon_steps=horizon_steps,
            model=THESIS,
        )
    )


@functools.cache
def long_root():
    """Continuation solve at Tp = 1 from the thesis first sample (shared by tests 4 and 5)."""
    cp = thesis_controller(tp=1.0)
    return cp, continuation_fn(LONG["horizon_steps"], LONG["segments"], 10)(S_FIRST, R_REF, cp)


def _rel(a, b):
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b))) / np.max(np.abs(np.asarray(b))))


# ------------------------------------------------------------------ 1. M = 1 is single shooting
@pytest.mark.parametrize("s0", [S_FIRST, S_SMALL], ids=["first_sample", "small_error"])
def test_one_segment_is_single_shooting(s0):
    cp = thesis_controller()
    ref = newton_fn(20)(s0, R_REF, ZERO3, cp)
    sol = ms_fn(20, 1)(s0, R_REF, ZERO3, cp)
    assert int(sol.status) == int(ref.status) == jaxugv.CONVERGED
    assert sol.nodes.shape == (0, 6)
    # same residual, same Newton iterates (the backtracking never triggers near quadratic
    # convergence): only the order of float operations differs, so 1e-9 is ~1e6 ulp of margin
    assert _rel(sol.lam0, ref.lam0) < 1e-9
    assert int(sol.iterations) == int(ref.iterations)
    np.testing.assert_allclose(sol.jac_inv, ref.jac_inv, rtol=1e-8, atol=1e-12)


# ------------------------------------------------------------------ 2. M > 1, same discretisation
@pytest.mark.parametrize("segments", [4, 5])
def test_segments_agree_with_single_shooting(segments):
    cp = thesis_controller()
    ref = newton_fn(20)(S_FIRST, R_REF, ZERO3, cp)
    sol = ms_fn(20, segments)(S_FIRST, R_REF, ZERO3, cp)
    assert int(sol.status) == jaxugv.CONVERGED
    assert float(sol.residual) <= 1e-10  # continuity and terminal residuals together
    # the discrete TPBVP is the same (the RK4 steps are only grouped), so the root is too; the
    # costate is ~3e4 and Newton stops at 1e-10 absolute: 1e-8 relative is far above both
    assert _rel(sol.lam0, ref.lam0) < 1e-8
    path = pmp.predict(
        ref.lam0, S_FIRST, R_REF, ZERO3, cp, horizon_steps=20, keep_path=True, model=THESIS
    )
    starts = path[20 // segments : 20 : 20 // segments]
    assert sol.nodes.shape == (segments - 1, 6)
    assert _rel(sol.nodes, starts) < 1e-8
    # the condensed Jacobian inverse is single shooting's (chain rule along a continuous path)
    np.testing.assert_allclose(sol.jac_inv, ref.jac_inv, rtol=1e-6, atol=1e-12)


def test_relative_tolerance_stops_multiple_shooting_earlier():
    """``rtol``: Newton stops at ``max |G| <= tol + rtol max |costate|`` (pmp.tolerance)."""
    cp = thesis_controller()
    solve = lambda rtol: jax.jit(
        lambda s0, r, lam, cp: ms.solve_multiple_shooting(
            s0, r, lam, ZERO3, cp, segments=4, horizon_steps=20, rtol=rtol, model=THESIS
        )
    )(S_FIRST, R_REF, ZERO3, cp)
    exact, loose = solve(0.0), solve(1e-9)
    assert int(exact.status) == int(loose.status) == jaxugv.CONVERGED
    scale = max(float(jnp.max(jnp.abs(loose.lam0))), float(jnp.max(jnp.abs(loose.nodes[:, 3:]))))
    assert 1e-10 < float(loose.residual) <= 1e-10 + 1e-9 * scale  # the relative rule stopped it
    assert int(loose.iterations) < int(exact.iterations)
    # Newton converges quadratically: one step short of the exact root, still within the bound
    assert _rel(loose.lam0, exact.lam0) < 1e-9


# ------------------------------------------------------------------ 3. LQ check at Tp = 1
def test_long_horizon_theta_channel_is_riccati():
    """From ``x = xr, v = 0`` the x-v subsystem stays exactly at its reference (``lam1 = lam2 = 0``
    gives ``u1 = 0``, an invariant solution), so the x-v coupling is not merely second order but
    zero, and ``lamdot3 = -2 Q33 e3`` exactly: the theta channel is the scalar LQ problem
    ``A = 0, B = 1, Q = 200, R = 15, P = 50`` and ``lam3(0) = 2 S(0) e3(0)``.
    Tolerance: RK4's global relative error on this Hamiltonian flow (rates +-sqrt(Q/R) = 3.65/s,
    h = 5 ms) is about ``T lam (h lam)^4 / 120 = 3.4e-9``; Newton's 1e-10 absolute on
    ``lam3 ~ 1.1`` and scipy's 1e-12 add little: 1e-8 relative."""
    cp = thesis_controller(tp=1.0)
    e3 = 0.01
    s0 = jnp.array([20.0, 0.0, np.pi / 6 + e3])
    nodes = initial_nodes_fn(**LONG)(s0, ZERO3, R_REF, cp)
    sol = ms_nodes_fn(**LONG)(s0, R_REF, ZERO3, nodes, cp)
    assert int(sol.status) == jaxugv.CONVERGED
    S0 = riccati_S0([[0.0]], [[1.0]], [200.0], [15.0], [50.0], 1.0)[0, 0]
    assert abs(float(sol.lam0[2]) / (2 * S0 * e3) - 1) < 1e-8
    assert float(jnp.max(jnp.abs(sol.lam0[:2]))) < 1e-9  # the x-v channel stays at rest


# ------------------------------------------------------------------ 4. cold start at Tp = 1
def test_continuation_reaches_long_horizon_root():
    cp, sol = long_root()
    single = newton_fn(200)(S_FIRST, R_REF, ZERO3, cp)
    assert int(single.status) != jaxugv.CONVERGED  # SPEC §11: single shooting fails at Tp = 1
    assert float(single.residual) > 1.0
    assert int(sol.status) == jaxugv.CONVERGED
    assert float(sol.residual) <= 1e-8
    # a genuine root of the full-horizon problem: re-solving from it takes no step
    again = ms_nodes_fn(**LONG)(S_FIRST, R_REF, sol.lam0, sol.nodes, cp)
    assert int(again.iterations) == 0 and float(again.residual) <= 1e-8


# ------------------------------------------------------------------ 5. warm start
def test_shifted_nodes_warm_start():
    cp, sol = long_root()
    ts = 0.01
    s1 = rk4_step(THESIS, S_FIRST, ts, sol.u0, jnp.zeros(2), ZERO3)  # one plant step with u0
    shift = jax.jit(
        lambda nodes, lam, s0, cp: ms.shift_nodes(
            nodes, lam, s0, R_REF, ZERO3, cp, ts=ts, model=THESIS
        )
    )
    lam_guess, nodes_guess = shift(sol.nodes, sol.lam0, S_FIRST, cp)
    warm = ms_nodes_fn(**LONG)(s1, R_REF, lam_guess, nodes_guess, cp)
    cold_nodes = initial_nodes_fn(**LONG)(s1, sol.lam0, R_REF, cp)  # = nodes_guess=None
    cold = ms_nodes_fn(**LONG)(s1, R_REF, sol.lam0, cold_nodes, cp)
    assert int(warm.status) == jaxugv.CONVERGED
    assert int(warm.iterations) < int(cold.iterations)


@functools.cache
def carried_fn(batched: bool):
    """``jit((s0, lam, nodes, jacobians, cp) -> solution)`` of the simplified Newton at Tp = 1
    (vmapped over every argument but ``cp`` if ``batched``)."""
    solve = lambda s0, lam, nodes, jacobians, cp: ms.solve_multiple_shooting(
        s0, R_REF, lam, ZERO3, cp, nodes_guess=nodes, jacobians=jacobians, model=THESIS, **LONG
    )
    return jax.jit(jax.vmap(solve, in_axes=(0, 0, 0, 0, None)) if batched else solve)


def _second_sample():
    """The shifted warm start of the sample after the Tp = 1 root (its state, guesses and the
    root's segment Jacobians), and exact Newton's solve of it."""
    cp, sol = long_root()
    s1 = rk4_step(THESIS, S_FIRST, 0.01, sol.u0, jnp.zeros(2), ZERO3)
    lam, nodes = ms.shift_nodes(
        sol.nodes, sol.lam0, S_FIRST, R_REF, ZERO3, cp, ts=0.01, model=THESIS
    )
    return cp, s1, lam, nodes, sol.jacobians, ms_nodes_fn(**LONG)(s1, R_REF, lam, nodes, cp)


def test_carried_jacobians_reach_newtons_root():
    """Simplified Newton on the last sample's segment Jacobians, on none (zeros: refreshed
    first) and on wrong ones (identities, which do not contract ``G``: refreshed where the
    first step fails): every one reaches exact Newton's root to the solver tolerance (the
    costate within 1e-9 of |lam| ~ 2e5, the interior nodes likewise), and with none known or
    wrong ones the first step counted is Newton's."""
    cp, s1, lam, nodes, jacobians, newton = _second_sample()
    assert int(newton.status) == jaxugv.CONVERGED
    wrong = jnp.broadcast_to(jnp.eye(6), jacobians.shape)
    for carried in (jacobians, jnp.zeros_like(jacobians), wrong):
        sol = carried_fn(False)(s1, lam, nodes, carried, cp)
        assert int(sol.status) == jaxugv.CONVERGED
        assert _rel(sol.lam0, newton.lam0) < 1e-9 and _rel(sol.nodes, newton.nodes) < 1e-9
        assert not np.array_equal(sol.jacobians, wrong)  # refreshed
    first = jax.jit(  # one step: Newton's, and the simplified one with nothing carried
        lambda J: ms.solve_multiple_shooting(
            s1,
            R_REF,
            lam,
            ZERO3,
            cp,
            nodes_guess=nodes,
            jacobians=J,
            model=THESIS,
            max_iter=1,
            **LONG,
        )  # fmt: skip
    )
    newton_step = first(None)
    # none known: refreshed first; wrong ones: their step rejected, which counts no iteration,
    # then refreshed: either way the one step allowed is Newton's
    for carried in (jnp.zeros_like(jacobians), wrong):
        step = first(carried)
        assert int(step.iterations) == 1
        np.testing.assert_allclose(step.lam0, newton_step.lam0, rtol=1e-13)
        np.testing.assert_allclose(step.nodes, newton_step.nodes, rtol=1e-13, atol=1e-13)


def test_carried_jacobians_batch_equals_each_lane_alone():
    """A batch of 32 lanes (above ``compaction.MIN_BATCH``: the refreshes run on the gathered
    lanes only) of three kinds of carried Jacobians gives each lane its solo solve's values."""
    cp, s1, lam, nodes, jacobians, _ = _second_sample()
    kinds = [jacobians, jnp.zeros_like(jacobians), jnp.broadcast_to(jnp.eye(6), jacobians.shape)]
    solo = [carried_fn(False)(s1, lam, nodes, J, cp) for J in kinds]
    lanes = 32
    which = np.arange(lanes) % 3
    tile = lambda a: jnp.broadcast_to(a, (lanes, *a.shape))
    batch = carried_fn(True)(tile(s1), tile(lam), tile(nodes), jnp.stack(kinds)[which], cp)
    for i, k in enumerate(which):
        for name in ("lam0", "nodes", "iterations", "status"):
            np.testing.assert_array_equal(getattr(batch, name)[i], getattr(solo[k], name), name)


def _residual_fn(cp, s0):
    """``X -> G(X)`` at Tp = 1 (LONG), the plain residual."""
    kw = dict(s0=s0, r=R_REF, d=ZERO3, cp=cp, model=THESIS, field=None, **LONG)
    return lambda X: ms._full_residual(X, **kw)


@functools.cache
def backtrack_fn(batched: bool):
    """``jit((s0, X0, dX, G0, halvings, cp) -> (X, G))`` of the solver's backtracking at Tp = 1
    (vmapped over all but ``cp`` if ``batched``)."""
    kw = dict(model=THESIS, field=None, lanes_last=True, **LONG)
    fn = lambda s0, X0, dX, G0, halvings, cp: ms._backtracker(s0, R_REF, ZERO3, cp, **kw)(
        X0, dX, G0, halvings
    )
    return jax.jit(jax.vmap(fn, in_axes=(0, 0, 0, 0, 0, None)) if batched else fn)


def test_backtracking_halves_on_the_lanes_that_need_it():
    """From the shifted second sample, Newton's step scaled by 0.1, 1, 40 and 400 (the larger
    ones overshoot; the last with 2 halvings allowed): the backtracking returns the first of
    ``t = 1, 1/2, ...`` whose residual norm is below the start's, as the plain residual finds
    it, or the last allowed (measured: 1, 1/4, 1/128, 1/4); a batch of 32 lanes
    (the halvings gathered into 4 slots) gives each lane its solo values bit for bit."""
    cp, s1, lam, nodes, _, _ = _second_sample()
    X0 = ms.pack(lam, nodes)
    kw = dict(model=THESIS, field=None, lanes_last=True, horizon_steps=LONG["horizon_steps"])
    dX, _, G0, _ = ms._newton_system(X0, s1, R_REF, ZERO3, cp, segments=LONG["segments"], kw=kw)
    norm = lambda G: float(jnp.linalg.norm(G))
    res = _residual_fn(cp, s1)
    scales, allowed = [0.1, 1.0, 40.0, 400.0], [8, 8, 8, 2]
    solo = []
    for scale, halvings in zip(scales, allowed):
        X, G = backtrack_fn(False)(s1, X0, scale * dX, G0, halvings, cp)
        t = 1.0
        while t > 0.5**halvings and not norm(res(X0 + t * scale * dX)) < norm(G0):
            t *= 0.5
        np.testing.assert_allclose(X, X0 + t * scale * dX, rtol=1e-15, atol=0)
        np.testing.assert_allclose(G, res(X), rtol=1e-12, atol=1e-12 * norm(G0))
        solo.append((X, G, t))
    assert solo[0][2] == 1.0 and solo[2][2] < 0.25  # the short step is taken, a long one halved
    lanes = 32
    which = np.arange(lanes) % 4
    tile = lambda a: jnp.broadcast_to(a, (lanes, *jnp.shape(a)))
    dXs = jnp.asarray(scales)[which][:, None] * dX[None]
    halvings = jnp.asarray(allowed)[which]
    X, G = backtrack_fn(True)(tile(s1), tile(X0), dXs, tile(G0), halvings, cp)
    for i, k in enumerate(which):
        np.testing.assert_array_equal(X[i], solo[k][0])
        np.testing.assert_array_equal(G[i], solo[k][1])


def test_segment_defects_blame_each_segment_by_its_end_condition():
    """``segment_defects`` of ``G`` (``M - 1`` continuity blocks of ``2 nx``, then the terminal
    ``nx``): segment ``j``'s entry is the largest magnitude of the condition at its end."""
    M, nx = 5, 3
    G = np.random.default_rng(3).normal(size=(2 * M - 1) * nx)
    blocks = [G[j * 2 * nx : (j + 1) * 2 * nx] for j in range(M - 1)] + [G[-nx:]]
    expected = [np.max(np.abs(b)) for b in blocks]
    np.testing.assert_array_equal(ms.segment_defects(jnp.asarray(G), M), expected)


@functools.cache
def refresh_fn(batched: bool):
    """``jit(_refresh)`` of a stale state, blocks compacted as the solver does."""
    segments, horizon_steps = LONG["segments"], LONG["horizon_steps"]
    block_refresh = ms._compacted_block_refresh(segments, horizon_steps, THESIS, True)

    def refresh(s0, lam, nodes, jacobians, blame, every, cp):
        X = ms.pack(lam, nodes)
        G = jnp.zeros(X.shape[0])
        state = ms._State(X, G, jnp.eye(3), jnp.int32(0), jacobians, jnp.array(True), blame, every)
        live = jnp.array(True)
        out = ms._refresh(state, s0, R_REF, ZERO3, cp, None, live, segments=segments,
                          block_refresh=block_refresh)  # fmt: skip
        return out.jacobians

    return jax.jit(jax.vmap(refresh, in_axes=(0, 0, 0, 0, 0, 0, None)) if batched else refresh)


def test_refresh_reforms_the_blamed_blocks_only():
    """A refresh after a step re-forms the segments whose defect exceeds ``BLAME`` of the
    largest, as ``segment_flows`` forms them at the nodes, and keeps every other block bit for
    bit; ``every`` re-forms all. A batch of 32 lanes (the blocks gathered across lanes) gives
    each lane its solo values."""
    cp, s1, lam, nodes, jacobians, _ = _second_sample()
    M = LONG["segments"]
    blamed = [0, 1, 7, M - 1]
    blame = np.full(M, 1.0)  # the threshold BLAME * max is 2
    blame[blamed] = 2.0 / ms.BLAME
    blame[[3, 4]] = 0.99 * 2.0  # just below it
    blame = jnp.asarray(blame)
    Z0 = ms._unpack(ms.pack(lam, nodes), s1, M)
    _, exact = ms.segment_flows(
        Z0, R_REF, ZERO3, cp, model=THESIS, horizon_steps=LONG["horizon_steps"]
    )
    stale = jnp.zeros_like(jacobians)  # no block known: a kept one stays zero
    out = refresh_fn(False)(s1, lam, nodes, stale, blame, jnp.array(False), cp)
    kept = np.setdiff1d(np.arange(M), blamed)
    np.testing.assert_array_equal(np.asarray(out)[kept], 0.0)
    np.testing.assert_allclose(
        out[np.array(blamed)], exact[np.array(blamed)], rtol=1e-12, atol=1e-12
    )
    everything = refresh_fn(False)(s1, lam, nodes, stale, blame, jnp.array(True), cp)
    np.testing.assert_allclose(everything, exact, rtol=1e-12, atol=1e-12)
    lanes = 32
    tile = lambda a: jnp.broadcast_to(a, (lanes, *jnp.shape(a)))
    every = jnp.arange(lanes) % 2 == 1
    batch = refresh_fn(True)(tile(s1), tile(lam), tile(nodes), tile(stale), tile(blame), every, cp)
    for i in range(lanes):
        np.testing.assert_array_equal(batch[i], everything if every[i] else out)


def test_lanes_last_layout_equals_vmaps_layout():
    """Lanes last (the default: segments and lanes on one trailing axis) against ``vmap``'s
    layout, a batch of 4 perturbed second samples at Tp = 1: exact Newton's roots to 1e-10
    relative in the same steps; the segment Jacobians against ``jax.jacfwd`` of each
    segment's plain flow; the batched Riccati sweep against each lane's own."""
    cp, s1, lam, nodes, _, _ = _second_sample()
    s = s1[None] + jnp.array(
        [[0.0, 0.0, 0.0], [0.01, 0.0, 0.0], [0.0, -0.02, 0.0], [0.0, 0.0, 2e-3]]
    )

    def solve(lanes_last):
        one = lambda s: ms.solve_multiple_shooting(
            s, R_REF, lam, ZERO3, cp, nodes_guess=nodes, model=THESIS, lanes_last=lanes_last,
            **LONG,
        )  # fmt: skip
        return jax.jit(jax.vmap(one))(s)

    fast, plain = solve(True), solve(False)
    assert np.all(np.asarray(plain.status) == jaxugv.CONVERGED)
    np.testing.assert_array_equal(fast.iterations, plain.iterations)
    np.testing.assert_array_equal(fast.status, plain.status)
    assert _rel(fast.lam0, plain.lam0) < 1e-10 and _rel(fast.nodes, plain.nodes) < 1e-10
    Z0 = jax.vmap(ms._unpack, in_axes=(0, 0, None))(
        jax.vmap(ms.pack)(plain.lam0, plain.nodes), s, LONG["segments"]
    )
    flows = jax.jit(
        jax.vmap(
            lambda Z: ms.segment_flows(
                Z, R_REF, ZERO3, cp, model=THESIS, horizon_steps=LONG["horizon_steps"]
            )
        )
    )
    Z_end, J = flows(Z0)
    steps = LONG["horizon_steps"] // LONG["segments"]
    flow = lambda z: ms._flow(z, R_REF, ZERO3, cp, steps=steps, model=THESIS,
                              horizon_steps=LONG["horizon_steps"])  # fmt: skip
    J_ref = jax.jit(jax.vmap(jax.vmap(jax.jacfwd(flow))))(Z0)
    assert _rel(J, J_ref) < 1e-12 and _rel(Z_end, jax.vmap(jax.vmap(flow))(Z0)) < 1e-13
    G = jax.vmap(ms._residual, in_axes=(0, 0, None, None))(Z0, Z_end, R_REF, cp)
    C = jax.jacfwd(ms._terminal)(Z_end[0, -1], R_REF, cp)
    batched = jax.jit(jax.vmap(ms._riccati_sweep, in_axes=(0, 0, None)))(J, G, C)
    for i in range(4):
        alone = ms._riccati_sweep(J[i], G[i], C)
        assert _rel(batched[0][i], alone[0]) < 1e-12 and _rel(batched[1][i], alone[1]) < 1e-12


# ------------------------------------------------------------------ 5b. direct method at Tp = 1
def test_long_horizon_root_matches_direct_method():
    """The Tp = 1 root from the thesis' first sample (u1 saturated) against a direct method
    (tests/helpers.direct_solve: piecewise-constant controls on 100 intervals of 10 ms, RK4).

    The PMP path is rebuilt segment by segment from the nodes (integrating 1 s from lam0 alone
    is what fails). Its cost by Simpson (pmp_cost) and by the direct discretisation of its
    interval means must agree to the piecewise-constant gap ``sum R Delta^2/12 ∫ udot^2`` (~2e-6
    relative), and the direct method warm-started there must stay within that gap (a KKT point
    of the direct problem next to the PMP optimum). Measured along the way: from zero controls
    L-BFGS-B stops at another KKT point ~1e-3 worse; the continuation found the better one, so
    the test also asserts the direct method cannot beat it.
    """
    cp, sol = long_root()
    M, steps = LONG["segments"], LONG["horizon_steps"] // LONG["segments"]
    cps = cp._replace(tp=cp.tp / M)
    starts = np.vstack([np.concatenate([S_FIRST, sol.lam0]), np.asarray(sol.nodes)])
    paths = [path_fn(steps)(z0[3:], z0[:3], R_REF, cps) for z0 in starts]
    z = np.vstack([np.asarray(p[0])[:-1] for p in paths] + [np.asarray(paths[-1][0])[-1:]])
    u = np.vstack([np.asarray(p[1])[:-1] for p in paths] + [np.asarray(paths[-1][1])[-1:]])
    assert z.shape == (LONG["horizon_steps"] + 1, 6)
    J_pmp = pmp_cost(z, u, R_REF, cp)
    h, delta = 1.0 / LONG["horizon_steps"], 1.0 / M_LONG_DIRECT
    gap = float((np.asarray(cp.R) * (np.diff(u, axis=0) / h) ** 2).sum() * h * delta**2 / 12)
    U_pmp = (u[0:-1:2] + 4 * u[1::2] + u[2::2]) / 6  # Simpson means over the 10 ms intervals
    J_means = direct_J(U_pmp, S_FIRST, R_REF, cp)
    assert 0 <= J_means - J_pmp < 3 * gap, (J_means - J_pmp, gap)
    U, J_dir, res = direct_solve(S_FIRST, R_REF, cp, M_LONG_DIRECT, U0=U_pmp)
    assert res.proj_grad < 1e-3 * float(np.max(np.abs(res.jac))), res.message
    assert J_pmp - 1e-7 * J_pmp <= J_dir <= J_means
    assert (J_dir - J_pmp) / J_pmp < 1e-5
    _, J_cold, _ = direct_solve(S_FIRST, R_REF, cp, M_LONG_DIRECT)
    assert J_cold > J_pmp - 1e-7 * J_pmp


# ------------------------------------------------------------------ 6. validation
def test_segments_must_divide_horizon():
    cp = thesis_controller()
    with pytest.raises(ValueError, match=r"'solver.segments' = 3: must divide horizon_steps = 20"):
        ms.solve_multiple_shooting(
            S_FIRST, R_REF, ZERO3, ZERO3, cp, segments=3, horizon_steps=20, model=THESIS
        )


@pytest.mark.parametrize("segments", [1, 4, 20])
def test_riccati_sweep_is_the_dense_newton_step(segments):
    """The Newton step of the block sweep equals the dense elimination of ``dG/dX`` (assembled
    here from the segment Jacobians and solved by numpy's LAPACK) to rounding, at the thesis'
    first sample, Tp = 1 (u1 saturated: the stiff theta mode), from a guess off the root on
    the costates and the nodes (every continuity gap nonzero); ``jac_inv`` likewise."""
    cp = thesis_controller(tp=1.0)
    kw = dict(horizon_steps=200, model=THESIS)
    lam = jnp.array([-2.0e3, -300.0, -80.0])
    nodes = ms.initial_nodes(S_FIRST, lam, R_REF, ZERO3, cp, segments=segments, **kw)
    X = ms.pack(lam, nodes * (1.0 + 0.01 * jnp.cos(jnp.arange(nodes.size)).reshape(nodes.shape)))
    dX, jac_inv, G, _ = ms._newton_system(X, S_FIRST, R_REF, ZERO3, cp, segments=segments, kw=kw)
    Z0 = ms._unpack(X, S_FIRST, segments)
    Z_end, J = ms.segment_flows(Z0, R_REF, ZERO3, cp, **kw)
    A = _dense_jacobian(np.asarray(J), np.asarray(jax.jacfwd(ms._terminal)(Z_end[-1], R_REF, cp)))
    want = np.linalg.solve(A, -np.asarray(G))
    scale = np.abs(want).max()
    np.testing.assert_allclose(np.asarray(dX), want, rtol=0, atol=1e-9 * scale)
    inverse = np.linalg.inv(A)[:3, -3:]  # lam0 rows, terminal columns
    np.testing.assert_allclose(
        np.asarray(jac_inv), inverse, rtol=0, atol=1e-9 * np.abs(inverse).max()
    )


def _dense_jacobian(J: np.ndarray, C: np.ndarray) -> np.ndarray:
    """``dG/dX`` of the module docstring, assembled block by block (columns: lam0, z_1..)."""
    M, n2, _ = J.shape
    nx = n2 // 2
    n = nx + (M - 1) * n2
    A = np.zeros((n, n))
    col = lambda j: slice(nx + (j - 1) * n2, nx + j * n2)  # z_j, j >= 1
    for j in range(1, M):  # G_j = z_j - Phi_j(z_{j-1})
        rows = slice((j - 1) * n2, j * n2)
        A[rows, col(j)] = np.eye(n2)
        if j == 1:
            A[rows, :nx] = -J[0][:, nx:]  # only lam0 of z_0 is unknown
        else:
            A[rows, col(j - 1)] = -J[j - 1]
    CJ = C @ J[-1]  # G_M = C-linearised terminal on Phi_M(z_{M-1})
    if M == 1:
        A[-nx:, :nx] = CJ[:, nx:]
    else:
        A[-nx:, col(M - 1)] = CJ
    return A
