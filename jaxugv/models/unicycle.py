"""The planar second-order unicycle (SPEC §10), the physically consistent UGV.

State ``s = (x, y, theta, v)``, control ``u = (a, omega)``, disturbance ``w = (w1, w2)`` on
``(vdot, thetadot)``:

    xdot = v cos(theta)    ydot = v sin(theta)    thetadot = omega + w2    vdot = a + w1

Position ``(x, y)``; the APF force ``(fx, fy)`` is added to ``(xdot, ydot)`` of the prediction
model. A formation slot ``(xr, yr)`` is tracked as ``(xr, yr, theta0, 0)``: at the slot, with the
master's heading, at rest. The costates (``-dH/ds`` by autodiff; closed forms in SPEC §10):

    lam1dot = -2 Qx (x - xr)            lam2dot = -2 Qy (y - yr)
    lam3dot = -2 Qth (theta - thr) + lam1 v sin(theta) - lam2 v cos(theta)
    lam4dot = -2 Qv (v - vr) - lam1 cos(theta) - lam2 sin(theta)

By Brockett's condition no smooth static feedback stabilises the pose: expect a lateral
residual with short horizons (SPEC §10).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from jaxugv._types import Array
from jaxugv.models.model import Model, register
from jaxugv.ocp.fastmath import cos, sin


def unicycle(s: Array, u: Array, w: Array, d: Array) -> Array:
    """``(v cos theta, v sin theta, omega + w2, a + w1) + d``."""
    theta, v = s[2], s[3]
    return jnp.stack([v * cos(theta), v * sin(theta), u[1] + w[1], u[0] + w[0]]) + d


def position(s: Array) -> Array:
    """``(x, y)`` of states ``s [..., 4]``."""
    return s[..., :2]


def slot_reference(slots: Array, master: Array) -> Array:
    """``(xr, yr, theta_master, 0) [K, 4]`` of slots ``[K, 2]``."""
    k = slots.shape[0]
    heading = jnp.broadcast_to(master[2], (k,))
    return jnp.stack([slots[:, 0], slots[:, 1], heading, jnp.zeros_like(heading)], axis=-1)


def initial_states(n_agents: int) -> np.ndarray:
    """Agent ``i`` at ``(-i, 0, 0, 0)``: a column behind the master, at rest [N, 4]."""
    return np.stack([[-float(i), 0.0, 0.0, 0.0] for i in range(n_agents)])


def channels(Q, R, P, heading_ref: float = 0.0) -> dict:
    """Linearised channel games about a pose at rest: ``theta`` (``thetadot = omega + w2``) and
    ``longitudinal`` (position along the heading and ``v``: ``A = [[0, 1], [0, 0]]``,
    ``B = D = [0, 1]'``, weights ``Qx cos^2 + Qy sin^2`` of the heading and ``Qv``). The lateral
    direction is uncontrollable at rest (Brockett) and has no channel."""
    c2, s2 = np.cos(heading_ref) ** 2, np.sin(heading_ref) ** 2
    return {
        "theta": ([[0.0]], [[1.0]], [[1.0]], [Q[2]], [R[1]], [P[2]]),
        "longitudinal": (
            [[0.0, 1.0], [0.0, 0.0]],
            [[0.0], [1.0]],
            [[0.0], [1.0]],
            [Q[0] * c2 + Q[1] * s2, Q[3]],
            [R[0]],
            [P[0] * c2 + P[1] * s2, P[3]],
        ),
    }


UNICYCLE = register(
    Model(
        name="unicycle",
        states=("x", "y", "theta", "v"),
        controls=("a", "omega"),
        disturbances=("w1", "w2"),
        vector_field=unicycle,
        position=position,
        heading=2,
        slot_reference=slot_reference,
        apf_states=(0, 1),
        consumption_control=0,
        Q=(100.0, 100.0, 10.0, 10.0),
        R=(1.0, 1.0),
        P=(10.0, 10.0, 1.0, 1.0),
        master_ref=(10.0, 5.0, 0.0, 0.0),
        initial_states=initial_states,
        channels=channels,
        lanes_last=True,
    )
)
