"""Pairwise planar geometry of a formation: the one place distances between agents are computed.

APF forces (:mod:`jaxugv.formation.apf`), the radius topology (:mod:`jaxugv.formation.topology`),
the metrics
(:mod:`jaxugv.sim.metrics`) and the tuning objective's safety term
(:mod:`jaxugv.analysis.gradients`) all
use :func:`pairwise`.
"""

from __future__ import annotations

import jax.numpy as jnp

from jaxugv._types import Array


def safe_norm(diff: Array) -> Array:
    """``|diff|`` along the last axis with a zero-safe gradient (0 at coincident points).

    ``sqrt`` has no derivative at 0; a NaN there would poison a gradient even where masked, so
    the square root only ever sees positive arguments.
    """
    sq = jnp.sum(diff * diff, axis=-1)
    positive = sq > 0.0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)


def pairwise(p: Array) -> tuple[Array, Array]:
    """``(diff, dist)`` of positions ``p [..., N, 2]``: ``diff[i, j] = p_i - p_j`` ``[..., N, N,
    2]`` and ``dist[i, j] = |p_i - p_j|`` ``[..., N, N]`` (zero on the diagonal)."""
    diff = p[..., :, None, :] - p[..., None, :, :]
    return diff, safe_norm(diff)


def distances_to_others(p: Array) -> Array:
    """:func:`pairwise` distances ``[..., N, N]``, ``inf`` on the diagonal (no self-distance)."""
    n = p.shape[-2]
    return pairwise(p)[1] + jnp.where(jnp.eye(n, dtype=bool), jnp.inf, 0.0)


def distance_to(p: Array, index: int = 0) -> Array:
    """Distance of every agent to agent ``index`` (the master), ``p [..., N, 2] -> [..., N]``."""
    return safe_norm(p - p[..., index : index + 1, :])
