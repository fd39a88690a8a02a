"""Vectorisable float64 ``sin`` / ``cos`` for the inner loops of the solver.

XLA on the CPU evaluates float64 ``sin``/``cos`` element by element through libm, which made them
about 75% of the shooting cost (measured: 1.8 us -> 0.4 us per 20-step horizon with a polynomial
stand-in). Here both come from one Cody-Waite reduction ``x = n pi/2 + r``, ``|r| <= pi/4``
(``pi/2`` split in three parts, exact products for ``|n| < 2^20``), and the classic minimax
polynomials of fdlibm's ``__kernel_sin``/``__kernel_cos`` on ``[-pi/4, pi/4]``; a quadrant select
finishes. Plain elementwise ``jnp`` ops, so XLA vectorises them. Accuracy: within a few ulp of
libm for ``|x| < 1e5`` (tested). The reduction is exact only for ``|x| < 2^20 pi/2 ~ 1.6e6``;
beyond, results are inaccurate but clipped to ``[-1, 1]`` (finite, never NaN for finite input).
Such angles only arise in exploded lanes, which the rollout flags as diverged (``state_max``).
Derivatives are defined by ``custom_jvp`` (``d sin = cos dx``, ``d cos = -sin dx``) through the
same functions, so higher derivatives stay accurate.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxugv._types import Array

_TWO_OVER_PI = 6.36619772367581382433e-01
_PIO2_1 = 1.57079632673412561417e00  # first 33 bits of pi/2
_PIO2_2 = 6.07710050630396597660e-11  # next 33 bits
_PIO2_3 = 2.02226624871116645580e-21  # the tail
_S = (
    -1.66666666666666324348e-01,
    8.33333333332248946124e-03,
    -1.98412698298579493134e-04,
    2.75573137070700676789e-06,
    -2.50507602534068634195e-08,
    1.58969099521155010221e-10,
)
_C = (
    4.16666666666666019037e-02,
    -1.38888888888741095749e-03,
    2.48015872894767294178e-05,
    -2.75573143513906633035e-07,
    2.08757232129817482790e-09,
    -1.13596475577881948265e-11,
)


def _horner(z: Array, coeffs) -> Array:
    acc = jnp.full_like(z, coeffs[-1])
    for c in coeffs[-2::-1]:
        acc = acc * z + c
    return acc


def sincos(x: Array) -> tuple[Array, Array]:
    """``(sin x, cos x)`` from one range reduction (no custom derivative; see :func:`sin`)."""
    n = jnp.round(x * _TWO_OVER_PI)
    r = ((x - n * _PIO2_1) - n * _PIO2_2) - n * _PIO2_3
    z = r * r
    s = r + r * z * _horner(z, _S)
    c = 1.0 - 0.5 * z + z * z * _horner(z, _C)
    q = n - 4.0 * jnp.floor(0.25 * n)  # n mod 4, exact for integer n (no fmod call)
    sin_x = jnp.where(q == 0, s, jnp.where(q == 1, c, jnp.where(q == 2, -s, -c)))
    cos_x = jnp.where(q == 0, c, jnp.where(q == 1, -s, jnp.where(q == 2, -c, s)))
    return jnp.clip(sin_x, -1.0, 1.0), jnp.clip(cos_x, -1.0, 1.0)


@jax.custom_jvp
def _sin(x: Array) -> Array:
    return sincos(x)[0]


@jax.custom_jvp
def _cos(x: Array) -> Array:
    return sincos(x)[1]


#: ``sin x`` and ``cos x`` (see module docstring) behind a ``jit`` boundary: traced once per
#: argument signature and reused, where a bare ``custom_jvp`` is re-traced at every call and
#: again by every batching rule it passes through (a closed loop calls them hundreds of times).
sin = jax.jit(_sin)
cos = jax.jit(_cos)


@_sin.defjvp
def _sin_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    return sin(x), cos(x) * dx


@_cos.defjvp
def _cos_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    return cos(x), -sin(x) * dx
