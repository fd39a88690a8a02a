"""Metrics folded inside the closed-loop scan: the metrics-only mode (no trajectory is stored).

:func:`simulate_metrics` runs the closed loop of :func:`jaxugv.simulate` and folds every sample
into the :class:`jaxugv.sim.metrics.RunningMetrics` carry (the one definition of the metrics,
:mod:`jaxugv.sim.metrics`), so memory is ``O(N)`` per scenario instead of ``O(T N)``.
:func:`simulate_recorded` also keeps every ``k``-th sample of the trajectory.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from jaxugv.sim import metrics
from jaxugv.sim.metrics import MetricOptions
from jaxugv.sim.problem import Problem, ScenarioParams, Trajectory
from jaxugv.sim.rollout import closed_loop


def _fold_step(problem: Problem, params: ScenarioParams, options: MetricOptions):
    """One closed-loop sample folded into the metrics: ``((state, m), _) -> ((state, m), log)``."""
    limited = problem.max_neighbors is not None
    if limited and options.safety_radius > problem.min_search_radius:
        raise ValueError(
            f"safety_radius = {options.safety_radius} > Problem.min_search_radius = "
            f"{problem.min_search_radius}: the neighbour search would miss the near collisions"
            " close_samples counts (raise min_search_radius)"
        )
    step, loop_init = closed_loop(problem, params)
    n_samples = problem.n_steps + 1

    def fold(carry, _):
        state, m = carry
        state, log = step(state, None)
        m = metrics.update(m, log, params.u_max, options, n_samples=n_samples, model=problem.model)
        return (state, m), log

    m0 = metrics.init_for(problem.model, problem.n_agents, params.s0.dtype)
    return fold, (loop_init, m0)


def simulate_metrics(
    problem: Problem, params: ScenarioParams, options: MetricOptions = MetricOptions()
) -> dict:
    """Closed loop of one scenario returning only its metrics ``{name: [N]}`` (no trajectory)."""
    fold, carry = _fold_step(problem, params, options)
    no_log = lambda carry, x: (fold(carry, x)[0], None)
    (_, m), _ = lax.scan(no_log, carry, None, length=problem.n_steps + 1)
    return metrics.finalize(m, params, options, model=problem.model)


def simulate_recorded(
    problem: Problem,
    params: ScenarioParams,
    every: int = 1,
    options: MetricOptions = MetricOptions(),
) -> tuple[dict, Trajectory]:
    """Metrics of every sample and the trajectory recorded at samples ``0, every, 2 every, ...``.

    Memory is ``O(T / every)``: the scan runs in groups of ``every`` samples and keeps only the
    first log of each group (a remainder group when ``every`` does not divide ``T = n_steps +
    1``). ``every = 1`` is :func:`jaxugv.simulate` plus :func:`jaxugv.summarise`, in one pass.
    """
    if every < 1:
        raise ValueError(f"every = {every!r}: must be >= 1")
    fold, carry = _fold_step(problem, params, options)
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
    return metrics.finalize(carry[1], params, options, model=problem.model), logs
