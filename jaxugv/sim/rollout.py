"""Closed-loop receding-horizon simulation: one ``lax.scan`` over samples (SPEC §1-§2, §5).

At every sample ``t_k`` all ``N`` agents of a scenario are solved as one ``vmap`` batch (the
followers' references come from the master's current state), the first optimal control is
applied to the plant for one sample ``Ts`` (zero-order hold, one RK4 step, true disturbance),
and the costate warm-starts the next solve: the stages of :mod:`jaxugv.sim.stages`, on the data
of :mod:`jaxugv.sim.problem`. :func:`simulate` is written for one scenario; batch it with
``jax.vmap(simulate, in_axes=(None, 0))`` over stacked :class:`ScenarioParams` (see
:func:`simulate_batch`). Only :class:`Problem` is static: new values never recompile. How a
diverging scenario is frozen: :mod:`jaxugv.sim.stages`.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
from jax import lax

from jaxugv._types import Array
from jaxugv.sim.problem import Problem, ScenarioParams, Trajectory, shared_fields
from jaxugv.sim.stages import (
    initial_state,
    loop_context,
    sample_step,
)


def closed_loop(
    problem: Problem,
    params: ScenarioParams,
    lam_init: Array | None = None,
    differentiable: bool = False,
):
    """The closed loop of one scenario as ``(step, init)`` for ``lax.scan``.

    ``step(state, _) -> (state, log)`` advances one sample (:func:`sample_step`: references ->
    exogenous terms -> warm start -> solve -> plant -> failure -> log) and returns its
    :class:`Trajectory` entry (fields without the time axis); :func:`simulate` stacks the logs,
    :func:`jaxugv.sim.online.simulate_metrics` folds them into running metrics instead.
    ``init`` is :func:`initial_state`.

    The per-sample solver (:func:`make_solver`): single shooting (warm-started by extrapolated
    costates) for ``problem.segments == 1``; multiple shooting otherwise, warm-started by the
    previous solution shifted by ``Ts``, with exact Newton steps (``method`` applies to single
    shooting only) and backtracking always on. The first solve starts from the continuation in
    ``Tp`` of :func:`continuation_stages` (1 stage: none).

    ``differentiable``: the iterative solve runs on stopped gradients and the costate is then
    re-attached by the implicit function theorem at the solution (:func:`jaxugv.ocp.pmp.
    implicit_root`, or :func:`jaxugv.ocp.multishoot.implicit_root` on the whole multiple-shooting
    root), so ``jax.grad`` flows through ``lam*(s, r, d, params)`` and ``u*`` without
    differentiating the Newton/Broyden iterations. At a sample whose solve did not converge the
    theorem does not apply: its costate is held constant for the derivative.
    """
    ctx = loop_context(problem, params)
    step = lambda state, _: sample_step(ctx, state, differentiable)
    return step, initial_state(ctx, lam_init)


def simulate(problem: Problem, params: ScenarioParams, lam_init: Array | None = None) -> Trajectory:
    """Run the receding-horizon closed loop of one scenario for ``problem.n_steps`` samples."""
    step, init = closed_loop(problem, params, lam_init)
    _, traj = lax.scan(step, init, None, length=problem.n_steps + 1)
    return traj


def reformation_tolerance_met(traj: Trajectory, tol: float = 0.02) -> Array:
    """Whether every error component of every agent is below ``tol`` at the end (thesis 3.2.1)."""
    return jnp.all(jnp.abs(traj.ref[-1] - traj.s[-1]) < tol)


def restart_params(params: ScenarioParams, traj: Trajectory, master_ref: Array) -> ScenarioParams:
    """Re-formation (SPEC §5): restart from the final states towards a new master reference.

    Costates restart from zero (the default of :func:`simulate`), as in the thesis.
    """
    return params._replace(s0=traj.s[-1], master_ref=jnp.asarray(master_ref, traj.s.dtype))


@partial(jax.jit, static_argnums=(0, 2))
def _simulate_batch(problem: Problem, params: ScenarioParams, shared: tuple[bool, ...]):
    axes = ScenarioParams(*(None if is_shared else 0 for is_shared in shared))
    return jax.vmap(simulate, in_axes=(None, axes))(problem, params)


def simulate_batch(problem: Problem, params: ScenarioParams) -> Trajectory:
    """``jit(vmap(simulate))`` over the leading axis ``B`` of the array fields of ``params``.

    Fields given as single numbers (e.g. the APF defaults) are shared by every lane
    (:func:`jaxugv.sim.problem.shared_fields`).
    """
    return _simulate_batch(problem, params, shared_fields(params))
