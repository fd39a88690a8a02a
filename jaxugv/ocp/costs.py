"""Quadratic tracking costs of thesis eqs. 2.14-2.15 (SPEC §2).

Weights are stored as diagonals: ``Q [nx]``, ``R [nu]``, ``P [nx]``. The error is the plain
difference ``s - r`` (no angle wrapping, as in the thesis: headings stay within (-pi/2, pi/2)).
"""

from __future__ import annotations

import jax.numpy as jnp

from jaxugv._types import Array, Vector


def running_cost(s: Vector, u: Vector, r: Array, Q: Array, R: Array) -> Array:
    """``L = (s - r)' Q (s - r) + u' R u``.

    ``s`` and ``u`` may be tuples of component rows (:func:`jaxugv.ocp.pmp.components`, as the
    solver's TPBVP field passes them): the terms are then formed row by row, so that the
    costate's reverse pass stays on rows and adds each component's terms in the same order as
    for arrays."""
    if isinstance(s, tuple):
        weighted = lambda weights, rows: sum(jnp.sum(w * x * x) for w, x in zip(weights, rows))
        return weighted(Q, [si - ri for si, ri in zip(s, r)]) + weighted(R, u)
    e = s - r
    return jnp.sum(Q * e * e) + jnp.sum(R * u * u)


def terminal_cost(s: Array, r: Array, P: Array) -> Array:
    """``psi = (s(T) - r)' P (s(T) - r)``; its gradient ``2 P (s(T) - r)`` is lam(T)."""
    e = s - r
    return jnp.sum(P * e * e)
