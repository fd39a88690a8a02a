"""``jaxugv.ocp.linalg``: the LAPACK-free elimination and the lanes-last products against numpy,
lane by lane (``numpy.linalg.solve``, ``@``)."""

import jax.numpy as jnp
import numpy as np
import pytest

from jaxugv.ocp import linalg


def _systems(n, k, lanes, seed=0):
    """``A [n, n, lanes]`` (lane 0 needs a row swap at every column: a zero leading pivot, then
    a permutation; lane 1 is badly scaled) and ``B [n, k, lanes]``."""
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((n, n, lanes))
    A[:, :, 0] = np.eye(n)[::-1] + 1e-3 * np.triu(np.ones((n, n)), 1)
    A[:, :, 1] *= np.logspace(-6, 6, n)[:, None]
    return A, rng.standard_normal((n, k, lanes))


@pytest.mark.parametrize("n", [1, 3, 6, linalg.UNROLL_MAX + 4])  # unrolled rows, then the loops
def test_eliminate_solves_every_trailing_lane(n):
    A, B = _systems(n, 4, 7)
    expected = np.stack([np.linalg.solve(A[..., i], B[..., i]) for i in range(7)], -1)
    X = np.asarray(linalg.eliminate(jnp.asarray(A), jnp.asarray(B)))
    scale = np.abs(expected).max(axis=(0, 1))
    assert np.all(np.abs(X - expected).max(axis=(0, 1)) <= 1e-9 * scale)
    x = np.asarray(linalg.eliminate(jnp.asarray(A[..., 2]), jnp.asarray(B[:, 0, 2])))  # one lane
    np.testing.assert_allclose(x, expected[:, 0, 2], rtol=1e-10, atol=1e-12)


def test_eliminate_flags_a_singular_system_as_non_finite():
    A = jnp.array([[1.0, 2.0, 0.0], [2.0, 4.0, 0.0], [0.0, 0.0, 1.0]])
    assert not np.all(np.isfinite(np.asarray(linalg.eliminate(A, jnp.ones(3)))))


def test_matmul_is_the_product_of_every_lane():
    rng = np.random.default_rng(1)
    A, B, x = (
        rng.standard_normal((3, 4, 5)),
        rng.standard_normal((4, 2, 5)),
        rng.standard_normal((4, 5)),
    )
    AB = np.stack([A[..., i] @ B[..., i] for i in range(5)], -1)
    Ax = np.stack([A[..., i] @ x[..., i] for i in range(5)], -1)
    np.testing.assert_allclose(
        np.asarray(linalg.matmul(jnp.asarray(A), jnp.asarray(B))), AB, rtol=1e-13
    )
    np.testing.assert_allclose(
        np.asarray(linalg.matmul(jnp.asarray(A), jnp.asarray(x))), Ax, rtol=1e-13
    )
