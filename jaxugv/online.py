"""Metrics accumulated inside the scan: the metrics-only mode (no trajectory is stored).

:func:`simulate_metrics` runs the same closed loop as :func:`jaxugv.simulate` but folds every
sample into a :class:`RunningMetrics` carry, so memory is ``O(N)`` per scenario instead of
``O(T N)``; :func:`finalize` turns the carry into the dict of :func:`jaxugv.summarise` (same
keys, same definitions, SPEC §7). Running quantities: the sum and end points of ``|u1|`` (the
unit-spaced trapezoid), minima / maxima of distances, counts, and per-component saturation
streaks (the "pinned at saturation over the last ``tail`` samples" test).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from jaxugv._types import DIVERGED, Array
from jaxugv.metrics import _distances_to_others, master_distance
from jaxugv.rollout import Problem, ScenarioParams, Trajectory, closed_loop


class RunningMetrics(NamedTuple):
    """Carry of the online metrics of one scenario (arrays ``[N]`` unless noted)."""

    count: Array  # [] samples seen
    abs_u1_sum: Array
    abs_u1_first: Array
    abs_u1_last: Array
    min_distance: Array
    close_samples: Array
    master_max: Array
    master_min: Array
    iters_max: Array
    iters_sum: Array
    residual_max: Array
    status_max: Array
    sat_streak: Array  # [N, nu] consecutive samples at saturation, per control component
    err_last: Array  # [N, 3] r - s at the latest sample


def init(n_agents: int, nu: int = 2, dtype=jnp.float64) -> RunningMetrics:
    """Empty carry for ``n_agents`` agents."""
    z = jnp.zeros(n_agents, dtype)
    zi = jnp.zeros(n_agents, jnp.int32)
    inf = jnp.full(n_agents, jnp.inf, dtype)
    return RunningMetrics(
        count=jnp.int32(0),
        abs_u1_sum=z,
        abs_u1_first=z,
        abs_u1_last=z,
        min_distance=inf,
        close_samples=zi,
        master_max=-inf,
        master_min=inf,
        iters_max=zi,
        iters_sum=zi,
        residual_max=-inf,
        status_max=zi,
        sat_streak=jnp.zeros((n_agents, nu), jnp.int32),
        err_last=jnp.zeros((n_agents, 3), dtype),
    )


def update(m: RunningMetrics, log: Trajectory, u_max: Array, safety_radius) -> RunningMetrics:
    """Fold one sample's log (fields ``[N, ...]``, no time axis) into the carry."""
    s = log.s[None]
    others = _distances_to_others(s)[0]  # [N, N]
    d_master = master_distance(s)[0]  # [N]
    abs_u1 = jnp.abs(log.u[:, 0])
    saturated = jnp.abs(log.u) >= u_max * (1.0 - 1e-9)
    return RunningMetrics(
        count=m.count + 1,
        abs_u1_sum=m.abs_u1_sum + abs_u1,
        abs_u1_first=jnp.where(m.count == 0, abs_u1, m.abs_u1_first),
        abs_u1_last=abs_u1,
        min_distance=jnp.minimum(m.min_distance, jnp.min(others, axis=-1)),
        close_samples=m.close_samples + jnp.any(others < safety_radius, axis=-1),
        master_max=jnp.maximum(m.master_max, d_master),
        master_min=jnp.minimum(m.master_min, d_master),
        iters_max=jnp.maximum(m.iters_max, log.iterations),
        iters_sum=m.iters_sum + log.iterations,
        residual_max=jnp.maximum(m.residual_max, log.residual),
        status_max=jnp.maximum(m.status_max, log.status),
        sat_streak=jnp.where(saturated, m.sat_streak + 1, 0),
        err_last=log.ref - log.s,
    )


def finalize(m: RunningMetrics, params: ScenarioParams, saturation_tail: int = 100) -> dict:
    """The metrics dict of :func:`jaxugv.summarise` from a finished carry."""
    consumption = m.abs_u1_sum - 0.5 * (m.abs_u1_first + m.abs_u1_last)
    pinned = jnp.any(m.sat_streak >= saturation_tail, axis=-1) & (m.count >= 2 * saturation_tail)
    return {
        "err_x": m.err_last[:, 0],
        "err_v": m.err_last[:, 1],
        "err_theta": m.err_last[:, 2],
        "consumption": consumption,
        "consumption_time": params.ts * consumption,
        "min_distance": m.min_distance,
        "close_samples": m.close_samples,
        "discrepancy": m.master_max - m.master_min,
        "newton_iters_max": m.iters_max,
        "newton_iters_mean": m.iters_sum.astype(m.abs_u1_sum.dtype) / m.count,
        "residual_max": m.residual_max,
        "pinned": pinned,
        "status": jnp.where(pinned, DIVERGED, m.status_max),
    }


def summarise_online(
    traj: Trajectory,
    params: ScenarioParams,
    saturation_tail: int = 100,
    safety_radius: float = 0.5,
) -> dict:
    """:func:`jaxugv.summarise` computed by folding a stored trajectory (used to test folding)."""

    def fold(m, log):
        return update(m, log, params.u_max, safety_radius), None

    m, _ = lax.scan(fold, init(traj.s.shape[1], traj.u.shape[-1], traj.s.dtype), traj)
    return finalize(m, params, saturation_tail)


def _fold_step(problem: Problem, params: ScenarioParams, safety_radius):
    """One closed-loop sample folded into the metrics: ``((state, m), _) -> ((state, m), log)``."""
    step, loop_init = closed_loop(problem, params)

    def fold(carry, _):
        state, m = carry
        state, log = step(state, None)
        return (state, update(m, log, params.u_max, safety_radius)), log

    m0 = init(problem.n_agents, params.R.shape[-1], params.s0.dtype)
    return fold, (loop_init, m0)


def simulate_metrics(
    problem: Problem,
    params: ScenarioParams,
    saturation_tail: int = 100,
    safety_radius: float = 0.5,
) -> dict:
    """Closed loop of one scenario returning only its metrics ``{name: [N]}`` (no trajectory)."""
    fold, carry = _fold_step(problem, params, safety_radius)
    no_log = lambda carry, x: (fold(carry, x)[0], None)
    (_, m), _ = lax.scan(no_log, carry, None, length=problem.n_steps + 1)
    return finalize(m, params, saturation_tail)


def simulate_recorded(
    problem: Problem,
    params: ScenarioParams,
    every: int = 1,
    saturation_tail: int = 100,
    safety_radius: float = 0.5,
) -> tuple[dict, Trajectory]:
    """Metrics of every sample and the trajectory recorded at samples ``0, every, 2 every, ...``.

    Memory is ``O(T / every)``: the scan runs in groups of ``every`` samples and keeps only the
    first log of each group (a remainder group when ``every`` does not divide ``T = n_steps +
    1``). ``every = 1`` is :func:`jaxugv.simulate` plus :func:`jaxugv.summarise`, in one pass.
    """
    if every < 1:
        raise ValueError(f"every = {every!r}: must be >= 1")
    fold, carry = _fold_step(problem, params, safety_radius)
    n_samples = problem.n_steps + 1

    def group(length):
        def run(carry, _):
            carry, first = fold(carry, None)
            no_log = lambda c, x: (fold(c, x)[0], None)
            carry, _ = lax.scan(no_log, carry, None, length=length - 1)
            return carry, first

        return run

    n_groups, rest = divmod(n_samples, every)
    carry, logs = lax.scan(group(every), carry, None, length=n_groups)
    if rest:
        carry, last = group(rest)(carry, None)
        logs = jax.tree.map(lambda a, b: jnp.concatenate([a, b[None]]), logs, last)
    return finalize(carry[1], params, saturation_tail), logs
