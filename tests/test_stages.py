"""The closed-loop sample's stages (jaxugv.sim.rollout), each alone against an independent value:
references -> exogenous terms -> warm start -> solve -> plant -> failure -> log -> next state."""

from functools import partial
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scenarios import scenario, stack
from scipy.integrate import solve_ivp

from jaxugv._types import CONVERGED, DIVERGED, FAILURE_CODES, NOT_CONVERGED
from jaxugv.models.dynamics import THESIS, rk4_step
from jaxugv.ocp import multishoot as ms
from jaxugv.ocp.pmp import shooting_residual, solve_shooting
from jaxugv.sim import stages as ro
from jaxugv.sim.problem import Problem


def _ctx(n_agents=2, failure=None, **solver):
    solver = {"method": "newton"} | solver
    problem = Problem(n_agents=n_agents, n_steps=3, solver=solver, failure=failure or {})
    return ro.loop_context(problem, scenario(n_agents, w=(0.1, -0.05)))


def test_warm_start_is_exact_on_a_quadratic_sequence():
    # lam_j = a + b j + c j^2: the quadratic extrapolation from j = 1, 2, 3 is exact at j = 4
    # (to rounding: values of order 1e2, tolerance 1e-12); linear is exact on a + b j
    a, b, c = np.array([1.0, -2.0, 3.0]), np.array([0.5, 0.25, -1.0]), np.array([2.0, 1.0, 0.5])
    quad = lambda j: a + b * j + c * j**2
    hist = jnp.asarray(np.stack([quad(2), quad(1)])[:, None])  # [2, N=1, nx]
    problem = Problem(n_agents=1, n_steps=1, solver={"warm_start": "quadratic"})
    got = ro.warm_start_guess(jnp.asarray(quad(3)[None]), hist, jnp.int32(3), problem)
    np.testing.assert_allclose(got[0], quad(4), rtol=0, atol=1e-12)
    lin = lambda j: a + b * j
    hist = jnp.asarray(np.stack([lin(2), lin(1)])[:, None])
    got = ro.warm_start_guess(jnp.asarray(lin(3)[None]), hist, jnp.int32(2), problem)
    np.testing.assert_allclose(got[0], lin(4), rtol=0, atol=1e-12)  # history 2: order 1
    got = ro.warm_start_guess(jnp.asarray(lin(3)[None]), hist, jnp.int32(1), problem)
    np.testing.assert_array_equal(got[0], lin(3))  # one solution only: the previous one


def test_references_put_the_master_on_its_reference():
    ctx = _ctx(3)
    ref = ro.references(ctx.problem, ctx.params, ctx.params.s0)
    assert ref.shape == (3, 3)
    np.testing.assert_array_equal(ref[0], ctx.params.master_ref)


def test_exogenous_terms_vanish_with_the_apf_off_and_repel_with_it_on():
    ctx = _ctx(2)
    exo = ro._exogenous(ctx.problem, ctx.params, ctx.params.s0)
    np.testing.assert_array_equal(exo.force, 0.0)
    np.testing.assert_array_equal(exo.d_pred, 0.0)
    assert exo.fields is None
    # two agents 0.1 apart on the x axis (theta = 0), radius topology: equal and opposite
    problem = ctx.problem.replace(apf={"placement": "prediction", "topology": "radius"})
    params = ctx.params._replace(apf_intensity=jnp.asarray(1.0), apf_radius=jnp.asarray(1.0))
    exo = ro._exogenous(problem, params, params.s0)
    np.testing.assert_allclose(exo.force[0], -exo.force[1], rtol=0, atol=1e-12)
    assert exo.force[0, 0] < 0 < exo.force[1, 0]  # agent 0 sits at the smaller x
    np.testing.assert_array_equal(exo.d_plant, 0.0)


def test_make_solver_picks_single_or_multiple_shooting_once():
    single, multiple = _ctx(1).solver, _ctx(1, segments=2, horizon_steps=40).solver
    assert single.first_sample is False  # method = "newton": no seed
    assert _ctx(1, method="broyden").solver.first_sample is True
    state = SimpleNamespace(lam=1.0, lam_history=jnp.zeros((2, 1, 3)), history=0, lam_shifted=7)
    assert multiple.guess(None, state) == 7
    sol = SimpleNamespace(lam0=jnp.ones((1, 3)), nodes=jnp.zeros((1, 0, 6)))
    lam, nodes = single.advance(sol, None, None, None, None, None, 0.01)
    assert lam is sol.lam0 and nodes is sol.nodes  # single shooting: the solution itself


def test_plant_is_rk4_per_agent():
    ctx = _ctx(2)
    state = ro.initial_state(ctx)
    u = jnp.asarray([[1.0, -0.5], [2.0, 0.25]])
    d = jnp.asarray([[0.0, 0.1, 0.0], [0.0, 0.0, -0.2]])
    s_next, w, w_state = ro.plant(ctx.problem, ctx.params, state, u, d)
    model = ctx.problem.model
    for i in range(2):  # the constant disturbance is the drawn w for every agent
        np.testing.assert_array_equal(w[i], ctx.params.w)
        expect = rk4_step(model, ctx.params.s0[i], ctx.params.ts, u[i], ctx.params.w, d[i])
        np.testing.assert_array_equal(s_next[i], expect)
    np.testing.assert_array_equal(w_state, state.w_state)


def _failure(ctx, status, s_next, streak=(0, 0), lam=None):
    state = ro.initial_state(ctx)._replace(fail_streak=jnp.asarray(streak, jnp.int32))
    lam = jnp.zeros((2, 3)) if lam is None else lam
    sol = SimpleNamespace(status=jnp.asarray(status, jnp.int32))
    return ro.detect_failure(ctx.problem, ctx.cps, state, sol, s_next, lam, jnp.zeros((2, 3)))


def test_failure_detection_flags_each_cause_and_nothing_else():
    ctx = _ctx(2, failure={"patience": 3})
    ok = jnp.ones((2, 3))
    fine = _failure(ctx, [CONVERGED, NOT_CONVERGED], ok, streak=(4, 1))
    np.testing.assert_array_equal(fine.cause, 0)
    np.testing.assert_array_equal(fine.fail_streak, [0, 2])  # reset / counted, below patience
    assert bool(fine.alive)
    stalled = _failure(ctx, [CONVERGED, NOT_CONVERGED], ok, streak=(0, 2))
    np.testing.assert_array_equal(stalled.cause, [0, FAILURE_CODES["not_converged"]])
    assert not bool(stalled.alive)
    diverged = _failure(ctx, [DIVERGED, CONVERGED], ok)
    np.testing.assert_array_equal(diverged.cause, [FAILURE_CODES["costate_escape"], 0])
    nan = ok.at[1, 2].set(jnp.nan)
    plant_bad = _failure(ctx, [CONVERGED, CONVERGED], nan)
    np.testing.assert_array_equal(plant_bad.cause, [0, FAILURE_CODES["plant"]])
    big = ok.at[0, 0].set(2 * ctx.problem.failure.state_max)
    beyond = _failure(ctx, [CONVERGED] * 2, big).cause
    np.testing.assert_array_equal(beyond, [FAILURE_CODES["plant"], 0])


def test_a_diverged_saturated_game_is_named_as_such():
    # unbounded game (1/gamma > 0, w_bound inf), guess saturating u1 = -lam2 / (2 R11) > u_max
    problem = Problem(n_agents=2, n_steps=3, solver={"method": "newton"})
    ctx = ro.loop_context(problem, scenario(2, inv_gamma=0.1))
    lam = jnp.asarray([[0.0, -1e4, 0.0], [0.0, 0.0, 0.0]])
    fail = _failure(ctx, [DIVERGED, DIVERGED], jnp.ones((2, 3)), lam=lam)
    np.testing.assert_array_equal(
        fail.cause, [FAILURE_CODES["saturated_game"], FAILURE_CODES["costate_escape"]]
    )


def _riccati_costate(Q, R, P, tp, e0):
    """lam(0) = 2 S(0) e0 for xdot = v, vdot = u (theta = 0): -Sdot = Q + A'S + SA - S B R^-1
    B'S, S(Tp) = P, integrated backwards by scipy to 1e-12."""
    A, B = np.array([[0.0, 1.0], [0.0, 0.0]]), np.array([[0.0], [1.0]])

    def rhs(t, y):
        S = y.reshape(2, 2)
        return -(Q + A.T @ S + S @ A - S @ B @ B.T @ S / R).ravel()

    out = solve_ivp(rhs, (tp, 0.0), P.ravel(), rtol=1e-12, atol=1e-12)
    return 2.0 * out.y[:, -1].reshape(2, 2) @ e0


@pytest.mark.parametrize("segments", [1, 2])
def test_solve_stage_on_a_linear_quadratic_agent(segments):
    # theta = theta_r = 0 keeps lam3 = 0 and u2 = 0: the x-v channel is a double integrator
    # with u1 = u, linear-quadratic and (small error) unsaturated
    problem = Problem(n_agents=1, n_steps=1, solver={"method": "newton", "segments": segments})
    params = scenario(1, master_ref=(5.1, 0.0, 0.0))
    ctx = ro.loop_context(problem, params)

    @jax.jit
    def first_solve(params):
        ctx = ro.loop_context(problem, params)
        state = ro.initial_state(ctx)
        ref = ro.references(problem, params, state.s)
        exo = ro._exogenous(problem, params, state.s)
        return (
            state,
            ref,
            exo,
            ro.solve_sample(ctx, state, ref, exo, ctx.solver.guess(problem, state)),
        )

    state, ref, exo, sol = first_solve(params)
    assert int(sol.status[0]) == CONVERGED
    assert sol.nodes.shape == (1, segments - 1, 6)
    cp = jax.tree.map(lambda a: a[0], ctx.cps)
    F = shooting_residual(
        sol.lam0[0], state.s[0], ref[0], exo.d_pred[0], cp, horizon_steps=20, model=THESIS
    )
    assert float(jnp.max(jnp.abs(F))) <= 1e-8  # tol 1e-10 on G; F rounds apart (~1e-12)
    # lam(0) against the continuous Riccati solution: RK4 at 20 steps is ~1e-6 relative
    Q, R, P = (np.asarray(a[0]) for a in (params.Q, params.R, params.P))
    lam_xv = _riccati_costate(np.diag(Q[:2]), R[0], np.diag(P[:2]), 0.1, np.array([-0.1, 0.0]))
    np.testing.assert_allclose(sol.lam0[0, :2], lam_xv, rtol=1e-5)
    assert float(sol.lam0[0, 2]) == 0.0


def test_only_the_first_broyden_sample_seeds_its_jacobian_by_a_newton_solve():
    """Sample 0 (method broyden): Newton from the cold-start guess, then Broyden from the same
    guess with the inverse Jacobian Newton ended with; sample 1: Broyden from the carried
    Jacobian. Each agent's solve is recomputed by ``solve_shooting`` alone, bit for bit."""
    ctx = _ctx(2, method="broyden")
    states, guesses, refs, sols = jax.jit(partial(_two_samples, ctx.problem))(ctx.params)
    options = ro._solver_options(ctx.problem)
    for i in range(2):
        cp = jax.tree.map(lambda a: a[i], ctx.cps)
        solve = lambda k, M: solve_shooting(
            states[k].s[i], refs[k][i], guesses[k][i], jnp.zeros(3), cp, jac_inv_guess=M,
            **options,
        )  # fmt: skip
        seed = solve(0, None).jac_inv  # Newton alone, from the first guess
        for k, M in ((0, seed), (1, states[1].jac_inv[i])):
            expect = solve(k, M)
            assert int(expect.status) == CONVERGED and int(expect.iterations) > 0
            for name in ("lam0", "u0", "iterations", "jac_inv"):
                np.testing.assert_array_equal(getattr(sols[k], name)[i], getattr(expect, name))


def _two_samples(problem, params):
    """The states before samples 0 and 1, their guesses, references and solutions."""
    ctx = ro.loop_context(problem, params)
    states, guesses, refs, sols = [ro.initial_state(ctx)], [], [], []
    for _ in range(2):
        state = states[-1]
        refs.append(ro.references(problem, params, state.s))
        exo = ro._exogenous(problem, params, state.s)
        guesses.append(ctx.solver.guess(problem, state))
        sols.append(ro.solve_sample(ctx, state, refs[-1], exo, guesses[-1]))
        states.append(ro.sample_step(ctx, state)[0])
    return states[:2], guesses, refs, sols


def test_frozen_scenario_holds_its_state():
    ctx = _ctx(2)
    state = ro.initial_state(ctx)
    nx = 3
    sol = ms.MultipleShootingSolution(
        lam0=jnp.ones((2, nx)), u0=jnp.ones((2, 2)), w0=jnp.zeros((2, 2)),
        residual=jnp.zeros(2), iterations=jnp.zeros(2, jnp.int32),
        status=jnp.asarray([CONVERGED, DIVERGED]), jac_inv=jnp.ones((2, nx, nx)),
        nodes=jnp.zeros((2, 0, 2 * nx)), jacobians=jnp.zeros((2, 0, 2 * nx, 2 * nx)),
    )  # fmt: skip
    ref = ro.references(ctx.problem, ctx.params, state.s)
    exo = ro._exogenous(ctx.problem, ctx.params, state.s)
    u, valid = ro.applied_control(state, sol)
    np.testing.assert_array_equal(u, [[1.0, 1.0], [0.0, 0.0]])  # diverged agent: zero control
    frozen = ro.Failure(jnp.asarray([0, 1]), jnp.zeros(2, jnp.int32), jnp.array(False))
    nxt = ro.next_state(ctx, state, sol, ref, exo, state.s + 1.0, state.w_state, frozen)
    np.testing.assert_array_equal(nxt.s, state.s)
    np.testing.assert_array_equal(nxt.lam, state.lam)
    assert int(nxt.k) == 1 and not bool(nxt.alive)
    log = ro.log_sample(state, sol, ref, exo, u, valid, ctx.params.w, frozen)
    np.testing.assert_array_equal(log.lam, [[1.0] * 3, [0.0] * 3])  # held where invalid
    np.testing.assert_array_equal(log.failed, [0, 1])


def test_a_batch_shares_exactly_the_declared_fields_it_gives_once():
    """One declaration decides which fields the lanes share (``SHAREABLE``): an optional field
    given as one number (a Python number, a numpy scalar, a 0-d array alike); every field with
    the lane axis is batched (a stacked default too), and ``take_lanes`` indexes exactly
    those; a required field given as one number is refused, named."""
    from jaxugv.runtime.chunks import take_lanes
    from jaxugv.sim.problem import SHAREABLE, ScenarioParams, shared_fields

    assert SHAREABLE == ScenarioParams._fields[12:]  # the optional ones
    B = 4
    lanes = stack([scenario(2, w=(0.01 * i, 0.0), inv_gamma=0.1 * i) for i in range(B)])
    params = lanes._replace(
        apf_radius=1.5, apf_intensity=np.float64(2.0), topology_radius=jnp.asarray(3.0),
        w_bar=np.full((B, 2), 0.1), dist_seed=np.arange(B), dist_period=np.full(B, 0.5),
        dist_tau=jnp.asarray(2.0), w_sequence=np.zeros(B),  # a stacked default: per lane
    )  # fmt: skip
    shared = shared_fields(params)
    names = ScenarioParams._fields
    given_once = ["apf_radius", "apf_intensity", "topology_radius", "dist_tau"]
    assert [n for n, s in zip(names, shared) if s] == given_once
    taken = take_lanes(params, np.array([3, 1]))
    for name, s, before, after in zip(names, shared, params, taken):
        if s:
            assert after is before, name
        else:
            np.testing.assert_array_equal(after, np.asarray(before)[[3, 1]], err_msg=name)
    with pytest.raises(ValueError, match="ScenarioParams.u_max = 20.0: a batch gives it per"):
        shared_fields(params._replace(u_max=20.0))  # the saturation of every lane, not shareable
