"""The UGV model of thesis 2.1 (SPEC §1) as a :class:`jaxugv.models.model.Model`, and the RK4 step.

Every model in jaxugv is one vector field ``f(s, u, w, d) -> sdot``: state ``s [nx]``, control
``u [nu]``, disturbance ``w [nw]``, and an exogenous additive term ``d [nx]`` held constant over a
step or a horizon (zeros for the bare model; the APF push of thesis 3.3 enters here). The solver
only relies on ``f`` being affine in ``u`` and in ``w``; a second vehicle is
:mod:`jaxugv.models.unicycle`.

The thesis model reads theta as a polar angle: its planar position is ``(x, x tan(theta))``, a
formation slot ``(xr, yr)`` is tracked as ``(xr, 0, atan(yr / xr))`` (SPEC §5; ``atan``, not
``atan2``, as in the thesis code: a slot with ``xr < 0`` has no exact representation anyway),
and the APF force's x component is added to the x equation (thesis 3.3).
"""

from __future__ import annotations

from collections.abc import Callable

import jax.numpy as jnp
import numpy as np

from jaxugv._types import Array
from jaxugv.models.model import Model, register
from jaxugv.ocp.fastmath import arctan, cos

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


def thesis_slot_reference(slots: Array, master: Array) -> Array:
    """Reference states ``(xr, 0, atan(yr / xr)) [K, 3]`` of slots ``(xr, yr) [K, 2]`` (``atan``
    of :mod:`jaxugv.ocp.fastmath`: the same bits in every program, so a batch lane's references
    are its solo run's)."""
    xr, yr = slots[:, 0], slots[:, 1]
    safe_xr = jnp.where(xr == 0.0, jnp.finfo(xr.dtype).tiny, xr)  # 0/0 would be NaN
    return jnp.stack([xr, jnp.zeros_like(xr), arctan(yr / safe_xr)], axis=-1)


def thesis_initial_states(n_agents: int) -> np.ndarray:
    """Thesis initial states ``(5, 0, 0), (5.1, 0, 0), ...`` [N, 3] (SPEC §5)."""
    return np.stack([[5.0 + 0.1 * i, 0.0, 0.0] for i in range(n_agents)])


def thesis_channels(Q, R, P, heading_ref: float = 0.0) -> dict:
    """Linearised channel games of the UGV about a reference at rest (SPEC §3):
    ``theta`` (``A = 0, B = D = 1``) and ``xv`` (``A = [[0, 1], [0, 0]], B = [0, cos(theta_ref)]',
    D = [0, 1]'``), each with its diagonal weights ``(Qc, Rc, Pc)``."""
    return {
        "theta": ([[0.0]], [[1.0]], [[1.0]], [Q[2]], [R[1]], [P[2]]),
        "xv": (
            [[0.0, 1.0], [0.0, 0.0]],
            [[0.0], [np.cos(heading_ref)]],
            [[0.0], [1.0]],
            list(Q[:2]),
            [R[0]],
            list(P[:2]),
        ),
    }


THESIS = register(
    Model(
        name="thesis",
        states=("x", "v", "theta"),
        controls=("F", "omega"),
        disturbances=("w1", "w2"),
        vector_field=ugv,
        position=planar_position,
        heading=2,
        slot_reference=thesis_slot_reference,
        apf_states=(0, None),  # the x component on the x equation (thesis 3.3)
        consumption_control=0,
        Q=(10000.0, 500.0, 200.0),
        R=(15.0, 15.0),
        P=(30.0, 50.0, 50.0),  # SPEC §2 (the listing's 500 for agent 6 is a typo)
        master_ref=(10.0, 0.0, float(np.pi / 6)),
        initial_states=thesis_initial_states,
        channels=thesis_channels,
        lanes_last=True,
    )
)
