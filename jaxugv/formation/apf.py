"""Artificial potential field between linked agents (thesis 3.3, SPEC §6).

For linked agents ``i, j`` at planar distance ``d = |p_i - p_j| < r`` the force on ``i`` is

    F_ij = m exp(-d) (p_i - p_j) / d,

zero otherwise (and zero for ``m = 0``: APF off). It is the negative gradient of the repulsive
potential ``U(d) = m (exp(-d) - exp(-r))`` for ``d < r`` (0 beyond; continuous at ``r``), which is
what the ``cost`` placement adds to the running cost. Where the field acts is a static choice:

- ``prediction`` (the thesis' choice, default): the total force at ``t_k`` is added to the
  model inside the BVP where the model says (:meth:`jaxugv.models.model.Model.apf_push`: the thesis
  adds its x component to the x equation), held over the horizon; the plant is bare;
- ``plant``: the same term pushes the real vehicle; the prediction does not know it;
- ``cost``: ``U`` of the predicted position against the neighbours' positions at ``t_k`` enters
  the running cost, so its gradient enters the costate equation through autodiff of ``H``
  (the principled PMP version).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from jaxugv._types import Array
from jaxugv.formation.geometry import pairwise, safe_norm

PLACEMENTS = ("prediction", "plant", "cost")


class ApfParams(NamedTuple):
    """Dynamic APF parameters (stack a leading axis to batch)."""

    radius: Array  # [] influence radius r > 0
    intensity: Array  # [] intensity m >= 0 (0 = off)


def repulsive_forces(p: Array, links: Array, apf: ApfParams) -> Array:
    """Total APF force on every agent, ``p [N, 2]``, ``links [N, N]`` (0/1) -> ``[N, 2]``."""
    return neighbor_forces(*pairwise(p), links, apf)


def neighbor_forces(diff: Array, d: Array, links: Array, apf: ApfParams) -> Array:
    """``sum_j F_ij`` over the neighbours ``j`` of every agent: ``diff [N, K, 2] = p_i - p_j``,
    ``d [N, K]``, ``links [N, K]`` (0/1; ``K = N`` all pairs, or neighbour lists) -> ``[N, 2]``."""
    active = (links > 0) & (d < apf.radius) & (d > 0.0)
    scale = jnp.where(active, apf.intensity * jnp.exp(-d) / jnp.where(active, d, 1.0), 0.0)
    return jnp.sum(scale[..., None] * diff, axis=1)


class RepulsiveField(NamedTuple):
    """Neighbours seen by one agent for the ``cost`` placement, held over the horizon."""

    points: Array  # [K, 2] neighbour positions at t_k (K = N, or the neighbour list's length)
    mask: Array  # [K] 1 where linked (0 for the agent itself and unlinked agents)
    apf: ApfParams


def repulsive_potential(p_i: Array, neighbours: Array, mask: Array, apf: ApfParams) -> Array:
    """``sum_j U(|p_i - p_j|)`` of one agent at ``p_i [2]`` against ``neighbours [K, 2]``."""
    d = safe_norm(p_i[None, :] - neighbours)
    active = (mask > 0) & (d < apf.radius)
    return jnp.sum(jnp.where(active, apf.intensity * (jnp.exp(-d) - jnp.exp(-apf.radius)), 0.0))
