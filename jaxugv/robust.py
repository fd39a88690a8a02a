"""The disturbance player of the robust min-max NMPC (thesis 2.2.5-2.2.6, SPEC §3).

The game is ``min_u max_w J - gamma ∫ |w|^2 dt`` on the prediction model. By theorem 6 one costate
serves both players, and because ``f`` is affine in ``w`` the maximiser of the joint Hamiltonian is

    w* = D(s)' lam / (2 gamma),      D = df/dw   (for the UGV: w* = (lam2, lam3) / (2 gamma)),

projected on the box ``|w_i| <= w_bound_i`` when a bound is configured (``inf`` = no bound, as in
2.2.6). We carry ``inv_gamma = 1/gamma`` so that plain NMPC is the same code path with
``inv_gamma = 0`` (then ``w* = 0``), and ideal / nominal / robust scenarios share one batch.

The ``-gamma |w|^2`` term does not depend on ``s`` or ``u``: it changes neither the costate equation
nor ``u*``, so :func:`jaxugv.pmp.hamiltonian` leaves it out.
"""

from __future__ import annotations

import jax.numpy as jnp

from jaxugv._types import Array


def worst_case_disturbance(d_lam: Array, inv_gamma: Array, w_bound: Array) -> Array:
    """Saddle-point disturbance ``w* = clip(inv_gamma * D' lam / 2, -w_bound, w_bound)`` [nw].

    ``d_lam = D(s)' lam = d(lam' f)/dw`` (computed by :func:`jaxugv.pmp.saddle_point`).
    """
    return jnp.clip(0.5 * inv_gamma * d_lam, -w_bound, w_bound)
