"""Neighbour lists of large formations without an ``[N, N]`` matrix: a cell list (issue 12).

The dense path (:func:`jaxugv.formation.geometry.pairwise`) forms all ``N^2`` pairs every sample,
which
caps a formation near ``N = 10^4`` (``17 N^2`` bytes a lane). With ``Problem.apf.max_neighbors = k``
the closed loop uses this module instead, in two steps:

1. :func:`cell_candidates`: agents are binned into square cells of side ``h`` (the search
   radius) and sorted by cell; the candidates of agent ``i`` are the agents of its ``3 x 3``
   block of cells, at most ``capacity`` of each cell: ``M = 9 capacity`` slots. Every agent
   closer than ``h`` sits in that block (``|p_i - p_j| < h`` moves the cell index by at most
   one per axis), so **all agents within ``h`` are candidates unless a cell of the block holds
   more than ``capacity`` agents**; that case is counted (``overflow``), never silent.
2. :func:`nearest_linked`: of the candidates the topology links (:mod:`jaxugv.formation.topology`),
the
   ``k`` nearest, ranked by their float32 distance (XLA's fast top-k; exact distances follow,
   so only the order of neighbours closer than float32 can tell apart may differ).

Memory and work are ``O(N M)`` a sample, plus an ``O(N log N)`` sort. Cells are counted from the
formation's lower-left corner and clipped to ``2^15 - 3`` a side so that their key fits an int32
(cells beyond merge: more candidates, never fewer; a full cell is counted). Non-finite positions
(a frozen lane) are binned at the corner.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from jax import lax

from jaxugv._types import Array
from jaxugv.formation.geometry import safe_norm

_CELL_LIMIT = 2**15 - 3  # last cell a side (then shifted by one: the 3 x 3 blocks in 0..2^15-1)
_OFFSETS = np.array([(dx, dy) for dx in (-1, 0, 1) for dy in (-1, 0, 1)], np.int32)  # [9, 2]


def candidate_slots(capacity: int) -> int:
    """``M``, the candidate slots of an agent: ``capacity`` in each cell of its block."""
    return len(_OFFSETS) * capacity


class Candidates(NamedTuple):
    """The agents found near each agent, ``M`` slots per agent (arrays ``[N, M]`` unless noted)."""

    index: Array  # int: candidate agent (the agent itself in an empty slot)
    diff: Array  # [N, M, 2] p_i - p_j
    dist: Array  # |p_i - p_j|
    valid: Array  # bool: a real other agent
    overflow: Array  # [N] bool: a cell of the agent's block held more than ``capacity`` agents


def _cell_key(cell: Array) -> Array:
    """One int32 per cell ``[..., 2]`` (indices in ``[0, 2^15)``: keys below ``2^30``)."""
    return cell[..., 0] * 2**15 + cell[..., 1]


def cell_candidates(p: Array, h: Array, capacity: int) -> Candidates:
    """Candidates of every agent at ``p [N, 2]`` within the ``3 x 3`` cells of side ``h``."""
    n = p.shape[0]
    ok = jnp.isfinite(p)
    corner = jnp.min(jnp.where(ok, p, jnp.inf), axis=0)
    corner = jnp.where(jnp.isfinite(corner), corner, 0.0)
    rel = jnp.where(ok, p - corner[None, :], 0.0)  # a frozen lane's positions never index garbage
    cell = (jnp.clip(jnp.floor(rel / h), 0, _CELL_LIMIT) + 1).astype(jnp.int32)  # 1 .. 2^15-2
    key = _cell_key(cell)
    order = jnp.argsort(key)
    sorted_key = key[order]
    block = _cell_key(cell[:, None, :] + jnp.asarray(_OFFSETS)[None, :, :])  # [N, 9]
    start = jnp.searchsorted(sorted_key, block, side="left")
    stop = jnp.searchsorted(sorted_key, block, side="right")
    slot = start[..., None] + jnp.arange(capacity, dtype=start.dtype)[None, None, :]  # [N, 9, C]
    me = jnp.arange(n)[:, None]
    index = order[jnp.minimum(slot, n - 1)].reshape(n, -1)
    valid = (slot < stop[..., None]).reshape(n, -1) & (index != me)  # [N, M]
    index = jnp.where(valid, index, me)
    diff = p[:, None, :] - p[index]
    return Candidates(
        index=index,
        diff=diff,
        dist=safe_norm(diff),
        valid=valid,
        overflow=jnp.any(stop - start > capacity, axis=-1),
    )


def nearest_distance(c: Candidates, h: Array) -> Array:
    """``[N]`` distance to the closest other agent when it is closer than ``h`` (exact: it is a
    candidate), else ``inf`` (a farther candidate need not be the closest agent)."""
    d = jnp.min(jnp.where(c.valid, c.dist, jnp.inf), axis=-1)
    return jnp.where(d < h, d, jnp.inf)


def nearest_linked(c: Candidates, linked: Array, k: int) -> tuple[Candidates, Array]:
    """The ``k`` nearest linked candidates ``(Candidates [N, k'], linked [N, k'])``,
    ``k' = min(k, M)``; with ``k >= M`` every candidate is kept (no ranking)."""
    if k >= c.index.shape[1]:
        return c, linked
    score = jnp.where(linked, c.dist, jnp.inf).astype(jnp.float32)
    _, cols = lax.top_k(-score, k)
    take = lambda a: jnp.take_along_axis(a, cols.reshape(*cols.shape, *([1] * (a.ndim - 2))), 1)
    picked = Candidates(
        index=take(c.index),
        diff=take(c.diff),
        dist=take(c.dist),
        valid=take(c.valid),
        overflow=c.overflow,
    )
    return picked, take(linked)
