"""The UGV model of thesis 2.1 (SPEC §1) and the RK4 step shared by plant and prediction.

Every model in jaxugv is one vector field ``f(s, u, w, d) -> sdot``: state ``s [nx]``, control
``u [nu]``, disturbance ``w [nw]``, and an exogenous additive term ``d [nx]`` held constant over a
step or a horizon (zeros for the bare model; the APF push of thesis 3.3 enters here). The solver
only relies on ``f`` being affine in ``u`` and in ``w``, so a planar second-order unicycle can be
added later without touching it.
"""

from __future__ import annotations

from collections.abc import Callable

import jax.numpy as jnp

from jaxugv._types import Array
from jaxugv.fastmath import cos

VectorField = Callable[..., Array]


def ugv(s: Array, u: Array, w: Array, d: Array) -> Array:
    """Thesis eqs. 2.7-2.9: ``xdot = v, vdot = u1 cos(theta) + w1, thetadot = u2 + w2`` (+ d)."""
    _, v, theta = s[0], s[1], s[2]
    return jnp.stack([v, u[0] * cos(theta) + w[0], u[1] + w[1]]) + d


def rk4_step(f: VectorField, z: Array, dt: Array, *args) -> Array:
    """One classic Runge-Kutta step of ``zdot = f(z, *args)`` (arguments held: zero-order hold)."""
    k1 = f(z, *args)
    k2 = f(z + 0.5 * dt * k1, *args)
    k3 = f(z + 0.5 * dt * k2, *args)
    k4 = f(z + dt * k3, *args)
    return z + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def planar_position(s: Array) -> Array:
    """Planar position ``(x, x tan(theta))`` of states ``s [..., 3]`` (theta: a polar angle)."""
    x, theta = s[..., 0], s[..., 2]
    return jnp.stack([x, x * jnp.tan(theta)], axis=-1)
