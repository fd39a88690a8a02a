"""The stages of one closed-loop sample, each a top-level function testable alone (SPEC
§1-§3, §5, §11):

    references -> exogenous terms (topology, APF) -> warm start -> solve -> plant
    -> failure detection -> log -> next loop state

:func:`sample_step` chains them; :func:`initial_state` builds the loop state of ``t = 0`` (the
cold start: continuation in ``Tp``, the Broyden seed). Single or multiple shooting is chosen
once, by :func:`make_solver`, as a :class:`Solver`; :class:`LoopContext` holds what is constant
over a scenario's samples. :mod:`jaxugv.sim.rollout` folds the step over the samples.

Failure handling (SPEC §3): a scenario diverges at the first sample where any agent's solve is
non-finite or its costate exceeds ``lam_max``, where a solve has failed to converge for
``patience`` consecutive samples (a TPBVP without solution, e.g. a min-max game below its
critical gamma), or where the plant state is non-finite or exceeds ``state_max``. From then on
the scenario is frozen (state and costate held, zero control) and every sample is logged
``DIVERGED``, so the lane stays finite and cannot disturb the other lanes of the batch. Isolated
non-converged samples are logged ``NOT_CONVERGED`` and the last iterate's control is applied,
as a real-time NMPC would.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax
from jax.ad_checkpoint import checkpoint_name

from jaxugv._types import CONVERGED, DIVERGED, FAILURE_CODES, NOT_CONVERGED, Array
from jaxugv.formation import neighbors as nb
from jaxugv.formation.apf import ApfParams, RepulsiveField, neighbor_forces
from jaxugv.formation.geometry import pairwise
from jaxugv.formation.shapes import formation_references
from jaxugv.formation.topology import (
    radius_adjacency,
    radius_links,
    star_adjacency,
    star_links,
)
from jaxugv.models.dynamics import rk4_step
from jaxugv.models.model import Model
from jaxugv.ocp import multishoot as ms
from jaxugv.ocp.pmp import (
    ControllerParams,
    implicit_root,
    optimal_control,
    saddle_point,
    solve_shooting,
)
from jaxugv.runtime.sharding import over_agents
from jaxugv.sim import disturbance as dist
from jaxugv.sim.problem import (
    Problem,
    ScenarioParams,
    Trajectory,
    controller_params,
)

SOLVER_OUTPUT = "shooting_solution"  # checkpoint name of the (stopped) solver's results


class _LoopState(NamedTuple):
    s: Array  # [N, nx]
    lam: Array  # [N, nx]
    lam_history: Array  # [2, N, nx] costates at t_{k-2}, t_{k-3} (extrapolated warm start)
    history: Array  # [] how many of lam, lam_history are solutions (0..3)
    jac_inv: Array  # [N, nx, nx] inverse shooting Jacobian carried for Broyden
    fail_streak: Array  # [N] consecutive non-converged samples
    alive: Array  # [] bool
    k: Array  # [] sample index
    w_state: Array  # [N, nw] state of the disturbance process (gauss_markov)
    lam_shifted: Array  # [N, nx] multiple shooting: lam(t_k) guess, the last solution shifted
    nodes: Array  # [N, M-1, 2nx] multiple shooting: interior nodes guess, shifted by Ts
    jacobians: Array  # [N, M, 2nx, 2nx] multiple shooting: segment Jacobians carried (M = 0: none)


_ORDER = {"previous": 0, "linear": 1, "quadratic": 2}  # WARM_STARTS by polynomial order


def warm_start_guess(lam: Array, lam_history: Array, history: Array, problem: Problem) -> Array:
    """Guess of ``lam(t_k)`` by polynomial extrapolation of the last solutions (samples equally
    spaced): ``lam_{k-1}`` (previous), ``2 lam_{k-1} - lam_{k-2}`` (linear), ``3 lam_{k-1} -
    3 lam_{k-2} + lam_{k-3}`` (quadratic). The order drops to what the history holds (the
    initial costate is a guess, not a solution, so it is never extrapolated from).

    The closed loop is smooth in time, so the extrapolation error is ``O(Ts^(order+1))``; with
    the carried Broyden Jacobian this saves residual evaluations over the plain previous-costate
    guess.
    """
    l1, l2 = lam_history[0], lam_history[1]
    order = jnp.minimum(_ORDER[problem.solver.warm_start], jnp.maximum(history - 1, 0))
    return jnp.select(
        [order == 2, order == 1], [3.0 * lam - 3.0 * l1 + l2, 2.0 * lam - l1], default=lam
    )


def _links(problem: Problem, params: ScenarioParams, p: Array) -> Array:
    """APF adjacency ``[N, N]`` at the current positions ``p [N, 2]``."""
    if problem.apf.topology == "radius":
        return radius_adjacency(p, params.topology_radius)
    return jnp.asarray(star_adjacency(problem.n_agents), p.dtype)


def search_radius(problem: Problem, params: ScenarioParams) -> Array:
    """Side ``h`` of the neighbour search's cells: ``max(apf_radius, min_search_radius)`` (the
    APF on), else ``min_search_radius`` (the metrics' closest approach).

    The link radius ``R`` needs no cover (given enough ``cell_capacity`` and no exact ties):
    the APF acts below ``r <= h`` only, and the linked agents closer than ``r`` rank first
    among the ``k`` nearest linked ones. With ``R <= h`` every agent within ``R`` is a
    candidate, so isolation and the repair are exact. With ``R > h`` an agent may have no
    candidate within ``R`` though it has a neighbour there: taken as isolated, it is repaired
    to a candidate at least ``R > r`` away, a link without force (the links then differ from
    the full graph's beyond ``h``; the forces do not)."""
    h = jnp.asarray(problem.apf.min_search_radius, jnp.result_type(float))
    if problem.apf.placement is not None:
        h = jnp.maximum(h, params.apf_radius)
    return h


class Geometry(NamedTuple):
    """Pairs of one sample: ``diff [N, K, 2]``, ``dist [N, K]``, APF ``links [N, K]`` and the
    ``K`` neighbours' ``index [N, K]`` (None: all ``N``, dense; all four None when nothing asks
    for them); with neighbour lists also ``nearest [N]`` and ``overflow [N]`` (logged)."""

    diff: Array | None = None
    dist: Array | None = None
    links: Array | None = None
    index: Array | None = None
    nearest: Array | None = None
    overflow: Array | None = None


def geometry(problem: Problem, params: ScenarioParams, p: Array) -> Geometry:
    """Dense: all pairs (only with the APF on; the metrics form their own). Neighbour-limited
    (``max_neighbors = k``): the cell search (:mod:`jaxugv.formation.neighbors`), the topology's
    links on
    the candidates, then the ``k`` nearest linked ones (SPEC §5-§6 with a cap of ``k``)."""
    apf_on = problem.apf.placement is not None
    if problem.apf.max_neighbors is None:
        if not apf_on:
            return Geometry()
        return Geometry(*pairwise(p), _links(problem, params, p))  # index None: all agents
    h = search_radius(problem, params)
    c = nb.cell_candidates(p, h, problem.apf.cell_capacity)
    found = dict(nearest=nb.nearest_distance(c, h), overflow=c.overflow)
    if not apf_on:
        return Geometry(**found)
    if problem.apf.topology == "radius":
        linked = radius_links(c.index, c.dist, c.valid, params.topology_radius)
    else:
        linked = star_links(c.index) & c.valid
    c, linked = nb.nearest_linked(c, linked, problem.apf.max_neighbors)
    return Geometry(c.diff, c.dist, linked.astype(p.dtype), c.index, **found)


class Exogenous(NamedTuple):
    """The APF terms of a sample (:func:`_exogenous`)."""

    force: Array  # [N, 2] APF force on each agent at t_k (zeros when off)
    d_pred: Array  # [N, nx] exogenous term of the prediction model
    d_plant: Array  # [N, nx] exogenous term of the plant
    fields: RepulsiveField | None  # the neighbours of the ``cost`` placement (else None)
    geometry: Geometry  # :func:`geometry` (its ``nearest`` and ``overflow`` are logged)


def _exogenous(problem: Problem, params: ScenarioParams, s: Array) -> Exogenous:
    """APF force at ``t_k`` and where it enters: ``(force [N, 2], d_prediction [N, nx],
    d_plant [N, nx], fields, geometry)`` (``fields``: the neighbours of the ``cost``
    placement; ``geometry``: :func:`geometry`, whose ``nearest`` and ``overflow`` are logged)."""
    model = problem.model
    zeros = jnp.zeros_like(s)
    p = model.position(s)
    geo = geometry(problem, params, p)
    if problem.apf.placement is None:
        return Exogenous(jnp.zeros((s.shape[0], 2), s.dtype), zeros, zeros, None, geo)
    apf = ApfParams(params.apf_radius, params.apf_intensity)
    force = neighbor_forces(geo.diff, geo.dist, geo.links, apf)
    if problem.apf.placement == "prediction":
        return Exogenous(force, model.apf_push(force), zeros, None, geo)
    if problem.apf.placement == "plant":
        return Exogenous(force, zeros, model.apf_push(force), None, geo)
    n = s.shape[0]
    fields = RepulsiveField(
        points=jnp.broadcast_to(p, (n, *p.shape)) if geo.index is None else p[geo.index],
        mask=geo.links,
        apf=ApfParams(jnp.broadcast_to(apf.radius, (n,)), jnp.broadcast_to(apf.intensity, (n,))),
    )
    return Exogenous(force, zeros, zeros, fields, geo)


def _plant_disturbance(problem: Problem, params: ScenarioParams, k: Array, w_state: Array):
    """``(w [N, nw], next disturbance state)`` held over sample ``k`` (SPEC §4, §12)."""
    n, nw = problem.n_agents, problem.model.nw
    w_const = jnp.broadcast_to(jnp.asarray(params.w), (n, nw))
    if problem.disturbance.kind in ("constant", "per_agent"):
        return w_const, w_state
    if problem.disturbance.kind == "sequence" and jnp.ndim(params.w_sequence) != 3:
        raise ValueError(
            f"w_sequence of shape {jnp.shape(params.w_sequence)}: disturbance='sequence' needs "
            f"values [K, N, nw] = [K, {n}, {nw}] over K equal intervals of the run"
        )
    return dist.sample(
        problem.disturbance.kind,
        k,
        w_state,
        w_const=w_const,
        seed=params.dist_seed,
        w_bar=jnp.broadcast_to(jnp.asarray(params.w_bar, w_const.dtype), (nw,)),
        period=params.dist_period,
        tau=params.dist_tau,
        sequence=params.w_sequence,
        ts=params.ts,
        n_steps=problem.n_steps,
        shared=problem.disturbance.shared,
    )


def _initial_disturbance_state(problem: Problem, params: ScenarioParams, dtype) -> Array:
    n, nw = problem.n_agents, problem.model.nw
    if problem.disturbance.kind != "gauss_markov":
        return jnp.zeros((n, nw), dtype)
    w_bar = jnp.broadcast_to(jnp.asarray(params.w_bar, dtype), (nw,))
    return dist.initial_state(
        problem.disturbance.kind, params.dist_seed, w_bar, n, shared=problem.disturbance.shared
    )


class Solver(NamedTuple):
    """The per-sample TPBVP solver, chosen once from ``problem.solver.segments``
    (:func:`make_solver`).

    Every function is for one agent (the stages ``vmap`` them) except ``guess`` and ``advance``,
    which see all ``N``; all solutions are :class:`jaxugv.ocp.multishoot.MultipleShootingSolution`
    (single shooting's with empty nodes ``[0, 2nx]``, :func:`sol_with_nodes`)."""

    solve: Callable  # (s, r, lam, nodes, jacobians, d, cp, field, jac_inv, active, seed) -> sol
    guess: Callable  # (problem, state) -> lam(t_k) guess [N, nx]
    advance: Callable  # (sol, s, r, d, cps, fields, ts) -> (lam guess, nodes guess) for t_{k+1}
    root: Callable  # (lam0, nodes, s, r, d, cp, field) -> X* (X*[:nx] = lam*), implicit derivative
    # whether the first sample's solve differs: single shooting's Broyden Jacobian seeded by a
    # Newton solve (method "broyden"), multiple shooting's continuation in Tp
    first_sample: bool


def _solver_options(problem: Problem) -> dict:
    """The solve's keyword arguments: the solver options, the failure threshold on ``|lam|``
    and the model."""
    return dict(
        problem.solver.shooting_kwargs, lam_max=problem.failure.lam_max, model=problem.model
    )


def _multiple_shooting_options(problem: Problem) -> dict:
    """Multiple shooting's options (also the cold start's): backtracking always on, at least 8
    halvings (the safeguard is part of the method)."""
    line_search = max(problem.solver.line_search, 8)
    options = dict(_solver_options(problem), segments=problem.solver.segments)
    return dict(options, line_search=line_search, lanes_last=_lanes_last(problem))


def _lanes_last(problem: Problem) -> bool:
    """Batch the integrations lanes last (``solver.lanes_last``; None: where the model allows,
    which the solvers check with the absent APF term)."""
    return problem.solver.lanes_last is not False


def _previous_solution(sol, s, r, d, cps, fields, ts):
    return sol.lam0, sol.nodes


def single_shooting(problem: Problem) -> Solver:
    """:func:`jaxugv.ocp.pmp.solve_shooting`, warm-started by :func:`warm_start_guess` (and the
    carried inverse Jacobian with ``method = "broyden"``)."""
    options = _solver_options(problem)
    lanes_last = _lanes_last(problem)

    def solve(s, r, lam, nodes, jacobians, d, cp, field, jac_inv, active, seed):
        sol = solve_shooting(
            s, r, lam, d, cp, jac_inv_guess=jac_inv, field=field, active=active, seed=seed,
            line_search=problem.solver.line_search, lanes_last=lanes_last,
            lapack=problem.agent_shards == 1, **options,
        )  # fmt: skip
        return sol_with_nodes(sol, nodes, jacobians)

    def root(lam0, nodes, s, r, d, cp, field):
        return implicit_root(
            lam0,
            s,
            r,
            d,
            cp,
            horizon_steps=problem.solver.horizon_steps,
            model=problem.model,
            field=field,
        )

    guess = lambda problem, state: warm_start_guess(
        state.lam, state.lam_history, state.history, problem
    )
    return Solver(solve, guess, _previous_solution, root, problem.solver.method == "broyden")


def multiple_shooting(problem: Problem) -> Solver:
    """:func:`jaxugv.ocp.multishoot.solve_multiple_shooting` (backtracking always on),
    warm-started by the previous solution advanced by ``Ts``
    (:func:`jaxugv.ocp.multishoot.shift_nodes`); with ``method = "broyden"`` a simplified
    Newton on the segment Jacobians carried from the last sample (refreshed where they stop
    contracting), with ``"newton"`` exact Newton steps."""
    options = _multiple_shooting_options(problem)
    model = problem.model
    carried = problem.solver.method == "broyden"
    stages = problem.solver.continuation_stages

    def solve(s, r, lam, nodes, jacobians, d, cp, field, jac_inv, active, seed):
        """``seed``: the first sample, solved by the continuation in ``Tp`` from the nodes of
        :func:`cold_start` (:func:`jaxugv.ocp.multishoot.staged_solve`: one traced solve)."""
        kw = dict(field=field, active=active, jacobians=jacobians if carried else None)
        return ms.staged_solve(
            s, r, lam, d, cp, nodes_guess=nodes, stages=stages, cold=seed, **kw, **options
        )

    def advance(sol, s, r, d, cps, fields, ts):
        shift = partial(ms.shift_nodes, ts=ts, model=model)
        args = map(lax.stop_gradient, (sol.nodes, sol.lam0, s, r, d, cps, fields))
        return jax.vmap(lambda *a: shift(*a[:-1], field=a[-1]))(*args)

    def root(lam0, nodes, s, r, d, cp, field):
        X = ms.pack(lam0, nodes)
        return ms.implicit_root(
            X, s, r, d, cp, segments=problem.solver.segments,
            horizon_steps=problem.solver.horizon_steps, model=model, field=field,
        )  # fmt: skip

    guess = lambda problem, state: state.lam_shifted
    return Solver(solve, guess, advance, root, True)


def make_solver(problem: Problem) -> Solver:
    """:func:`single_shooting` for ``segments == 1``, else :func:`multiple_shooting`."""
    return single_shooting(problem) if problem.solver.segments == 1 else multiple_shooting(problem)


class LoopContext(NamedTuple):
    """Per-scenario constants of the closed loop, built once (:func:`loop_context`)."""

    problem: Problem
    params: ScenarioParams
    cps: ControllerParams  # per agent, leading axis N
    solver: Solver


def loop_context(problem: Problem, params: ScenarioParams) -> LoopContext:
    """Choose ``problem``'s solver and form the agents' controller parameters (``problem``
    checked itself at construction)."""
    return LoopContext(problem, params, controller_params(params), make_solver(problem))


class Failure(NamedTuple):
    """Failure detection of one sample (SPEC §3)."""

    cause: Array  # [N] int: jaxugv.FAILURE_NAMES code of each agent (0: none)
    fail_streak: Array  # [N] consecutive non-converged samples, this one included
    alive: Array  # [] bool: the scenario still runs at t_{k+1}


def references(problem: Problem, params: ScenarioParams, s: Array) -> Array:
    """``r_i(t_k) [N, nx]``: the master's reference and the followers' formation slots."""
    return formation_references(
        s, params.master_ref, params.formation_radius, problem.model, problem.formation.shape
    )


def solve_agents(
    ctx: LoopContext, s, r, lam, nodes, jacobians, d, fields, jac_inv, active=True,
    controller=None, seed=False,
):  # fmt: skip
    """The ``N`` agents' TPBVPs of a sample, one ``vmap`` (split over ``agent_shards``);
    ``seed``: the first sample's solve (:data:`Solver.first_sample`: the Broyden Jacobian from
    a Newton solve first, or multiple shooting's continuation in ``Tp``)."""
    controller = ctx.cps if controller is None else controller
    per_agent = (s, r, lam, nodes, jacobians, d, controller, fields, jac_inv)
    seeds = () if seed is False else (jnp.asarray(seed),)  # a static False traces no phase loop

    def every(args, shared):
        active, *traced_seed = shared  # the outer seed, as this shard's argument (if any)
        solve = partial(ctx.solver.solve, active=active, seed=(*traced_seed, False)[0])
        return jax.vmap(solve)(*args)

    return over_agents(every, ctx.problem.agent_shards)(per_agent, (jnp.asarray(active), *seeds))


def _seed(ctx: LoopContext, state: _LoopState):
    """Whether this sample is solved as the first one (the Broyden seed, or multiple shooting's
    continuation): the first one, under ``Solver.first_sample`` (the carried ``jac_inv`` is
    then a placeholder)."""
    return state.k == 0 if ctx.solver.first_sample else False


def _implicit_solve(ctx: LoopContext, state: _LoopState, ref, exo: Exogenous, lam_guess, jac_inv):
    """The solve on stopped inputs, its costate re-attached by the implicit function theorem,
    ``dlam*/dtheta = -(dF/dlam)^-1 dF/dtheta`` (``Solver.root``); an unconverged sample passes
    no derivative (not a root)."""
    sg, model = lax.stop_gradient, ctx.problem.model
    carried = (state.nodes, state.jacobians)
    inputs = map(sg, (state.s, ref, lam_guess, *carried, exo.d_pred, exo.fields, jac_inv))
    sol = solve_agents(ctx, *inputs, state.alive, sg(ctx.cps), _seed(ctx, state))
    # saved for the backward pass, so its rematerialisation never re-runs the solver
    sol = jax.tree.map(lambda a: checkpoint_name(a, SOLVER_OUTPUT), sol)
    X_star = jax.vmap(ctx.solver.root)(
        sol.lam0, sol.nodes, state.s, ref, exo.d_pred, ctx.cps, exo.fields
    )
    lam_star = checkpoint_name(X_star[:, : model.nx], SOLVER_OUTPUT)
    converged = (sol.status == CONVERGED)[:, None]
    lam_star = jnp.where(converged, lam_star, lax.stop_gradient(lam_star))
    u_star, w_star = jax.vmap(partial(saddle_point, model=model))(
        state.s, lam_star, exo.d_pred, ctx.cps
    )
    return sol._replace(lam0=lam_star, u0=u_star, w0=w_star)


def solve_sample(
    ctx: LoopContext,
    state: _LoopState,
    ref: Array,
    exo: Exogenous,
    lam_guess: Array,
    differentiable: bool = False,
) -> ms.MultipleShootingSolution:
    """Solve every agent's TPBVP at ``t_k`` from ``lam_guess`` (and ``state.nodes``,
    ``state.jac_inv`` for Broyden). ``differentiable``: :func:`_implicit_solve`."""
    jac_inv = state.jac_inv if ctx.problem.solver.method == "broyden" else None
    if differentiable:
        return _implicit_solve(ctx, state, ref, exo, lam_guess, jac_inv)
    carried = (state.nodes, state.jacobians)
    args = (state.s, ref, lam_guess, *carried, exo.d_pred, exo.fields, jac_inv)
    return solve_agents(ctx, *args, state.alive, seed=_seed(ctx, state))


def applied_control(state: _LoopState, sol) -> tuple[Array, Array]:
    """``(u [N, nu], valid [N, 1])``: ``u*(t_k)`` where the scenario runs and the solve did not
    diverge, else zero (a frozen lane)."""
    valid = (state.alive & (sol.status != DIVERGED))[:, None]
    return jnp.where(valid, sol.u0, 0.0), valid


def plant(problem: Problem, params: ScenarioParams, state: _LoopState, u: Array, d: Array):
    """``(s(t_{k+1}), w, next disturbance state)``: one RK4 step of ``Ts`` of the true model,
    ``s' = f(s, u, w, d)`` with ``u`` held and the plant disturbance ``w`` of sample ``k``."""
    w, w_state = _plant_disturbance(problem, params, state.k, state.w_state)
    step = lambda s, u, w, d: rk4_step(problem.model, s, params.ts, u, w, d)
    return jax.vmap(step)(state.s, u, w, d), w, w_state


def _saturated(model: Model, cps: ControllerParams, s: Array, lam: Array, d: Array) -> Array:
    """[N] whether a control component of ``u*(s, lam)`` sits at its bound."""
    u = jax.vmap(partial(optimal_control, model=model))(s, lam, d, cps)
    return jnp.any(jnp.abs(u) >= cps.u_max[:, None] * (1.0 - 1e-9), axis=-1)


def detect_failure(
    problem: Problem, cps: ControllerParams, state: _LoopState, sol, s_next, lam_guess, d_pred
) -> Failure:
    """:func:`failure_cause` of every agent: the solve diverged, ``patience`` samples in a row
    unconverged, or ``s(t_{k+1})`` non-finite or beyond ``state_max``; the scenario stays alive
    while no agent has a cause."""
    fail_streak = jnp.where(sol.status == NOT_CONVERGED, state.fail_streak + 1, 0)
    plant_bad = ~jnp.all(jnp.isfinite(s_next), axis=-1) | (
        jnp.max(jnp.abs(s_next), axis=-1) > problem.failure.state_max
    )
    saturated = _unbounded_game(cps) & _saturated(problem.model, cps, state.s, lam_guess, d_pred)
    cause = failure_cause(
        sol.status == DIVERGED,
        fail_streak >= problem.failure.patience,
        plant_bad,
        saturated_game=saturated,
    )
    return Failure(cause, fail_streak, state.alive & ~jnp.any(cause != 0))


def log_sample(state: _LoopState, sol, ref, exo: Exogenous, u, valid, w, fail: Failure):
    """The :class:`Trajectory` entry of ``t_k`` (a frozen lane logs ``DIVERGED``, finite)."""
    return Trajectory(
        s=state.s,
        u=u,
        ref=ref,
        lam=jnp.where(valid, sol.lam0, state.lam),
        w_star=jnp.where(valid, sol.w0, 0.0),
        iterations=sol.iterations,
        residual=jnp.where(jnp.isfinite(sol.residual), sol.residual, jnp.inf),
        status=jnp.where(state.alive, sol.status, DIVERGED),
        apf_force=exo.force,
        failed=jnp.where(state.alive, fail.cause, 0),
        w=w,
        nearest=exo.geometry.nearest,
        overflow=exo.geometry.overflow,
    )


def next_state(
    ctx: LoopContext, state: _LoopState, sol, ref, exo: Exogenous, s_next, w_state, fail: Failure
) -> _LoopState:
    """The carry of ``t_{k+1}``: the new state, costate history and guesses where the scenario
    stays alive, the old ones held where it froze."""
    lam_shifted, nodes = ctx.solver.advance(
        sol, state.s, ref, exo.d_pred, ctx.cps, exo.fields, ctx.params.ts
    )
    keep = lambda new, old: jnp.where(fail.alive, new, old)
    return _LoopState(
        s=keep(s_next, state.s),
        lam=keep(sol.lam0, state.lam),
        lam_history=jnp.stack([state.lam, state.lam_history[0]]),
        history=jnp.minimum(state.history + 1, 3),
        jac_inv=keep(sol.jac_inv, state.jac_inv),
        fail_streak=fail.fail_streak,
        alive=fail.alive,
        k=state.k + 1,
        w_state=w_state,
        lam_shifted=keep(lam_shifted, state.lam_shifted),
        nodes=keep(nodes, state.nodes),
        jacobians=keep(sol.jacobians, state.jacobians),
    )


def sample_step(ctx: LoopContext, state: _LoopState, differentiable: bool = False):
    """One sample ``t_k -> t_{k+1}``: ``(next state, Trajectory entry)``."""
    problem, params = ctx.problem, ctx.params
    ref = references(problem, params, state.s)
    exo = _exogenous(problem, params, state.s)
    lam_guess = ctx.solver.guess(problem, state)
    sol = solve_sample(ctx, state, ref, exo, lam_guess, differentiable)
    u, valid = applied_control(state, sol)
    s_next, w, w_state = plant(problem, params, state, u, exo.d_plant)
    fail = detect_failure(problem, ctx.cps, state, sol, s_next, lam_guess, exo.d_pred)
    log = log_sample(state, sol, ref, exo, u, valid, w, fail)
    return next_state(ctx, state, sol, ref, exo, s_next, w_state, fail), log


def cold_start(ctx: LoopContext, ref: Array, exo: Exogenous, lam: Array, nodes: Array, jacobians):
    """``(lam0, nodes, jacobians)`` the first sample starts from. Multiple shooting: ``lam``,
    the nodes of its integration over ``Tp / stages`` (:func:`jaxugv.ocp.multishoot.
    continuation_nodes`), no Jacobians known; its solve then runs the continuation in ``Tp``
    (:func:`_seed`). Single shooting: ``lam`` itself, the thesis' cold start, or with
    ``problem.solver.continuation_stages > 1`` that continuation's root."""
    problem = ctx.problem
    stages = problem.solver.continuation_stages
    if problem.solver.segments > 1:
        start = partial(
            ms.continuation_nodes, stages=stages, segments=problem.solver.segments,
            horizon_steps=problem.solver.horizon_steps, model=problem.model,
        )  # fmt: skip
        first_nodes = jax.vmap(lambda s, l, r, d, cp, f: start(s, l, r, d, cp, field=f))(
            ctx.params.s0, lam, ref, exo.d_pred, ctx.cps, exo.fields
        )
        return lam, lax.stop_gradient(first_nodes), jacobians
    if stages == 1:
        return lam, nodes, jacobians
    cold = partial(ms.continuation_solve, tp_steps=stages, **_multiple_shooting_options(problem))
    first = jax.vmap(lambda s, r, l, d, cp, f: cold(s, r, d, cp, lam_guess=l, field=f))(
        ctx.params.s0, ref, lam, exo.d_pred, ctx.cps, exo.fields
    )
    return lax.stop_gradient(first.lam0), nodes, jacobians


def initial_state(ctx: LoopContext, lam_init: Array | None = None) -> _LoopState:
    """The carry of ``t_0``: :func:`cold_start` from ``lam_init`` (zeros by default). With
    ``Solver.first_sample`` the first sample computes its Broyden Jacobian, or multiple
    shooting's continuation (:func:`_seed`)."""
    problem, params = ctx.problem, ctx.params
    s0 = params.s0
    nx = s0.shape[-1]
    lam0 = jnp.zeros_like(s0) if lam_init is None else lam_init
    segments = problem.solver.segments
    nodes0 = jnp.zeros((*s0.shape[:-1], segments - 1, 2 * nx), s0.dtype)
    carried = segments if segments > 1 else 0  # single shooting carries no segment Jacobians
    jacobians0 = jnp.zeros((*s0.shape[:-1], carried, 2 * nx, 2 * nx), s0.dtype)
    ref0 = references(problem, params, s0)
    exo0 = _exogenous(problem, params, s0)
    lam0, nodes0, jacobians0 = cold_start(ctx, ref0, exo0, lam0, nodes0, jacobians0)
    jac_inv0 = jnp.zeros((*s0.shape, nx), s0.dtype)
    return _LoopState(
        s=s0,
        lam=lam0,
        lam_history=jnp.stack([lam0, lam0]),
        history=jnp.int32(0),  # lam0 is a guess, not a solution
        jac_inv=jac_inv0,
        fail_streak=jnp.zeros(s0.shape[0], jnp.int32),
        alive=jnp.array(True),
        k=jnp.int32(0),
        w_state=_initial_disturbance_state(problem, params, s0.dtype),
        lam_shifted=lam0,
        nodes=nodes0,
        jacobians=jacobians0,
    )


def _unbounded_game(cps: ControllerParams) -> Array:
    """[N] whether the agent plays a min-max game whose disturbance player is unbounded."""
    return (cps.inv_gamma > 0) & jnp.any(jnp.isinf(cps.w_bound), axis=-1)


def failure_cause(diverged, stalled, plant_bad, *, saturated_game) -> Array:
    """Per-agent failure code (:data:`jaxugv.FAILURE_NAMES`, 0: none) of one sample: the solve
    ``diverged`` (costate escape), ``stalled`` (``patience`` samples unconverged), the plant
    state is bad; a solver failure of an agent with ``saturated_game`` is named as such."""
    solver = diverged | stalled
    return jnp.select(
        [solver & saturated_game, diverged, stalled, plant_bad],
        [FAILURE_CODES[c] for c in ("saturated_game", "costate_escape", "not_converged", "plant")],
        0,
    ).astype(jnp.int32)


def sol_with_nodes(sol, nodes: Array, jacobians: Array) -> ms.MultipleShootingSolution:
    """A single-shooting solution as a multiple-shooting one (its empty ``[0, 2nx]`` nodes and
    ``[0, 2nx, 2nx]`` segment Jacobians)."""
    return ms.MultipleShootingSolution(*sol, nodes=nodes, jacobians=jacobians)
