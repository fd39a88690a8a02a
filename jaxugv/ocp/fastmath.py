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

``arctan`` (fdlibm's ``s_atan.c`` reduction and polynomial, within an ulp of libm) serves the
thesis model's formation references: XLA's own CPU ``atan`` rounds some arguments an ulp apart
at width 1 and in wider arrays, so a batch lane's references could differ from its solo run's.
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


# fdlibm's s_atan.c: atan(x) = atan(c) + atan((x - c) / (1 + x c)) about c = 0, 1/2, 1, 3/2 and
# infinity, then an odd minimax polynomial on |t| <= 7/16 (hi + lo parts of atan(c)).
_ATAN_HI = (4.63647609000806093515e-01, 7.85398163397448278999e-01,
            9.82793723247329054082e-01, 1.57079632679489655800e00)  # fmt: skip
_ATAN_LO = (2.26987774529616870924e-17, 3.06161699786838301793e-17,
            1.39033110312309984516e-17, 6.12323399573676603587e-17)  # fmt: skip
_AT_EVEN = (3.33333333333329318027e-01, 1.42857142725034663711e-01,
            9.09088713343650656196e-02, 6.66107313738753120669e-02,
            4.97687799461593236017e-02, 1.62858201153657823623e-02)  # fmt: skip
_AT_ODD = (-1.99999999998764832476e-01, -1.11111104054623557880e-01,
           -7.69187620504482999495e-02, -5.83357013379057348645e-02,
           -3.65315727442169155270e-02)  # fmt: skip


def _arctan(x: Array) -> Array:
    """``atan x`` within about an ulp of libm (fdlibm's reduction and polynomial), in plain
    elementwise operations: the same bits whatever the array's shape, which XLA's own ``atan``
    on the CPU does not give (a width-1 array rounded one quotient of the thesis' formation
    references an ulp apart from wider ones, and so a batch lane apart from its solo run)."""
    ax = jnp.abs(x)
    band = sum((ax >= c).astype(jnp.int32) for c in (0.4375, 0.6875, 1.1875, 2.4375))
    t = jnp.select(
        [band == 0, band == 1, band == 2, band == 3],
        [ax, (2.0 * ax - 1.0) / (2.0 + ax), (ax - 1.0) / (ax + 1.0), (ax - 1.5) / (1.0 + 1.5 * ax)],
        -1.0 / ax,
    )
    z = t * t
    w = z * z
    s = z * _horner(w, _AT_EVEN) + w * _horner(w, _AT_ODD)
    pick = lambda parts: jnp.select([band == k for k in (1, 2, 3)], list(parts[:3]), parts[3])
    r = jnp.where(band == 0, t - t * s, pick(_ATAN_HI) - ((t * s - pick(_ATAN_LO)) - t))
    return jnp.copysign(r, x)


@jax.custom_jvp
def _arctan_differentiable(x: Array) -> Array:
    return _arctan(x)


#: ``atan x`` (:func:`_arctan`) with ``d atan = dx / (1 + x^2)``, behind a ``jit`` boundary
arctan = jax.jit(_arctan_differentiable)


@_arctan_differentiable.defjvp
def _arctan_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    return arctan(x), dx / (1.0 + x * x)
