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
    """``X = A^-1 B`` for ``A [n, n, ...]`` and ``B [n, ...]`` or ``[n, k, ...]``: trailing axes
    are lanes, each solved alone (``vmap`` for leading batches; lanes last,
    :mod:`jaxugv.ocp.lanes`, a CPU loop runs over contiguous lanes).

    Small systems (``n`` at most :data:`UNROLL_MAX`, e.g. the ``3 x 3`` blocks of the Riccati
    sweep of :mod:`jaxugv.ocp.multishoot`) are unrolled on a list of rows
    (:func:`_eliminate_rows`: selects, no scatters, so XLA fuses them into a few loops over the
    lanes; measured in the Tp = 1 closed loop, M = 40, B = 64: the sweep's kernels 1.04 M ->
    0.75 M, its time 0.90 -> 0.70 residual evaluations); larger ones run the same steps as two
    ``lax.fori_loop`` passes on ``[A | B]``.
    A singular ``A`` gives non-finite entries (a zero pivot), never an exception: callers
    test finiteness, as they do for a diverging iteration.
    """
    n = A.shape[0]
    vector = B.ndim == A.ndim - 1
    aug = jnp.concatenate([A, B[:, None] if vector else B], axis=1)
    if n <= UNROLL_MAX:
        X = _eliminate_rows([aug[i] for i in range(n)])
        return X[:, 0] if vector else X
    rows = jnp.arange(n).reshape(n, *(1,) * (aug.ndim - 2))  # broadcasts over [n+k, lanes]

    def eliminate(j, aug):
        col = jnp.abs(aug[:, j])
        pivot = jnp.argmax(jnp.where(rows >= j, col, -1.0), axis=0)  # [lanes]
        row_j = aug[j]
        row_p = jnp.take_along_axis(aug, pivot[None, None], axis=0)[0]
        swapped = jnp.where((rows == pivot[None])[:, None], row_j[None], aug)  # row pivot := j
        aug = swapped.at[j].set(row_p)
        factors = jnp.where(rows > j, aug[:, j] / aug[j, j][None], 0.0)
        return aug - factors[:, None] * aug[j][None]

    aug = lax.fori_loop(0, n, eliminate, aug)
    U, Y = aug[:, :n], aug[:, n:]

    def substitute(k, X):  # row i = n - 1 - k; rows > i of X are solved, the others zero
        i = n - 1 - k
        return X.at[i].set((Y[i] - jnp.sum(U[i][:, None] * X, axis=0)) / U[i, i][None])

    X = lax.fori_loop(0, n, substitute, jnp.zeros_like(Y))
    return X[:, 0] if vector else X


def _eliminate_rows(rows: list) -> Array:
    """:func:`eliminate` unrolled on the rows ``[n + k, lanes...]`` of ``[A | B]``: column ``j``'s
    pivot is the first largest ``|a_ij|``, ``i >= j`` (as ``argmax``), swapped in by selects."""
    n = len(rows)
    for j in range(n):
        pivot = jnp.argmax(jnp.stack([jnp.abs(row[j]) for row in rows[j:]]), axis=0)[None]
        chosen = rows[j]
        for i in range(1, n - j):
            chosen = jnp.where(pivot == i, rows[j + i], chosen)
        rest = [jnp.where(pivot == i, rows[j], rows[j + i]) for i in range(1, n - j)]
        rows = rows[:j] + [chosen] + [row - (row[j] / chosen[j])[None] * chosen for row in rest]
    solved = [None] * n
    for i in reversed(range(n)):
        row = rows[i]
        known = (row[m][None] * solved[m] for m in range(i + 1, n))
        solved[i] = (row[n:] - sum(known, jnp.zeros_like(row[n:]))) / row[i][None]
    return jnp.stack(solved)


def matmul(A: Array, B: Array) -> Array:
    """``A B`` per trailing lane for ``A [a, b, ...]`` and ``B [b, ...]`` or ``[b, c, ...]``
    (as :func:`eliminate`'s lanes): products and a sum over ``b``, which XLA fuses into one
    loop over the lanes (a batched ``dot`` of 3 x 3 blocks is slower on the CPU)."""
    if B.ndim == A.ndim - 1:
        return jnp.sum(A * B[None], axis=1)
    return jnp.sum(A[:, :, None] * B[None], axis=1)


#: :func:`eliminate` unrolls its row loops up to this size (larger systems keep the loops, so
#: that a dense multiple-shooting system does not unroll into hundreds of steps)
UNROLL_MAX = 8
