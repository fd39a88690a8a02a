"""Gradients through the closed loop: implicit shooting, checkpointed scan, tuning objective.

**Implicit costate.** At every sample the shooting solve returns ``lam*`` with
``F(lam*; theta) = 0`` (``F`` the boundary residual of :func:`jaxugv.ocp.pmp.shooting_residual`,
``theta`` = state, reference, APF push and controller weights). By the implicit function theorem

    dlam*/dtheta = -(dF/dlam)^-1 dF/dtheta,

which :func:`jaxugv.ocp.pmp.implicit_root` applies (``jax.lax.custom_root``) with the 3x3 Jacobian
from
forward-mode autodiff; the Newton/Broyden iterations themselves are never differentiated (their
inputs are stopped, see :func:`jaxugv.sim.rollout.closed_loop` with ``differentiable=True``). A
sample whose solve did not converge is not a root, so its costate passes no derivative (held
constant there) rather than an invalid one.

**Objective** (per scenario, i.e. per disturbance seed; :class:`Objective`):

    J = 1/N sum_i [ Ts sum_k (r_ik - s_ik)' W (r_ik - s_ik)             tracking
                  + c Ts sum_k sqrt(u1_ik^2 + eps^2)                   consumption (smooth |u1|)
                  + b Ts sum_k sum_{j != i} relu(d_safe - d_ijk)^2 ]    safety

with a fixed evaluation weight ``W`` (the thesis' Q by default: the tuned Q must not change what
is measured). The scan over samples is ``jax.checkpoint``-ed per sample, keeping only the loop
carry and the solved costates: memory is ``O(T N)`` numbers, the backward pass recomputes one
sample at a time but never re-runs the iterative solve.

**Diverged lanes.** A lane that froze (any sample ``DIVERGED``) or whose gradient is not finite
gets weight zero in the batch mean and is reported in ``excluded``; its gradient is replaced by
zeros, never NaN.
"""

from __future__ import annotations

from functools import lru_cache
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

from jaxugv._types import DIVERGED, Array
from jaxugv.formation.geometry import distances_to_others
from jaxugv.models.model import Model
from jaxugv.runtime import exported
from jaxugv.sim.problem import Problem, ScenarioParams
from jaxugv.sim.rollout import fold_samples


class Weights(NamedTuple):
    """Tunable parameters: log-diagonals ``[nx]``/``[nu]`` (shared) or ``[N, nx]``/``[N, nu]``
    (per agent), ``1/gamma`` and the APF intensity ``m``."""

    log_Q: Array
    log_R: Array
    log_P: Array
    inv_gamma: Array
    apf_intensity: Array


def weights_of(params: ScenarioParams, per_agent: bool = False) -> Weights:
    """The :class:`Weights` of one scenario (shared: the master's weights)."""
    pick = (lambda a: a) if per_agent else (lambda a: a[0])
    return Weights(
        log_Q=jnp.log(pick(jnp.asarray(params.Q))),
        log_R=jnp.log(pick(jnp.asarray(params.R))),
        log_P=jnp.log(pick(jnp.asarray(params.P))),
        inv_gamma=jnp.asarray(params.inv_gamma, jnp.float64),
        apf_intensity=jnp.asarray(params.apf_intensity, jnp.float64),
    )


def with_weights(params: ScenarioParams, weights: Weights) -> ScenarioParams:
    """``params`` with ``Q, R, P = exp(log_*)`` (broadcast to every agent), 1/gamma and m."""
    n = params.s0.shape[0]
    per_agent = lambda log_w: jnp.broadcast_to(jnp.exp(log_w), (n, log_w.shape[-1]))
    return params._replace(
        Q=per_agent(weights.log_Q),
        R=per_agent(weights.log_R),
        P=per_agent(weights.log_P),
        inv_gamma=weights.inv_gamma,
        apf_intensity=weights.apf_intensity,
    )


class Objective(NamedTuple):
    """Closed-loop objective of :mod:`jaxugv.analysis.gradients` (see the module docstring)."""

    state_weight: tuple | None = None  # W, fixed; None: the model's default Q (thesis: its Q)
    consumption_weight: float = 0.0  # c
    safety_weight: float = 0.0  # b
    safety_radius: float = 0.5  # d_safe
    smooth_abs: float = 1e-3  # eps of the smooth |u1|


def tracking_rate(log, W) -> Array:
    """``(r - s)' W (r - s)`` per agent ``[N]`` of one sample's log (``W`` the diagonal)."""
    e = log.ref - log.s
    return jnp.sum(jnp.asarray(W)[None] * e * e, axis=-1)


def _sample_cost(objective: Objective, log, ts, model: Model) -> Array:
    """Per-agent cost rate of one sample ``[N]``."""
    W = model.Q if objective.state_weight is None else objective.state_weight
    tracking = tracking_rate(log, W)
    u_c = log.u[:, model.consumption_control]
    consumption = jnp.sqrt(u_c**2 + objective.smooth_abs**2)
    n = log.s.shape[0]
    cost = tracking + objective.consumption_weight * consumption
    if n > 1 and objective.safety_weight:
        # zero-safe distances (jaxugv.formation.geometry): a NaN derivative at the diagonal would
        # poison
        # the gradient even where masked
        dist = distances_to_others(model.position(log.s))
        short = jax.nn.relu(objective.safety_radius - dist)
        cost = cost + objective.safety_weight * jnp.sum(short**2, axis=-1)
    return ts * cost


def fold_closed_loop(
    problem: Problem,
    params: ScenarioParams,
    update,
    carry0,
    *,
    differentiable: bool = True,
    record=None,
):
    """Fold every sample's log of one scenario's closed loop into a carry:
    ``carry_{k+1} = update(carry_k, log_k)`` over the ``T = n_steps + 1`` samples.

    Returns ``(carry_T, diverged)`` (whether any sample was ``DIVERGED``), and with ``record``
    also ``record(log_k)`` stacked over the samples (:func:`jaxugv.sim.rollout.fold_samples`).
    ``differentiable``: the implicit-function loop, each sample ``jax.checkpoint``-ed keeping
    only the carry and the solved costates (see the module docstring); otherwise the plain loop
    (the same values, to rounding, at a fraction of the cost, with nothing to differentiate).
    """
    update_all = lambda carry, log: (
        update(carry[0], log),
        carry[1] | jnp.any(log.status == DIVERGED),
    )
    (acc, diverged), kept = fold_samples(
        problem, params, update_all, (carry0, jnp.array(False)), record=record,
        differentiable=differentiable,
    )  # fmt: skip
    return (acc, diverged) if record is None else (acc, diverged, kept)


def scenario_objective(
    problem: Problem, params: ScenarioParams, objective: Objective = Objective()
) -> tuple[Array, Array]:
    """``(J, diverged)`` of one scenario: the objective and whether any sample diverged."""
    update = lambda total, log: total + _sample_cost(objective, log, params.ts, problem.model)
    zero = jnp.zeros(problem.n_agents, params.s0.dtype)
    total, diverged = fold_closed_loop(problem, params, update, zero)
    return jnp.mean(total), diverged


class GradientResult(NamedTuple):
    value: Array  # [] mean objective over the lanes kept
    grad: Weights  # gradient of ``value`` (zeros where nothing was kept)
    lane_values: Array  # [S] objective per lane (nan where excluded)
    excluded: Array  # [S] bool: lane diverged or its gradient was not finite


exported.serializable(Weights, GradientResult)  # the exported gradient program's trees


def batch_objective_and_grad(
    problem: Problem,
    weights: Weights,
    params: ScenarioParams,
    objective: Objective = Objective(),
) -> GradientResult:
    """Mean objective over the lanes (leading axis ``S`` of ``params``, e.g. seeds) and its
    gradient with respect to ``weights``; diverged lanes are excluded and reported."""

    def lane(p):
        (value, diverged), grad = jax.value_and_grad(
            lambda w: scenario_objective(problem, with_weights(p, w), objective), has_aux=True
        )(weights)
        finite = jnp.isfinite(value) & jnp.all(
            jnp.stack([jnp.all(jnp.isfinite(g)) for g in jax.tree.leaves(grad)])
        )
        return value, grad, diverged | ~finite

    values, grads, excluded = jax.vmap(lane)(params)
    keep = ~excluded
    n_kept = jnp.sum(keep)
    scale = jnp.where(n_kept > 0, 1.0 / jnp.maximum(n_kept, 1), 0.0)
    value = jnp.sum(jnp.where(keep, values, 0.0)) * scale
    mask = lambda g: jnp.where(keep.reshape((-1,) + (1,) * (g.ndim - 1)), g, 0.0)
    grad = jax.tree.map(lambda g: jnp.sum(mask(g), axis=0) * scale, grads)
    value = jnp.where(n_kept > 0, value, jnp.nan)
    return GradientResult(value, grad, jnp.where(keep, values, jnp.nan), excluded)


def batch_objective(
    problem: Problem,
    weights: Weights,
    params: ScenarioParams,
    objective: Objective = Objective(),
) -> tuple[Array, Array]:
    """Forward pass only: ``(mean objective over non-diverged lanes, excluded [S])``."""
    values, diverged = jax.vmap(
        lambda p: scenario_objective(problem, with_weights(p, weights), objective)
    )(params)
    excluded = diverged | ~jnp.isfinite(values)
    keep = ~excluded
    mean = jnp.sum(jnp.where(keep, values, 0.0)) / jnp.maximum(jnp.sum(keep), 1)
    return jnp.where(jnp.any(keep), mean, jnp.nan), excluded


@lru_cache(maxsize=16)
def value_and_grad_program(problem: Problem, objective: Objective = Objective()):
    """``(weights, params) -> GradientResult``: :func:`batch_objective_and_grad` jitted, and
    exported when the process has a compilation cache (a warm run skips tracing,
    :func:`jaxugv.runtime.exported.program`)."""
    fn = jax.jit(lambda w, p: batch_objective_and_grad(problem, w, p, objective))
    static = {"function": f"{__name__}.value_and_grad_program", "problem": problem,
              "objective": objective}  # fmt: skip
    return exported.program(fn, static)


def finite_difference_check(
    problem: Problem,
    weights: Weights,
    params: ScenarioParams,
    objective: Objective = Objective(),
    eps: float = 1e-5,
    directions: int = 3,
    seed: int = 0,
    value_and_grad=None,
) -> dict:
    """Directional derivatives: ``g . v`` against central differences ``(J(w + eps v) -
    J(w - eps v)) / 2 eps`` along ``directions`` random unit vectors ``v`` over every weight.

    ``value_and_grad(w) -> GradientResult`` (default: :func:`value_and_grad_program` on
    ``params``) gives both the gradient and the values, so the check compiles one function
    (pass an already compiled one to compile none).
    Returns ``{"rel_err": max over directions of |g.v - fd| / max(|fd|, tiny), "pairs": ...}``.
    """
    if value_and_grad is None:
        program = value_and_grad_program(problem, objective)
        value_and_grad = lambda w: program(w, params)
    g = value_and_grad(weights).grad
    f = lambda w: value_and_grad(w).value
    flat, unravel = ravel_pytree(weights)
    g_flat, _ = ravel_pytree(g)
    rng = jax.random.PRNGKey(seed)
    pairs = []
    for v in jax.random.normal(rng, (directions, flat.size), flat.dtype):
        v = v / jnp.linalg.norm(v)
        fd = (f(unravel(flat + eps * v)) - f(unravel(flat - eps * v))) / (2 * eps)
        pairs.append((float(g_flat @ v), float(fd)))
    rel = max(abs(a - b) / max(abs(b), 1e-300) for a, b in pairs)
    return {"rel_err": rel, "pairs": pairs}
