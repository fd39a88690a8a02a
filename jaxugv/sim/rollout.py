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

from collections.abc import Callable
from functools import partial

import jax
import jax.numpy as jnp
from jax import lax

from jaxugv._types import Array
from jaxugv.sim.problem import Problem, ScenarioParams, Trajectory, shared_fields
from jaxugv.sim.reporting import after_sample
from jaxugv.sim.stages import SOLVER_OUTPUT, initial_state, loop_context, sample_step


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
    costates) for ``problem.solver.segments == 1``; multiple shooting otherwise, warm-started by the
    previous solution shifted by ``Ts``, with backtracking always on (``method = "broyden"``:
    the last sample's segment Jacobians carried, a simplified Newton; ``"newton"``: exact).
    The first solve starts from the continuation in ``Tp`` of
    ``problem.solver.continuation_stages`` (1 stage: none).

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


def fold_samples(
    problem: Problem,
    params: ScenarioParams,
    update: Callable | None = None,
    acc0=None,
    *,
    record: Callable | None = None,
    every: int = 1,
    differentiable: bool = False,
    lam_init: Array | None = None,
    report_every: int = 0,
):
    """The one fold over the ``T = n_steps + 1`` samples of a scenario's closed loop, which the
    recording (:func:`simulate`), the metrics-only (:func:`jaxugv.sim.online.simulate_metrics`)
    and the differentiable loop (:func:`jaxugv.analysis.gradients.fold_closed_loop`) share:

        acc_{k+1} = update(acc_k, log_k),   kept = [record(log_k) for k = 0, every, 2 every, ...]

    Returns ``(acc_T, kept)`` (``kept`` None without ``record``). Memory is ``O(T / every)``:
    with ``every > 1`` the samples run in groups of ``every`` (a remainder group when it does
    not divide ``T``) keeping the first log of each. ``differentiable``: the loop of
    :func:`closed_loop` ``(differentiable=True)``, each sample ``jax.checkpoint``-ed keeping only
    the carry and the solver's outputs (:data:`jaxugv.sim.stages.SOLVER_OUTPUT`), so the
    backward pass never re-runs a solve. ``report_every = K > 0``: the samples done are reported
    after every ``K``-th (:mod:`jaxugv.sim.reporting`; the results are unchanged).
    """
    if isinstance(every, bool) or not isinstance(every, int) or every < 1:
        raise ValueError(f"every = {every!r}: must be an integer >= 1")
    step, init = closed_loop(problem, params, lam_init, differentiable)

    def fold(carry, _):
        state, acc = carry[:2]
        state, log = step(state, None)
        acc = acc if update is None else update(acc, log)
        if report_every:
            return (state, acc, after_sample(carry[2], report_every)), _kept(record, log)
        return (state, acc), _kept(record, log)

    if differentiable:
        policy = jax.checkpoint_policies.save_only_these_names(SOLVER_OUTPUT)
        fold = jax.checkpoint(fold, policy=policy)
    n_samples = problem.n_steps + 1
    carry = (init, acc0, jnp.int32(0)) if report_every else (init, acc0)
    if record is None or every == 1:
        carry, kept = lax.scan(fold, carry, None, length=n_samples)
    else:
        carry, kept = _grouped_scan(fold, carry, n_samples, every)
    return carry[1], kept


def _kept(record: Callable | None, log):
    return None if record is None else record(log)


def _grouped_scan(fold, carry, n_samples: int, every: int):
    """``lax.scan`` of ``fold`` over ``n_samples`` keeping the output of every ``every``-th."""
    no_output = lambda c, x: (fold(c, x)[0], None)

    def group(length):
        def run(carry, _):
            carry, first = fold(carry, None)
            carry, _ = lax.scan(no_output, carry, None, length=length - 1)
            return carry, first

        return run

    n_groups, rest = divmod(n_samples, every)
    carry, kept = lax.scan(group(every), carry, None, length=n_groups)
    if rest:
        carry, last = group(rest)(carry, None)
        kept = jax.tree.map(lambda a, b: jnp.concatenate([a, b[None]]), kept, last)
    return carry, kept


def simulate(problem: Problem, params: ScenarioParams, lam_init: Array | None = None) -> Trajectory:
    """Run the receding-horizon closed loop of one scenario for ``problem.n_steps`` samples."""
    return fold_samples(problem, params, record=lambda log: log, lam_init=lam_init)[1]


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
