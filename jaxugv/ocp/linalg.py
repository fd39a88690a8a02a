"""Dense linear solves that are safe on sharded CPU programs.

:func:`solve` is ``jnp.linalg.solve`` (LAPACK on the CPU, cuSOLVER on a GPU) except where
several CPU devices share the host's thread pool; there it is :func:`eliminate`, Gaussian
elimination with partial pivoting, ``A X = B``, as two
``lax.fori_loop`` passes (elimination on ``[A | B]``, then back substitution): ``O(n^3)``,
exact to rounding like LU. Why not ``jnp.linalg.solve``: on the CPU, jaxlib's batched LU
(``lapack_dgetrf_ffi``) splits a large enough batch over the intra-op thread pool and waits for
it; with the CPU cores exposed as JAX devices (:mod:`jaxugv.runtime.host`) every pool thread
already runs a device's program, so two sharded chunks wait on each other forever (measured
with jax 0.10: a ``shard_map`` over 2 CPU devices of 4 agents' 51 x 51 multiple-shooting
Newton systems hangs at 0 % CPU in ``ParallelBatchMap``, and so did the 3 x 3 single-shooting
Newton steps of 10,000 agents split over 2 CPU devices, which therefore use :func:`eliminate`:
``jaxugv.ocp.pmp.solve_shooting(lapack=False)``). Pure XLA code cannot deadlock and
runs unchanged on GPUs; at the sizes of :mod:`jaxugv.ocp.multishoot` (``n <= ~200``) it costs
about as much as the Jacobian it solves with (measured: the Tp = 1, M = 10 closed loop runs
about 2x slower than with LAPACK on one device, hence the dispatch).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from jaxugv._types import Array


def lapack_may_deadlock() -> bool:
    """Whether JAX exposes several CPU devices (the pool-sharing case of the module docstring).

    Decided at trace time from the default backend; a process's device set does not change.
    """
    return jax.default_backend() == "cpu" and jax.local_device_count() > 1


def solve(A: Array, B: Array) -> Array:
    """``X = A^-1 B`` for ``A [n, n]`` and ``B [n]`` or ``[n, k]``: LAPACK / cuSOLVER, or
    :func:`eliminate` where :func:`lapack_may_deadlock`."""
    return eliminate(A, B) if lapack_may_deadlock() else jnp.linalg.solve(A, B)


def solve_linear(A: Array, y: Array) -> Array:
    """``A^-1 y`` as a function JAX can transpose in ``y`` (the tangent solve of
    ``lax.custom_root``, transposed by reverse-mode autodiff): :func:`solve`'s dispatch, with
    :func:`eliminate` applied to the identity (``A^-1`` from ``A`` alone, then a matrix
    product): eliminating on ``[A | y]`` would divide by entries that depend on ``y``."""
    if lapack_may_deadlock():
        return eliminate(A, jnp.eye(A.shape[-1], dtype=A.dtype)) @ y
    return jnp.linalg.solve(A, y)


def eliminate(A: Array, B: Array) -> Array:
    """``X = A^-1 B`` for ``A [n, n]`` and ``B [n]`` or ``[n, k]`` (vmap for batches).

    A singular ``A`` gives non-finite entries (a zero pivot), never an exception: callers
    test finiteness, as they do for a diverging iteration.
    """
    n = A.shape[-1]
    vector = B.ndim == 1
    aug = jnp.concatenate([A, B[:, None] if vector else B], axis=1)
    rows = jnp.arange(n)

    def eliminate(j, aug):
        col = jnp.abs(aug[:, j])
        pivot = jnp.argmax(jnp.where(rows >= j, col, -1.0))
        row_j, row_p = aug[j], aug[pivot]
        aug = aug.at[pivot].set(row_j).at[j].set(row_p)  # swap rows j and pivot
        factors = jnp.where(rows > j, aug[:, j] / aug[j, j], 0.0)
        return aug - factors[:, None] * aug[j][None, :]

    aug = lax.fori_loop(0, n, eliminate, aug)
    U, Y = aug[:, :n], aug[:, n:]

    def substitute(k, X):  # row i = n - 1 - k; rows > i of X are solved, the others zero
        i = n - 1 - k
        return X.at[i].set((Y[i] - U[i] @ X) / U[i, i])

    X = lax.fori_loop(0, n, substitute, jnp.zeros_like(Y))
    return X[:, 0] if vector else X
