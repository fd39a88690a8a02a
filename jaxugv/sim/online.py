"""Metrics folded inside the closed-loop scan: the metrics-only mode (no trajectory is stored).

:func:`simulate_metrics` runs the closed loop of :func:`jaxugv.simulate` and folds every sample
into the :class:`jaxugv.sim.metrics.RunningMetrics` carry (the one definition of the metrics,
:mod:`jaxugv.sim.metrics`), so memory is ``O(N)`` per scenario instead of ``O(T N)``.
:func:`simulate_recorded` also keeps every ``k``-th sample of the trajectory.
"""

from __future__ import annotations

from jaxugv.sim import metrics
from jaxugv.sim.metrics import MetricOptions
from jaxugv.sim.problem import Problem, ScenarioParams, Trajectory
from jaxugv.sim.rollout import fold_samples


def _metrics_fold(problem: Problem, params: ScenarioParams, options: MetricOptions):
    """``(update, m0)``: every sample's log folded into the running metrics."""
    limited = problem.apf.max_neighbors is not None
    if limited and options.safety_radius > problem.apf.min_search_radius:
        raise ValueError(
            f"safety_radius = {options.safety_radius} > Problem.apf.min_search_radius = "
            f"{problem.apf.min_search_radius}: the neighbour search would miss the near collisions"
            " close_samples counts (raise min_search_radius)"
        )
    n_samples, model = problem.n_steps + 1, problem.model
    update = lambda m, log: metrics.update(
        m, log, params.u_max, options, n_samples=n_samples, model=model
    )
    return update, metrics.init_for(model, problem.n_agents, params.s0.dtype)


def simulate_metrics(
    problem: Problem,
    params: ScenarioParams,
    options: MetricOptions = MetricOptions(),
    report_every: int = 0,
) -> dict:
    """Closed loop of one scenario returning only its metrics ``{name: [N]}`` (no trajectory;
    ``report_every``: :func:`jaxugv.sim.rollout.fold_samples`)."""
    fold = _metrics_fold(problem, params, options)
    m, _ = fold_samples(problem, params, *fold, report_every=report_every)
    return metrics.finalize(m, params, options, model=problem.model)


def simulate_recorded(
    problem: Problem,
    params: ScenarioParams,
    every: int = 1,
    options: MetricOptions = MetricOptions(),
    report_every: int = 0,
) -> tuple[dict, Trajectory]:
    """Metrics of every sample and the trajectory recorded at samples ``0, every, 2 every, ...``
    (memory ``O(T / every)``, :func:`jaxugv.sim.rollout.fold_samples`). ``every = 1`` is
    :func:`jaxugv.simulate` plus :func:`jaxugv.summarise`, in one pass.
    """
    update, m0 = _metrics_fold(problem, params, options)
    m, logs = fold_samples(
        problem, params, update, m0, record=lambda log: log, every=every,
        report_every=report_every,
    )  # fmt: skip
    return metrics.finalize(m, params, options, model=problem.model), logs
