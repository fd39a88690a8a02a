"""jaxugv.ocp.fastmath: polynomial float64 sin / cos against numpy (libm) and their derivatives."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import jaxugv  # noqa: F401  (enables float64)
from jaxugv.ocp import fastmath

_sin = jax.jit(fastmath.sin)
_cos = jax.jit(fastmath.cos)
# First and second derivatives through the custom_jvp rules, elementwise.
_d = lambda f: jax.jit(jax.vmap(jax.grad(f)))
_dd = lambda f: jax.jit(jax.vmap(jax.grad(jax.grad(f))))


def _grid_small():
    """Dense grid on [-10, 10] plus the quadrant boundaries n pi/4 (where the select switches)."""
    x = np.linspace(-10.0, 10.0, 200_001)
    k = np.arange(-12, 13)
    edges = np.concatenate(
        [k * np.pi / 4, np.nextafter(k * np.pi / 4, np.inf), np.nextafter(k * np.pi / 4, -np.inf)]
    )
    return np.concatenate([x, edges, [0.0, -0.0, 1e-300, 5e-324]])


def _grid_large(seed=0):
    rng = np.random.default_rng(seed)
    return np.concatenate(
        [rng.uniform(-1e5, 1e5, 200_000), np.pi / 2 * np.arange(-63_000, 63_000, 997)]
    )  # near n pi/2


def test_sin_cos_match_numpy_on_small_arguments():
    x = _grid_small()
    # 4e-16 ~ 2 ulp of values near 1: fdlibm's kernels are < 1 ulp, numpy's libm < 1 ulp.
    np.testing.assert_allclose(np.asarray(_sin(x)), np.sin(x), rtol=0, atol=4e-16)
    np.testing.assert_allclose(np.asarray(_cos(x)), np.cos(x), rtol=0, atol=4e-16)
    assert np.asarray(_sin(jnp.asarray(0.0))) == 0.0 and np.asarray(_cos(jnp.asarray(0.0))) == 1.0


def test_sin_cos_match_numpy_up_to_1e5():
    x = _grid_large()
    # Cody-Waite with pi/2 in three parts is exact for |n| < 2^20 (|x| < ~1.6e6), so the result
    # stays within a few ulp (observed 2.2e-16). 1e-12 is what the brief asks; it still catches a
    # naive one-constant reduction x - n * fl(pi/2), off by n * 6e-17 ~ 4e-12 at |x| = 1e5.
    np.testing.assert_allclose(np.asarray(_sin(x)), np.sin(x), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(_cos(x)), np.cos(x), rtol=0, atol=1e-12)


def test_derivatives():
    x = np.concatenate([np.linspace(-10.0, 10.0, 2001), [1e4, -3e4, 12345.678]])
    # custom_jvp: d sin = cos, d cos = -sin, as accurate as the values themselves.
    np.testing.assert_allclose(np.asarray(_d(fastmath.sin)(x)), np.cos(x), rtol=0, atol=4e-16)
    np.testing.assert_allclose(np.asarray(_d(fastmath.cos)(x)), -np.sin(x), rtol=0, atol=4e-16)
    # Second derivatives: the jvp rules' coefficient comes from the plain ``sincos`` (not the
    # custom_jvp functions), so d2 is the derivative of the minimax kernel polynomials: a few
    # ulp worse (observed 7.8e-16; third derivatives 5.6e-14). 2e-15 ~ 10 ulp of 1.
    np.testing.assert_allclose(np.asarray(_dd(fastmath.sin)(x)), -np.sin(x), rtol=0, atol=2e-15)
    np.testing.assert_allclose(np.asarray(_dd(fastmath.cos)(x)), -np.cos(x), rtol=0, atol=2e-15)
    # Chain rule through a composite, forward and reverse mode agree with the analytic one.
    g = lambda t: fastmath.sin(3.0 * t) * fastmath.cos(t**2)
    dg = lambda t: 3 * np.cos(3 * t) * np.cos(t**2) - 2 * t * np.sin(3 * t) * np.sin(t**2)
    t = np.linspace(-3.0, 3.0, 101)
    # Products of O(1..10) terms: a few ulp of 10.
    np.testing.assert_allclose(np.asarray(jax.vmap(jax.grad(g))(t)), dg(t), rtol=0, atol=1e-14)
    np.testing.assert_allclose(
        np.asarray(jax.vmap(lambda s: jax.jvp(g, (s,), (1.0,))[1])(t)), dg(t), rtol=0, atol=1e-14
    )


def test_finite_and_bounded_for_huge_arguments():
    x = np.array([1e12, -1e12, 3.7e12, 1e12 + 0.5, 2.0**40, 1e13, 1e14, 1e15])
    for f in (_sin, _cos):
        y = np.asarray(f(x))
        assert np.all(np.isfinite(y))
        assert np.all(np.abs(y) <= 1.0)
        # Degraded but meaningful: at 1e12 the reduction loses ~ulp(1e12) = 1.2e-4 of r.
    np.testing.assert_allclose(np.asarray(_sin(x[:5])), np.sin(x[:5]), rtol=0, atol=1e-3)
    np.testing.assert_allclose(np.asarray(_cos(x[:5])), np.cos(x[:5]), rtol=0, atol=1e-3)
    dy = np.asarray(_d(fastmath.sin)(x))
    assert np.all(np.isfinite(dy)) and np.all(np.abs(dy) <= 1.0)


def test_finite_and_bounded_beyond_1e16():
    # beyond the exact-reduction range the values are inaccurate but must stay finite, |y| <= 1
    x = np.array([1e17, 1e20, 1e50, 1e300])
    for f in (_sin, _cos):
        y = np.asarray(f(x))
        assert np.all(np.isfinite(y)) and np.all(np.abs(y) <= 1.0)


def test_arctan_within_an_ulp_of_numpy_and_shape_independent():
    rng = np.random.default_rng(3)
    edges = np.array([0.4375, 0.6875, 1.1875, 2.4375])  # where the reduction switches
    edges = np.concatenate([edges, np.nextafter(edges, 0.0), np.nextafter(edges, np.inf)])
    x = np.concatenate(
        [rng.uniform(-3, 3, 100_000), 10 * rng.standard_cauchy(50_000), edges, -edges]
    )
    x = np.concatenate([x, [0.0, 1e-300, 1e300, np.inf, -np.inf]])
    got = np.asarray(fastmath.arctan(x))
    # fdlibm's atan is within 1 ulp; glibc's (numpy) is correctly rounded almost everywhere
    ulps = np.abs(got - np.arctan(x)) / np.spacing(np.maximum(np.abs(np.arctan(x)), 1e-300))
    assert ulps.max() <= 1.0
    assert np.signbit(np.asarray(fastmath.arctan(-0.0))) and np.isnan(fastmath.arctan(np.nan))
    # the same bits as a scalar, a width-1 array and inside any vector (XLA's own atan is not)
    few = x[:64]
    alone = np.array([float(fastmath.arctan(jnp.float64(v))) for v in few])
    width1 = np.array([float(fastmath.arctan(jnp.full((1,), v))[0]) for v in few])
    np.testing.assert_array_equal(alone, got[:64])
    np.testing.assert_array_equal(width1, got[:64])
    # d atan = dx / (1 + x^2)
    t = np.linspace(-5.0, 5.0, 1001)
    np.testing.assert_allclose(np.asarray(_d(fastmath.arctan)(t)), 1 / (1 + t * t), rtol=1e-15)
