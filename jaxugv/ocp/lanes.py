"""Batched evaluation with the lanes last: a per-lane function that ``vmap`` runs as one call.

``jax.vmap`` puts the batch axis first, so a batch of per-lane states ``s [nx]`` is ``[B, nx]``:
the components of one lane are adjacent and a component of all lanes is strided. XLA's CPU
loops over such arrays vectorise poorly, and the shooting residual (a 20-step RK4 horizon of a
handful of scalar equations per lane) is made of exactly such loops. Evaluated on ``[nx, B]``
arrays instead (a component of all lanes contiguous), the same code runs 1.3-1.7x faster per
closed-loop step on the CPU at B = 512 (``benchmarks/bench_closed_loop.py --layouts``, issue
12). The two layouts compile apart, so they agree bit for bit only where XLA simplifies both
alike: a loop invariant such as the RK4 step ``Tp / H`` hoisted out of a ``lax.scan`` had its
constants folded into the RK4 weights in one layout and not in the other (~1e-13 apart). The
shooting residual forms it inside the loop (:func:`jaxugv.ocp.pmp.predict`) and is equal bit for
bit (``tests/test_lanes.py``), so the solver takes this layout by default.

:func:`lanes_last` wraps a per-lane function ``fun(*args)`` whose arguments and results are
scalars or vectors ``[k]``. Called on one lane it is ``fun``. Under ``vmap`` (any nesting:
agents, then lanes of a study) it moves the lanes to a trailing axis, a vector ``[k]`` becoming
``[k, B]`` and a scalar ``[1, B]``, calls ``fun`` once on those, and moves the lanes back. That
requires ``fun`` to broadcast over a trailing axis: component ``i`` is ``x[i]``, vectors are built
with ``jnp.stack(..., axis=0)``, sums over components are sums over axis 0 or over everything
under ``jax.grad`` (the lanes are independent, so the gradient of the sum is per lane).
Derivatives are those of ``fun`` per lane (``custom_jvp``: ``jax.custom_batching.custom_vmap``
has no reverse mode of its own), so the wrapped function composes with ``grad`` and ``jvp``.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
from jax.custom_batching import custom_vmap

from jaxugv._types import Array


def _to_lanes_last(x: Array, batched: bool, size: int) -> Array:
    """A per-lane ``[k]`` (``[]``), batched as ``[size, k]`` (``[size]``) -> ``[k, size]``
    (``[1, size]``); an unbatched one is broadcast."""
    if x.ndim - batched > 1:
        raise ValueError(f"lanes_last: per-lane arrays must be scalars or vectors, got {x.shape}")
    if not batched:
        x = jnp.broadcast_to(x, (size, *x.shape))
    return x.reshape(size, -1).T


def _merge_lanes(x: Array, batched: bool, size: int) -> Array:
    """Lanes-last ``[k, B]`` batched again as ``[size, k, B]`` -> ``[k, size * B]``."""
    if not batched:
        x = jnp.broadcast_to(x, (size, *x.shape))
    k, b = x.shape[1:]
    return jnp.moveaxis(x, 0, 1).reshape(k, size * b)


def _split_lanes(y: Array, size: int) -> Array:
    """Inverse of :func:`_merge_lanes`: ``[k, size * B]`` -> ``[size, k, B]``."""
    return jnp.moveaxis(y.reshape(y.shape[0], size, -1), 1, 0)


def vmap_rule(move_in: Callable, call: Callable, move_out: Callable) -> Callable:
    """A ``custom_vmap`` rule: move every argument's lanes (``move_in(x, batched, size)``),
    ``call`` once on all, move the results' lanes back (``move_out(y, size)``); every result
    is batched. (Also :mod:`jaxugv.ocp.compaction`'s.)"""

    def rule(axis_size, in_batched, *args):
        moved = jax.tree.map(lambda x, b: move_in(x, b, axis_size), list(args), list(in_batched))
        out = jax.tree.map(lambda y: move_out(y, axis_size), call(*moved))
        return out, jax.tree.map(lambda _: True, out)

    return rule


def _lanes_last_call(fun: Callable) -> Callable:
    """``fun`` on lanes-last arrays; a further ``vmap`` merges its axis into the lanes (so
    ``fun`` runs once, on all of them)."""
    call = custom_vmap(fun)
    call.def_vmap(vmap_rule(_merge_lanes, call, _split_lanes))
    return call


def lanes_last(fun: Callable) -> Callable:
    """``fun`` (per lane, vector results ``[k]``) evaluated lanes-last under ``vmap``."""
    fun = jax.jit(fun)  # every call site and batching level reuses one trace per signature
    per_lane = custom_vmap(fun)
    per_lane.def_vmap(vmap_rule(_to_lanes_last, _lanes_last_call(fun), lambda y, _: y.T))
    differentiable = jax.custom_jvp(per_lane)

    @differentiable.defjvp
    def tangent(primals, tangents):  # custom_vmap has no reverse mode: derive fun itself
        return per_lane(*primals), jax.jvp(fun, primals, tangents)[1]

    return differentiable
