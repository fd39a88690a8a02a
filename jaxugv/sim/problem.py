"""The data of a closed loop (SPEC §1-§3, §5): the static :class:`Problem` (hashable;
changing it recompiles), the dynamic :class:`ScenarioParams` of one scenario (stack a leading
axis to batch) and the logged :class:`Trajectory`; the checks of a ``Problem``."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from jaxugv._types import Array
from jaxugv.formation.options import ApfOptions, FormationOptions
from jaxugv.models.dynamics import THESIS
from jaxugv.models.model import Model
from jaxugv.ocp.options import SolverOptions
from jaxugv.ocp.pmp import ControllerParams
from jaxugv.options import integer
from jaxugv.sim.options import DisturbanceOptions, FailureOptions

#: The options objects a :class:`Problem` is composed of, by field.
OPTIONS = {
    "solver": SolverOptions,
    "formation": FormationOptions,
    "apf": ApfOptions,
    "disturbance": DisturbanceOptions,
    "failure": FailureOptions,
}


@dataclass(frozen=True)
class Problem:
    """Static structure of a study (hashable; changing it recompiles): the sizes, the vehicle
    and one options object per concern. Each is checked at construction (a
    :class:`jaxugv.options.ConfigError` naming the config key); an options field also takes a
    mapping of its fields (``solver={"method": "newton"}``), and :meth:`replace` updates one
    that way (``problem.replace(apf={"max_neighbors": 8})``)."""

    n_agents: int
    n_steps: int  # samples simulated; t_stop = n_steps * Ts
    model: Model = THESIS  # the vehicle (jaxugv.models.model): dynamics, position, references, APF
    solver: SolverOptions = SolverOptions()
    formation: FormationOptions = FormationOptions()
    apf: ApfOptions = ApfOptions()  # placement None: the APF off
    disturbance: DisturbanceOptions = DisturbanceOptions()
    failure: FailureOptions = FailureOptions()
    # devices the agents' solves of a sample are split over (jaxugv.runtime.sharding;
    # runtime.chunks.device_plan sets it for a lone big formation with neighbour lists)
    agent_shards: int = 1

    def __post_init__(self):
        for name, cls in OPTIONS.items():
            value = getattr(self, name)
            if isinstance(value, Mapping):
                object.__setattr__(self, name, cls(**value))
            elif not isinstance(value, cls):
                raise TypeError(f"Problem.{name} = {value!r}: expected a {cls.__name__} or a dict")
        validate_problem(self)

    def replace(self, **changes) -> Problem:
        """A copy with ``changes``; a mapping given for an options field updates that object."""
        for name, value in changes.items():
            if name in OPTIONS and isinstance(value, Mapping):
                changes[name] = getattr(self, name).replace(**value)
        return dataclasses.replace(self, **changes)

    def as_dict(self) -> dict:
        """The structure as plain values (the model by name, each options object a dict)."""
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        return {
            k: v.name if isinstance(v, Model) else v.as_dict() if k in OPTIONS else v
            for k, v in values.items()
        }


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
    # time-varying plant disturbances (Problem.disturbance.kind, jaxugv.sim.disturbance; SPEC §12)
    w_bar: Array = 0.0  # [nw] bound of the drawn disturbance (0 in the ideal scenario)
    dist_seed: Array = 0  # [] seed of the in-loop draws (piecewise, gauss_markov)
    dist_period: Array = 1.0  # [] piecewise: seconds between draws
    dist_tau: Array = 1.0  # [] gauss_markov: time constant (s)
    w_sequence: Array = 0.0  # [K, N, nw] sequence: values over K equal intervals of the run


#: The fields a batch may give once for all its lanes, as a single number (rank 0: a Python or
#: numpy scalar, a 0-d array), such as their defaults: the optional ones, which a hand-built
#: batch of the thesis set-up leaves at their defaults. Every other field carries the lane axis.
SHAREABLE = tuple(ScenarioParams._field_defaults)


def shared_fields(params: ScenarioParams) -> tuple[bool, ...]:
    """Which fields of a batch of :class:`ScenarioParams` every lane shares, as declared by
    :data:`SHAREABLE`: a shareable field given as a single number; every other field is
    batched, with the lane axis ``B`` first (a ``ValueError`` names a required field given as
    a number). The one place this is decided (outside ``jit``, on the host values)."""
    shared = []
    for name, value in zip(ScenarioParams._fields, params):
        number = np.ndim(value) == 0
        if number and name not in SHAREABLE:
            raise ValueError(
                f"ScenarioParams.{name} = {value!r}: a batch gives it per lane (the lane axis "
                f"first); only {', '.join(SHAREABLE)} may be one number for every lane"
            )
        shared.append(number)
    return tuple(shared)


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
    # neighbour-limited geometry only (Problem.apf.max_neighbors; None otherwise):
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


def validate_problem(problem: Problem) -> None:
    """The checks across concerns and the sizes (each options object checked itself): a
    ``ValueError`` naming the bad value."""
    for key, minimum in (("n_agents", 1), ("n_steps", 0), ("agent_shards", 1)):
        integer(key, getattr(problem, key), minimum=minimum)
    if not isinstance(problem.model, Model):
        raise ValueError(f"model = {problem.model!r}: expected a jaxugv.models.model.Model")
    problem.solver.check_model(problem.model)
