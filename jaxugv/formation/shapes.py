"""Leader-follower formations as data: slot shapes in the master's frame (thesis 3.2.1, SPEC §5).

Agent 0 is the master and tracks the master reference. Follower ``k = 1..N-1`` tracks slot
``k`` of a shape, given as offsets in the master's frame (x forward, y to the left) with unit
spacing and scaled by ``scale`` (the polygon's radius, the spacing of the others), turned by the
master's **current** heading and placed at its current position, held over the horizon:

    p_k = p_0 + scale * rho_k (cos(theta_0 + phi_k), sin(theta_0 + phi_k))

where ``(rho_k, phi_k)`` is offset ``k`` in polar form. The model turns a slot position into a
reference state (:attr:`jaxugv.models.model.Model.slot_reference`). Shapes (:data:`SHAPES`):

- ``polygon`` (default, the thesis): ``rho = 1, phi_k = 2 pi k / (N - 1)`` (pentagon for six);
- ``line`` (abreast): ``(0, +1), (0, -1), (0, +2), (0, -2), ...``;
- ``column``: ``(-1, 0), (-2, 0), ...`` (single file behind the master);
- ``wedge`` (V, master at the apex): ``(-1, +1), (-1, -1), (-2, +2), (-2, -2), ...``;
- ``grid``: ``c = ceil(sqrt(N))`` columns, follower ``k`` at ``(-(k // c), k % c)`` (rows
  behind the master, columns to its left, the master at the front-right corner).

With the thesis model the polygon is exactly SPEC §5 (``xr = x0 + rho cos(theta0 + 2 pi k/5)``,
``yr = x0 tan(theta0) + rho sin(...)``, ``thr = atan(yr / xr)``).
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from jaxugv._types import Array
from jaxugv.models.model import Model

SHAPES = ("polygon", "line", "column", "wedge", "grid")


def slot_angles(n_agents: int) -> np.ndarray:
    """Polygon slot angles ``2 pi k / (N - 1)`` for followers ``k = 1..N-1`` [N-1]."""
    k = np.arange(1, n_agents)
    return 2.0 * np.pi * k / max(n_agents - 1, 1)


def _cartesian_unit_offsets(shape: str, n_agents: int) -> np.ndarray:
    k = np.arange(1, n_agents)
    side = np.where(k % 2 == 1, 1.0, -1.0)  # alternate left, right
    rank = (k + 1) // 2
    if shape == "line":
        return np.stack([np.zeros(len(k)), side * rank], axis=-1)
    if shape == "column":
        return np.stack([-k.astype(float), np.zeros(len(k))], axis=-1)
    if shape == "wedge":
        return np.stack([-rank.astype(float), side * rank], axis=-1)
    if shape == "grid":
        c = math.ceil(math.sqrt(n_agents))
        return np.stack([-(k // c).astype(float), (k % c).astype(float)], axis=-1)
    raise ValueError(f"formation.shape = {shape!r}: expected one of {', '.join(SHAPES)}")


def unit_slots(shape: str, n_agents: int) -> tuple[np.ndarray, np.ndarray]:
    """Slots of ``shape`` at unit scale in polar form ``(rho [N-1], phi [N-1])``."""
    if shape == "polygon":  # native polar form: the thesis' arithmetic exactly
        return np.ones(max(n_agents - 1, 0)), slot_angles(n_agents)
    xy = _cartesian_unit_offsets(shape, n_agents).reshape(-1, 2)
    return np.hypot(xy[:, 0], xy[:, 1]), np.arctan2(xy[:, 1], xy[:, 0])


def slot_offsets(shape: str, n_agents: int, scale: float = 1.0) -> np.ndarray:
    """Slot offsets ``[N-1, 2]`` in the master's frame (x forward, y left) at ``scale``."""
    rho, phi = unit_slots(shape, n_agents)
    return scale * np.stack([rho * np.cos(phi), rho * np.sin(phi)], axis=-1)


def slot_positions(s: Array, scale: Array, model: Model, shape: str = "polygon") -> Array:
    """World positions ``[N-1, 2]`` of the slots around the master's state ``s[0]``."""
    rho, phi = unit_slots(shape, s.shape[0])
    p0 = model.position(s[0])
    heading = 0.0 if model.heading is None else s[0, model.heading]
    angle = heading + jnp.asarray(phi, s.dtype)
    radius = scale * jnp.asarray(rho, s.dtype)
    return jnp.stack([p0[0] + radius * jnp.cos(angle), p0[1] + radius * jnp.sin(angle)], axis=-1)


def formation_references(
    s: Array, master_ref: Array, radius: Array, model: Model, shape: str = "polygon"
) -> Array:
    """References ``[N, nx]`` of all agents given their states ``s [N, nx]`` (module doc);
    ``radius`` is the shape's scale."""
    if s.shape[0] == 1:
        return master_ref[None]
    followers = model.slot_reference(slot_positions(s, radius, model, shape), s[0])
    return jnp.concatenate([master_ref[None], followers])


def grid_offsets(n_agents: int, spacing: float) -> np.ndarray:
    """Offsets ``[N-1, 2]`` of the followers from the master on a square grid of ``spacing``:
    agent ``k`` in row ``k // c`` behind the master and column ``k % c`` to its left, ``c =
    ceil(sqrt(N))`` (the master is cell 0), so every pair is at least ``spacing`` apart."""
    side = max(int(np.ceil(np.sqrt(n_agents))), 1)
    row, col = np.divmod(np.arange(1, n_agents), side)
    return spacing * np.stack([-row, col], axis=-1).astype(np.float64)


def start_states(model: Model, n_agents: int, start: str, radius: float, shape: str,
                 spacing: float) -> np.ndarray:  # fmt: skip
    """Initial states ``[N, nx]``: ``start = "model"``, ``model.initial_states``; ``"slots"``,
    the master there and the followers at their slots of ``shape`` and scale ``radius`` around
    it (``model.slot_reference``: their reference states at ``t_0``); ``"grid"``, the followers
    at :func:`grid_offsets` from the master (also by ``model.slot_reference``)."""
    s = np.asarray(model.initial_states(n_agents), dtype=np.float64)
    if start == "model" or n_agents == 1:
        return s
    master = jnp.asarray(s[0])
    if start == "slots":
        slots = slot_positions(jnp.asarray(s), radius, model, shape)
    else:
        slots = model.position(master)[None] + grid_offsets(n_agents, spacing)
    followers = np.asarray(model.slot_reference(jnp.asarray(slots), master))
    return np.concatenate([s[:1], followers])
