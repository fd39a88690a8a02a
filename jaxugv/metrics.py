"""Per-agent metrics of thesis chapter 3 (SPEC §7), pure ``jnp`` and vmappable.

- final error ``e = r - s`` at ``t_stop`` (the thesis' sign: x positive, theta negative in the
  nominal scenario);
- consumption: ``trapz(0:T-1, |u1|)`` over the ``T`` logged samples with unit spacing, as the
  thesis' MATLAB; ``consumption_time = Ts * consumption`` is the time integral;
- minimum distance to any other agent over the run (``inf`` for a single agent) and the number
  of samples at which an agent is closer than ``safety_radius`` to another one;
- discrepancy (thesis Table 3.1): max minus min over time of the master-follower distance
  (0 for the master);
- solver health: maximum and mean Newton iterations, largest residual, worst status. A lane
  whose control sits at saturation over the last ``saturation_tail`` samples is also reported
  ``DIVERGED`` (SPEC §3: pinned at saturation for the rest of the run); ``pinned`` says which.
"""

from __future__ import annotations

import jax.numpy as jnp

from jaxugv._types import DIVERGED, Array
from jaxugv.dynamics import planar_position
from jaxugv.rollout import ScenarioParams, Trajectory


def trapezoid_unit(y: Array, axis: int = 0) -> Array:
    """``trapz(0:T-1, y)``: sum of ``y`` along ``axis`` minus half its end points."""
    y = jnp.moveaxis(y, axis, 0)
    return jnp.sum(y, axis=0) - 0.5 * (y[0] + y[-1])


def pairwise_distances(s: Array) -> Array:
    """Planar distances ``[..., N, N]`` between agents with states ``s [..., N, 3]``."""
    p = planar_position(s)
    diff = p[..., :, None, :] - p[..., None, :, :]
    return jnp.sqrt(jnp.sum(diff**2, axis=-1))


def _distances_to_others(s: Array) -> Array:
    """:func:`pairwise_distances` of ``s [T, N, 3]`` with ``inf`` on the diagonal."""
    n = s.shape[-2]
    return pairwise_distances(s) + jnp.where(jnp.eye(n, dtype=bool), jnp.inf, 0.0)[None]


def min_distance(s: Array) -> Array:
    """Smallest distance of each agent to any other agent over time, ``s [T, N, 3] -> [N]``."""
    return jnp.min(_distances_to_others(s), axis=(0, -1))


def pinned_at_saturation(u: Array, u_max: Array, tail: int) -> Array:
    """Whether a control component of each agent is saturated at every one of the last
    ``tail`` samples, ``u [T, N, nu] -> [N]`` bool. Runs shorter than ``2 tail`` samples are
    all transient and never count as pinned."""
    tail_u = jnp.abs(u[-tail:])
    pinned = jnp.any(jnp.all(tail_u >= u_max * (1.0 - 1e-9), axis=0), axis=-1)
    return pinned & (u.shape[0] >= 2 * tail)


def master_distance(s: Array) -> Array:
    """Planar distance of every agent to the master over time, ``s [T, N, 3] -> [T, N]``."""
    p = planar_position(s)
    return jnp.sqrt(jnp.sum((p - p[:, :1]) ** 2, axis=-1))


def discrepancy(s: Array) -> Array:
    """``max_t d_i(t) - min_t d_i(t)`` of the master-follower distance ``d_i`` [N]."""
    d = master_distance(s)
    return jnp.max(d, axis=0) - jnp.min(d, axis=0)


def close_samples(s: Array, safety_radius: Array) -> Array:
    """Samples at which each agent is closer than ``safety_radius`` to another agent [N]."""
    return jnp.sum(jnp.any(_distances_to_others(s) < safety_radius, axis=-1), axis=0)


def summarise(
    traj: Trajectory,
    params: ScenarioParams,
    saturation_tail: int = 100,
    safety_radius: float = 0.5,
) -> dict[str, Array]:
    """Metrics ``{name: [N]}`` of one scenario's trajectory (vmap both arguments for a batch)."""
    ts = params.ts
    err = traj.ref[-1] - traj.s[-1]
    pinned = pinned_at_saturation(traj.u, params.u_max, saturation_tail)
    consumption = trapezoid_unit(jnp.abs(traj.u[..., 0]))
    return {
        "err_x": err[:, 0],
        "err_v": err[:, 1],
        "err_theta": err[:, 2],
        "consumption": consumption,
        "consumption_time": ts * consumption,
        "min_distance": min_distance(traj.s),
        "close_samples": close_samples(traj.s, safety_radius),
        "discrepancy": discrepancy(traj.s),
        "newton_iters_max": jnp.max(traj.iterations, axis=0),
        "newton_iters_mean": jnp.mean(traj.iterations.astype(traj.residual.dtype), axis=0),
        "residual_max": jnp.max(traj.residual, axis=0),
        "pinned": pinned,
        "status": jnp.where(pinned, DIVERGED, jnp.max(traj.status, axis=0)),
    }
