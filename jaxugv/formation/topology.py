"""Communication topologies as adjacency matrices (thesis 3.1, SPEC §5), jittable.

- :func:`star_adjacency`: thesis eq. 3.1, the master (agent 0) linked to every follower;
- :func:`radius_adjacency`: the time-varying graph of the thesis' ``adj__matrix``: agents
  closer than ``radius`` (10; SPEC §5 says "closer than", the thesis code ``<=``) are linked,
  then every isolated agent is linked to its nearest neighbour. The thesis code repairs only
  when exactly one node is isolated; SPEC §5 repairs any isolated agent, which we follow (the
  repair is symmetric, so it cannot isolate another node).

Masks and ``where``, no Python branches on values: the topology can be recomputed every sample.

The same two graphs on neighbour lists (:mod:`jaxugv.formation.neighbors`, ``[N, M]`` candidates
instead
of ``[N, N]``): :func:`star_links` and :func:`radius_links`, which repairs exactly as the dense
graph does as long as an isolated agent's nearest neighbour is among its candidates (always
when it is closer than the search radius; a farther one is too far for the APF to act anyway).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from jaxugv._types import Array
from jaxugv.formation.geometry import pairwise

TOPOLOGIES = ("star", "radius")


def star_adjacency(n_agents: int) -> np.ndarray:
    """Adjacency ``[N, N]`` of the star: the master (0) linked to every follower."""
    a = np.zeros((n_agents, n_agents))
    a[0, 1:] = a[1:, 0] = 1.0
    return a


def radius_adjacency(p: Array, radius: Array) -> Array:
    """Radius graph of planar positions ``p [N, 2]`` with isolated agents repaired, ``[N, N]``."""
    n = p.shape[0]
    eye = jnp.eye(n, dtype=bool)
    d = pairwise(p)[1]
    linked = (d < radius) & ~eye
    isolated = ~jnp.any(linked, axis=1)
    nearest = jnp.argmin(jnp.where(eye, jnp.inf, d), axis=1)
    repair = isolated[:, None] & (jnp.arange(n)[None, :] == nearest[:, None])
    linked = linked | repair | repair.T
    return linked.astype(p.dtype)


def star_links(index: Array) -> Array:
    """Star links ``[N, M]`` of every agent to its candidates ``index [N, M]`` (one is agent 0)."""
    me = jnp.arange(index.shape[0])[:, None]
    return (me == 0) != (index == 0)


def radius_links(index: Array, dist: Array, valid: Array, radius: Array) -> Array:
    """Radius graph on candidate lists (``[N, M]``), isolated agents repaired symmetrically:
    ``i ~ j`` if ``d_ij < radius``, or if one of them is isolated and the other its nearest."""
    n = index.shape[0]
    linked = valid & (dist < radius)
    isolated = ~jnp.any(linked, axis=1)
    d = jnp.where(valid, dist, jnp.inf)
    closest = valid & (d == jnp.min(d, axis=1, keepdims=True))
    nearest = jnp.min(jnp.where(closest, index, n), axis=1)  # lowest index on ties, as dense
    nearest = jnp.where(nearest < n, nearest, -1)  # -1: no candidate
    me = jnp.arange(n)[:, None]
    mine = isolated[:, None] & (index == nearest[:, None])
    theirs = isolated[index] & (nearest[index] == me)
    return linked | (valid & (mine | theirs))
