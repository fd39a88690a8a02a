"""Per-agent metrics of thesis chapter 3 (SPEC §7), pure ``jnp`` and vmappable.

- final error ``e = r - s`` at ``t_stop`` (the thesis' sign: x positive, theta negative in the
  nominal scenario);
- consumption: ``trapz(0:T-1, |u1|)`` over the ``T`` logged samples with unit spacing, as the
  thesis' MATLAB; ``consumption_time = Ts * consumption`` is the time integral;
- minimum distance to any other agent over the run (``inf`` for a single agent);
- solver health: maximum and mean Newton iterations, largest residual, worst status.
"""

from __future__ import annotations

import jax.numpy as jnp

from jaxugv._types import Array
from jaxugv.dynamics import planar_position
from jaxugv.rollout import Trajectory


def trapezoid_unit(y: Array, axis: int = 0) -> Array:
    """``trapz(0:T-1, y)``: sum of ``y`` along ``axis`` minus half its end points."""
    y = jnp.moveaxis(y, axis, 0)
    return jnp.sum(y, axis=0) - 0.5 * (y[0] + y[-1])


def pairwise_distances(s: Array) -> Array:
    """Planar distances ``[..., N, N]`` between agents with states ``s [..., N, 3]``."""
    p = planar_position(s)
    diff = p[..., :, None, :] - p[..., None, :, :]
    return jnp.sqrt(jnp.sum(diff**2, axis=-1))


def min_distance(s: Array) -> Array:
    """Smallest distance of each agent to any other agent over time, ``s [T, N, 3] -> [N]``."""
    n = s.shape[-2]
    dist = pairwise_distances(s) + jnp.where(jnp.eye(n, dtype=bool), jnp.inf, 0.0)
    return jnp.min(dist, axis=(0, -1))


def summarise(traj: Trajectory, ts: Array) -> dict[str, Array]:
    """Metrics ``{name: [N]}`` of one scenario's trajectory (vmap for a batch)."""
    err = traj.ref[-1] - traj.s[-1]
    consumption = trapezoid_unit(jnp.abs(traj.u[..., 0]))
    return {
        "err_x": err[:, 0],
        "err_v": err[:, 1],
        "err_theta": err[:, 2],
        "consumption": consumption,
        "consumption_time": ts * consumption,
        "min_distance": min_distance(traj.s),
        "newton_iters_max": jnp.max(traj.iterations, axis=0),
        "newton_iters_mean": jnp.mean(traj.iterations, axis=0),
        "residual_max": jnp.max(traj.residual, axis=0),
        "status": jnp.max(traj.status, axis=0),
    }
