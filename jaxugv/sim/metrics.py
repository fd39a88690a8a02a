"""Per-agent metrics of thesis chapter 3 (SPEC §7), defined once as a fold over samples.

The fold (:func:`init`, :func:`update`, :func:`finalize`) is the definition: the closed loop
folds every sample into a :class:`RunningMetrics` carry inside its scan (the metrics-only mode
of :mod:`jaxugv.sim.online`, memory ``O(N)``), and :func:`summarise` is the same fold over a stored
:class:`jaxugv.Trajectory`. Metrics ``{name: [N]}``:

- ``err_<state>``: final error ``e = r - s`` at ``t_stop`` per state of the model (the thesis'
  sign: x positive, theta negative in the nominal scenario);
- ``consumption``: ``trapz(0:T-1, |u_c|)`` over the ``T`` logged samples with unit spacing, as
  the thesis' MATLAB (``u_c`` the model's consumption control, ``F`` / ``a``);
  ``consumption_time = Ts * consumption`` is the time integral;
- ``min_distance`` to any other agent over the run (``inf`` for a single agent) and
  ``close_samples``, the samples at which an agent is closer than ``safety_radius``;
- ``discrepancy`` (thesis Table 3.1): max minus min over time of the master-follower distance;
- solver health: ``newton_iters_max / _mean``, ``residual_max``;
- ``saturated``: a control component sat at its bound at every one of the last
  ``saturation_tail`` samples (runs shorter than two tails are all transient and never count),
  or the agent's own failure at the sample the loop froze its scenario was ``saturated_game``
  (its control sat at its bound when the game's solve failed; a frozen scenario applies no
  control after that sample, so its tail cannot tell). A tail-saturated agent whose error norm
  ``|r - s|`` did not shrink over that tail is stuck: its scenario diverged by ``saturation``
  (SPEC §3: pinned at saturation); one whose error still shrinks is saturating on its way in,
  not failing;
- ``failed_agent`` / ``failed_at``: for a diverged scenario the agent that made it diverge
  first and the time (s) it did (lowest index on ties; ``-1`` for both when none), the same
  for every agent of the scenario; a scenario the loop froze reports the sample it froze at (a
  solver, plant or ``saturated_game`` failure), one diverged by saturation alone (never
  frozen: it ran to the end) its first stuck agent and the start of its saturated tail;
- ``failure``: why, the same for every agent of the scenario (``jaxugv.FAILURE_NAMES``:
  ``costate_escape``, ``not_converged``, ``plant``, ``saturated_game``, ``saturation``;
  ``none`` when it did not diverge; a code here, its name in ``metrics.csv``);
- ``neighbor_overflow``: samples at which the agent's neighbour search was incomplete (a cell
  held more than ``Problem.apf.cell_capacity`` agents: its APF force and ``min_distance`` may miss
  an agent; always 0 with the dense geometry). With ``Problem.apf.max_neighbors`` the closest
  approach is searched within the search radius (:func:`jaxugv.sim.stages.search_radius`):
  ``min_distance = inf`` says no agent came that close.
- ``status`` (``jaxugv.STATUS_NAMES``), the same rule for the whole scenario, whose agents
  interact (references, APF): ``DIVERGED`` on every agent of a diverged scenario (``failure``
  not ``none``: frozen by the loop, or an agent stuck at saturation), else ``NOT_CONVERGED``
  on every agent when some agent's neighbour search overflowed (``neighbor_overflow > 0``: the
  APF forces were truncated, so no row is the model's answer) and otherwise on the agents with
  a sample that hit the Newton cap and recovered, else ``CONVERGED``. A row is ``CONVERGED``
  only when its numbers are the model's answer to the solver's tolerance.

The fold sees the samples it is given: :func:`summarise` of a trajectory recorded every ``k``
samples counts tails and times in recorded samples (use ``k = 1`` for the metrics, as the
closed loop's own fold does).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jax import lax

from jaxugv._types import CONVERGED, DIVERGED, FAILURE_CODES, NOT_CONVERGED, Array
from jaxugv.formation.geometry import distance_to, distances_to_others
from jaxugv.formation.options import ApfOptions
from jaxugv.models.model import Model


class MetricOptions(NamedTuple):
    """Options of the metrics (static; the defaults of every entry point)."""

    saturation_tail: int = 100  # samples of the "sat at saturation" test
    safety_radius: float = ApfOptions.min_search_radius  # a near collision in close_samples


#: Metric names after the model's ``err_<state>`` ones, in ``metrics.csv`` order.
OTHER_METRICS = (
    "consumption",
    "min_distance",
    "consumption_time",
    "close_samples",
    "discrepancy",
    "newton_iters_max",
    "newton_iters_mean",
    "residual_max",
    "saturated",
    "failed_agent",
    "failed_at",
    "failure",
    "neighbor_overflow",
)


def metric_names(model: Model) -> tuple[str, ...]:
    """Every metric :func:`finalize` returns (``status`` included), for ``model``."""
    return (*model.error_names, *OTHER_METRICS, "status")


class RunningMetrics(NamedTuple):
    """Carry of the metrics fold of one scenario (arrays ``[N]`` unless noted)."""

    count: Array  # [] samples seen (the index of the next one)
    abs_u_sum: Array
    abs_u_first: Array
    abs_u_last: Array
    min_distance: Array
    close_samples: Array
    master_max: Array
    master_min: Array
    iters_max: Array
    iters_sum: Array
    residual_max: Array
    status_max: Array
    sat_streak: Array  # [N, nu] consecutive samples at saturation, per control component
    err_last: Array  # [N, nx] r - s at the latest sample
    err_tail: Array  # [N] |r - s| at the first sample of the saturation tail
    failed_k: Array  # [] sample at which the scenario diverged (-1: never)
    failed_agent: Array  # [] the agent that made it diverge (-1: none)
    failure: Array  # [] why (a jaxugv.FAILURE_NAMES code, 0: none)
    failed_causes: Array  # [N] each agent's failure code at the sample the scenario diverged
    overflow_samples: Array  # samples whose neighbour search missed agents (limited geometry)


def trapezoid_unit(y: Array, axis: int = 0) -> Array:
    """``trapz(0:T-1, y)``: sum of ``y`` along ``axis`` minus half its end points."""
    y = jnp.moveaxis(y, axis, 0)
    return jnp.sum(y, axis=0) - 0.5 * (y[0] + y[-1])


def master_distance(s: Array, model: Model) -> Array:
    """Planar distance of every agent to the master, ``s [..., N, nx] -> [..., N]``."""
    return distance_to(model.position(s), 0)


def init(n_agents: int, nu: int = 2, nx: int = 3, dtype=jnp.float64) -> RunningMetrics:
    """Empty carry for ``n_agents`` agents."""
    z = jnp.zeros(n_agents, dtype)
    zi = jnp.zeros(n_agents, jnp.int32)
    inf = jnp.full(n_agents, jnp.inf, dtype)
    return RunningMetrics(
        count=jnp.int32(0),
        abs_u_sum=z,
        abs_u_first=z,
        abs_u_last=z,
        min_distance=inf,
        close_samples=zi,
        master_max=-inf,
        master_min=inf,
        iters_max=zi,
        iters_sum=zi,
        residual_max=-inf,
        status_max=zi,
        sat_streak=jnp.zeros((n_agents, nu), jnp.int32),
        err_last=jnp.zeros((n_agents, nx), dtype),
        err_tail=inf,
        failed_k=jnp.int32(-1),
        failed_agent=jnp.int32(-1),
        failure=jnp.int32(0),
        failed_causes=zi,
        overflow_samples=zi,
    )


def init_for(model: Model, n_agents: int, dtype=jnp.float64) -> RunningMetrics:
    """:func:`init` with the dimensions of ``model``."""
    return init(n_agents, model.nu, model.nx, dtype)


def update(
    m: RunningMetrics,
    log,
    u_max: Array,
    options: MetricOptions = MetricOptions(),
    *,
    n_samples: int,
    model: Model,
) -> RunningMetrics:
    """Fold one sample's log (:class:`jaxugv.Trajectory` fields ``[N, ...]``, no time axis) of a
    run of ``n_samples`` samples into the carry."""
    p = model.position(log.s)
    if log.nearest is None:  # all pairs [N, N]
        others = distances_to_others(p)
        nearest, close = jnp.min(others, axis=-1), jnp.any(others < options.safety_radius, -1)
    else:  # the neighbour-limited loop logs its own (inf beyond its search radius)
        nearest = log.nearest
        close = nearest < options.safety_radius
    d_master = distance_to(p, 0)  # [N]
    abs_u = jnp.abs(log.u[:, model.consumption_control])
    saturated = jnp.abs(log.u) >= u_max * (1.0 - 1e-9)
    err = log.ref - log.s
    cause = jnp.zeros(log.s.shape[0], jnp.int32) if log.failed is None else log.failed
    failed = cause != 0
    first_failure = (m.failed_k < 0) & jnp.any(failed)
    tail_start = n_samples - options.saturation_tail
    return RunningMetrics(
        count=m.count + 1,
        abs_u_sum=m.abs_u_sum + abs_u,
        abs_u_first=jnp.where(m.count == 0, abs_u, m.abs_u_first),
        abs_u_last=abs_u,
        min_distance=jnp.minimum(m.min_distance, nearest),
        close_samples=m.close_samples + close,
        master_max=jnp.maximum(m.master_max, d_master),
        master_min=jnp.minimum(m.master_min, d_master),
        iters_max=jnp.maximum(m.iters_max, log.iterations),
        iters_sum=m.iters_sum + log.iterations,
        residual_max=jnp.maximum(m.residual_max, log.residual),
        status_max=jnp.maximum(m.status_max, log.status),
        sat_streak=jnp.where(saturated, m.sat_streak + 1, 0),
        err_last=err,
        err_tail=jnp.where(m.count == tail_start, _norm(err), m.err_tail),
        failed_k=jnp.where(first_failure, m.count, m.failed_k),
        failed_agent=jnp.where(first_failure, jnp.argmax(failed), m.failed_agent).astype(jnp.int32),
        failure=jnp.where(first_failure, cause[jnp.argmax(failed)], m.failure).astype(jnp.int32),
        failed_causes=jnp.where(first_failure, cause, m.failed_causes).astype(jnp.int32),
        overflow_samples=m.overflow_samples + (0 if log.overflow is None else log.overflow),
    )


def _norm(e: Array) -> Array:
    return jnp.sqrt(jnp.sum(e * e, axis=-1))


def finalize(
    m: RunningMetrics,
    params,
    options: MetricOptions = MetricOptions(),
    *,
    model: Model,
) -> dict[str, Array]:
    """The metrics ``{name: [N]}`` of a finished carry (``params``: the scenario's
    :class:`jaxugv.ScenarioParams`, for ``Ts``)."""
    n = m.err_last.shape[0]
    consumption = m.abs_u_sum - 0.5 * (m.abs_u_first + m.abs_u_last)
    failed_k, failed_agent, failure, tail_saturated = _failure(m, options)
    game = m.failed_causes == FAILURE_CODES["saturated_game"]  # at its bound when it froze
    per_lane = lambda a: jnp.broadcast_to(a, (n,))
    errors = {name: m.err_last[:, i] for i, name in enumerate(model.error_names)}
    return {
        **errors,
        "consumption": consumption,
        "min_distance": m.min_distance,
        "consumption_time": params.ts * consumption,
        "close_samples": m.close_samples,
        "discrepancy": m.master_max - m.master_min,
        "newton_iters_max": m.iters_max,
        "newton_iters_mean": m.iters_sum.astype(m.abs_u_sum.dtype) / m.count,
        "residual_max": m.residual_max,
        "saturated": tail_saturated | game,
        "failed_agent": per_lane(failed_agent),
        "failed_at": per_lane(jnp.where(failed_k >= 0, failed_k * params.ts, -1.0)),
        "failure": per_lane(failure),
        "neighbor_overflow": m.overflow_samples,
        "status": lane_status(m.status_max, failed_k >= 0, m.overflow_samples),
    }


def _failure(m: RunningMetrics, options: MetricOptions):
    """``(failed_k, failed_agent, failure, tail_saturated [N])``: the loop's first failure, or,
    for a scenario it never froze, the first agent stuck at saturation (SPEC §3) from the start
    of its saturated tail."""
    tail = options.saturation_tail
    saturated = jnp.any(m.sat_streak >= tail, axis=-1) & (m.count >= 2 * tail)
    shrinking = _norm(m.err_last) < m.err_tail
    stuck = saturated & ~shrinking  # pinned at saturation for good: diverged
    by_saturation = (m.failed_k < 0) & jnp.any(stuck)
    agent = jnp.argmax(stuck)
    tail_start = m.count - jnp.max(m.sat_streak[agent])
    failed_k = jnp.where(by_saturation, tail_start, m.failed_k)
    failed_agent = jnp.where(by_saturation, agent, m.failed_agent)
    failure = jnp.where(by_saturation, FAILURE_CODES["saturation"], m.failure)
    return failed_k, failed_agent, failure, saturated


def lane_status(status_max: Array, diverged: Array, overflow: Array) -> Array:
    """``status [N]`` of a scenario (the rule of the module docstring): ``DIVERGED`` on every
    agent when it ``diverged`` ([]), else at least ``NOT_CONVERGED`` on every agent when any
    agent's ``overflow [N]`` (samples of incomplete neighbour search) is positive, else the
    agents' own worst solver status ``status_max [N]``."""
    floor = jnp.where(jnp.any(overflow > 0), NOT_CONVERGED, CONVERGED)
    return jnp.where(diverged, DIVERGED, jnp.maximum(status_max, floor)).astype(jnp.int32)


def summarise(traj, params, *, model: Model, **options) -> dict[str, Array]:
    """Metrics ``{name: [N]}`` of one scenario's stored trajectory: the fold over its samples
    (vmap both arguments for a batch). ``options``: fields of :class:`MetricOptions`."""
    opts = MetricOptions(**options)
    n_samples = traj.s.shape[0]

    def fold(m, log):
        return update(m, log, params.u_max, opts, n_samples=n_samples, model=model), None

    m0 = init(traj.s.shape[1], traj.u.shape[-1], traj.s.shape[-1], traj.s.dtype)
    m, _ = lax.scan(fold, m0, traj)
    return finalize(m, params, opts, model=model)
