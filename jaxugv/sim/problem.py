"""The data of a closed loop (SPEC §1-§3, §5): the static :class:`Problem` (hashable;
changing it recompiles), the dynamic :class:`ScenarioParams` of one scenario (stack a leading
axis to batch) and the logged :class:`Trajectory`; the checks of a ``Problem``."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxugv._types import Array
from jaxugv.formation.apf import PLACEMENTS
from jaxugv.formation.shapes import SHAPES
from jaxugv.formation.topology import (
    TOPOLOGIES,
)
from jaxugv.models.dynamics import THESIS
from jaxugv.models.model import Model
from jaxugv.ocp.pmp import (
    ControllerParams,
)
from jaxugv.sim import disturbance as dist
from jaxugv.sim.metrics import MetricOptions


class Problem(NamedTuple):
    """Static structure of a study (hashable; changing it recompiles)."""

    n_agents: int
    n_steps: int  # samples simulated; t_stop = n_steps * Ts
    horizon_steps: int = 20  # RK4 steps over Tp in the prediction
    max_iter: int = 20  # Newton iteration cap per sample
    tol: float = 1e-10  # Newton tolerance on max |F|
    rtol: float = 0.0  # plus rtol max |lam| (pmp.tolerance); 0: absolute, the reference
    lam_max: float = 1e8  # costate magnitude flagged as divergence
    state_max: float = 1e6  # plant state magnitude flagged as divergence
    patience: int = 10  # consecutive non-converged samples flagged as divergence
    apf_placement: str | None = None  # None (off) | "prediction" | "plant" | "cost"
    topology: str = "star"  # APF links: "star" (thesis eq. 3.1) | "radius" (time-varying)
    method: str = "broyden"  # "newton" (exact Jacobian each step) | "broyden" (carried)
    warm_start: str = "quadratic"  # costate guess: "previous" | "linear" | "quadratic"
    line_search: int = 0  # safeguarded Broyden + damped Newton (halvings; 0 = plain, SPEC)
    model: Model = THESIS  # the vehicle (jaxugv.models.model): dynamics, position, references, APF
    formation_shape: str = "polygon"  # jaxugv.formation.shapes.SHAPES
    disturbance: str = "constant"  # plant disturbance model, jaxugv.sim.disturbance.KINDS
    disturbance_shared: bool = True  # piecewise / gauss_markov: one draw for all agents
    segments: int = 1  # multiple shooting (jaxugv.ocp.multishoot, SPEC §11): M segments; 1 = single
    continuation: int | None = None  # Tp-continuation stages of the first solve; None: auto
    # neighbour-limited geometry (jaxugv.formation.neighbors): None = all N^2 pairs (the thesis'
    # way)
    max_neighbors: int | None = None  # k: each agent feels its k nearest linked agents
    cell_capacity: int = 16  # agents per cell of the neighbour search (more are counted)
    # least radius of the neighbour search: >= the metrics' safety_radius (checked by online)
    min_search_radius: float = MetricOptions().safety_radius
    # devices the agents' solves of a sample are split over (jaxugv.runtime.sharding;
    # study.device_plan
    # sets it for a lone big formation with neighbour lists)
    agent_shards: int = 1
    # single shooting: residual batches on [nx, B] arrays (jaxugv.ocp.lanes; the model must declare
    # lanes_last): faster on the CPU; rounds apart from the default (~1e-13), which moves
    # chaotic edges such as the closed-loop critical gamma: the reference keeps it off
    lanes_last: bool = False


class ScenarioParams(NamedTuple):
    """Dynamic values of one scenario (stack a leading axis to batch)."""

    s0: Array  # [N, nx] initial states
    master_ref: Array  # [nx] master reference
    Q: Array  # [N, nx]
    R: Array  # [N, nu]
    P: Array  # [N, nx]
    w: Array  # [nw] or [N, nw] constant plant disturbance draw (zeros in the ideal scenario)
    inv_gamma: Array  # [] 1/gamma of the prediction game (0 = plain NMPC)
    w_bound: Array  # [nw] box on the predicted disturbance (inf = none)
    u_max: Array  # [] control saturation
    tp: Array  # [] prediction horizon
    ts: Array  # [] sample time
    formation_radius: Array  # [] scale of the formation shape (polygon radius, spacing)
    apf_radius: Array = 1.0  # [] APF influence radius r
    apf_intensity: Array = 0.0  # [] APF intensity m (0 = no force)
    topology_radius: Array = 10.0  # [] link radius of the time-varying topology
    # time-varying plant disturbances (Problem.disturbance, jaxugv.sim.disturbance; SPEC §12)
    w_bar: Array = 0.0  # [nw] bound of the drawn disturbance (0 in the ideal scenario)
    dist_seed: Array = 0  # [] seed of the in-loop draws (piecewise, gauss_markov)
    dist_period: Array = 1.0  # [] piecewise: seconds between draws
    dist_tau: Array = 1.0  # [] gauss_markov: time constant (s)
    w_sequence: Array = 0.0  # [K, N, nw] sequence: values over K equal intervals of the run


def shared_fields(params: ScenarioParams) -> tuple[bool, ...]:
    """Which fields of a batch of :class:`ScenarioParams` every lane shares: those given as a
    single number (rank 0: a Python or numpy scalar, or a 0-d array), such as the defaults of
    the optional fields; every other field carries the batch's leading lane axis ``B``. The one
    place this is decided (outside ``jit``, on the host values)."""
    return tuple(np.ndim(f) == 0 for f in params)


class Trajectory(NamedTuple):
    """Logged closed loop, ``T = n_steps + 1`` samples (the last one solved, not applied)."""

    s: Array  # [T, N, nx] state at t_k
    u: Array  # [T, N, nu] control u*(t_k)
    ref: Array  # [T, N, nx] reference held over the horizon at t_k
    lam: Array  # [T, N, nx] costate lam(t_k)
    w_star: Array  # [T, N, nw] worst-case disturbance w*(t_k) predicted by the game
    iterations: Array  # [T, N] Newton steps
    residual: Array  # [T, N] final boundary residual max |F|
    status: Array  # [T, N] solve status (DIVERGED once the scenario froze)
    apf_force: Array  # [T, N, 2] APF force on each agent at t_k (zeros when off)
    failed: Array | None = None  # [T, N] int: why agent i made the scenario diverge at t_k
    # (a jaxugv.FAILURE_NAMES code; 0: it did not)
    w: Array | None = None  # [T, N, nw] true plant disturbance held over [t_k, t_k+1)
    # neighbour-limited geometry only (Problem.max_neighbors; None otherwise):
    nearest: Array | None = None  # [T, N] distance to the closest agent (inf: none in range)
    overflow: Array | None = None  # [T, N] bool: the agent's neighbour search missed agents


def controller_params(params: ScenarioParams) -> ControllerParams:
    """Per-agent :class:`ControllerParams` (leading axis N) of a scenario."""
    n = params.Q.shape[0]
    per_agent = lambda a: jnp.broadcast_to(a, (n, *jnp.shape(a)))
    return ControllerParams(
        Q=params.Q,
        R=params.R,
        P=params.P,
        u_max=per_agent(params.u_max),
        inv_gamma=per_agent(params.inv_gamma),
        w_bound=per_agent(params.w_bound),
        tp=per_agent(params.tp),
    )


WARM_STARTS = ("previous", "linear", "quadratic")


def continuation_stages(problem: Problem) -> int:
    """Stages of the cold start's continuation in ``Tp`` (:func:`jaxugv.ocp.multishoot.
    continuation_solve`): ``problem.continuation``, or by default 1 (none: the thesis' cold
    start) for single shooting and 10 for multiple shooting (SPEC §11: from zero costates
    Newton stalls at Tp = 1; 10 stages solve Tp/10, 2Tp/10, ... each from the last)."""
    if problem.continuation is not None:
        return problem.continuation
    return 1 if problem.segments == 1 else 10


def validate_problem(problem: Problem) -> None:
    """Check the options of ``problem`` (ValueError naming the bad value)."""
    for key, value, allowed in (
        ("apf_placement", problem.apf_placement, (None, *PLACEMENTS)),
        ("topology", problem.topology, TOPOLOGIES),
        ("method", problem.method, ("broyden", "newton")),
        ("warm_start", problem.warm_start, WARM_STARTS),
        ("formation_shape", problem.formation_shape, SHAPES),
        ("disturbance", problem.disturbance, dist.KINDS),
    ):
        if value not in allowed:
            raise ValueError(f"{key} = {value!r}: expected one of {allowed}")
    if not isinstance(problem.model, Model):
        raise ValueError(f"model = {problem.model!r}: expected a jaxugv.models.model.Model")
    if problem.lanes_last and not problem.model.lanes_last:
        raise ValueError(
            f"lanes_last = True: model {problem.model.name!r} does not declare lanes_last "
            "(a vector field that broadcasts over trailing lanes, jaxugv.models.model.Model)"
        )
    segments = problem.segments
    if not isinstance(segments, int) or isinstance(segments, bool) or segments < 1:
        raise ValueError(f"segments = {segments!r}: expected an integer >= 1")
    if problem.horizon_steps % segments:
        raise ValueError(
            f"horizon_steps = {problem.horizon_steps} is not a multiple of segments = {segments}"
        )
    for key, value in (
        ("max_neighbors", problem.max_neighbors),
        ("cell_capacity", problem.cell_capacity),
        ("agent_shards", problem.agent_shards),
    ):
        bad = not isinstance(value, int) or isinstance(value, bool) or value < 1
        if bad and not (key == "max_neighbors" and value is None):
            raise ValueError(f"{key} = {value!r}: expected an integer >= 1")
    if problem.agent_shards > jax.local_device_count():
        raise ValueError(
            f"agent_shards = {problem.agent_shards}: only {jax.local_device_count()} local devices"
        )
    if not (isinstance(problem.rtol, int | float) and 0 <= problem.rtol < 1):
        raise ValueError(f"rtol = {problem.rtol!r}: expected a number in [0, 1)")
    if not problem.min_search_radius > 0:
        raise ValueError(
            f"min_search_radius = {problem.min_search_radius!r}: expected a radius > 0"
        )
    stages = problem.continuation
    bad_stages = not isinstance(stages, int) or isinstance(stages, bool) or stages < 1
    if stages is not None and bad_stages:
        raise ValueError(f"continuation = {stages!r}: expected an integer >= 1 (or None: auto)")
