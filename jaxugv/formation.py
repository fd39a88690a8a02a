"""Leader-follower formation of thesis 3.2.1 (SPEC §5): polygon slots around the master.

Agent 0 is the master and tracks the master reference. Follower ``i = 1..N-1`` tracks slot
``k = i`` of a regular polygon with ``N - 1`` vertices (the pentagon for six agents) of radius
``rho`` around the master's **current** state ``(x0, theta0)``, held over the horizon:

    xr  = x0 + rho cos(theta0 + 2 pi k / (N - 1))
    yr  = x0 tan(theta0) + rho sin(theta0 + 2 pi k / (N - 1))
    vr  = 0,        thr = atan(yr / xr)

``atan`` (not ``atan2``) as in the thesis code: the model reads theta as a polar angle with
``y = x tan(theta)``, so a slot with ``xr < 0`` has no exact representation anyway.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from jaxugv._types import Array


def slot_angles(n_agents: int) -> np.ndarray:
    """Polygon slot angles ``2 pi k / (N - 1)`` for followers ``k = 1..N-1`` [N-1]."""
    k = np.arange(1, n_agents)
    return 2.0 * np.pi * k / max(n_agents - 1, 1)


def formation_references(s: Array, master_ref: Array, radius: Array) -> Array:
    """References ``[N, 3]`` of all agents given their states ``s [N, 3]`` (see module doc)."""
    n_agents = s.shape[0]
    if n_agents == 1:
        return master_ref[None]
    x0, theta0 = s[0, 0], s[0, 2]
    angle = theta0 + jnp.asarray(slot_angles(n_agents), s.dtype)
    xr = x0 + radius * jnp.cos(angle)
    yr = x0 * jnp.tan(theta0) + radius * jnp.sin(angle)
    safe_xr = jnp.where(xr == 0.0, jnp.finfo(xr.dtype).tiny, xr)  # 0/0 would be NaN
    followers = jnp.stack([xr, jnp.zeros_like(xr), jnp.arctan(yr / safe_xr)], axis=-1)
    return jnp.concatenate([master_ref[None], followers])
