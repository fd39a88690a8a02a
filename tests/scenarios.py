"""Small builders of closed-loop scenarios for the tests (thesis parameters by default)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import jaxugv

THESIS_REF = (20.0, 0.0, np.pi / 6)
ROBUST_REF = (10.0, 0.0, np.pi / 6)


def scenario(
    n_agents: int = 1,
    *,
    w=(0.0, 0.0),
    inv_gamma: float = 0.0,
    master_ref=THESIS_REF,
    Q=(10000.0, 500.0, 200.0),
    R=(15.0, 15.0),
    P=(30.0, 50.0, 50.0),
    w_bound=(np.inf, np.inf),
) -> jaxugv.ScenarioParams:
    """:class:`jaxugv.ScenarioParams` of the thesis set-up (initial states 5, 5.1, ...)."""
    f = lambda v: jnp.asarray(np.asarray(v, dtype=np.float64))
    s0 = np.stack([[5.0 + 0.1 * i, 0.0, 0.0] for i in range(n_agents)])
    tile = lambda v: f(np.tile(np.asarray(v, dtype=np.float64), (n_agents, 1)))
    return jaxugv.ScenarioParams(
        s0=f(s0),
        master_ref=f(master_ref),
        Q=tile(Q),
        R=tile(R),
        P=tile(P),
        w=f(w),
        inv_gamma=f(inv_gamma),
        w_bound=f(w_bound),
        u_max=f(20.0),
        tp=f(0.1),
        ts=f(0.01),
        formation_radius=f(3.0),
    )


def stack(items: list[jaxugv.ScenarioParams]) -> jaxugv.ScenarioParams:
    """Stack scenarios on a leading batch axis."""
    return jax.tree.map(lambda *a: jnp.stack(a), *items)


simulate = jax.jit(jaxugv.simulate, static_argnums=0)


def assert_lane_is_its_solo_run(problem, batch, b: int, item, names=("s",)) -> None:
    """Lane ``b`` of ``simulate_batch(problem, ...)`` is ``item`` simulated alone, bit for bit:
    the batch is a ``vmap``, so no lane reads another (a diverged or a padded one included)."""
    solo = simulate(problem, item)
    for name in names:
        np.testing.assert_array_equal(
            np.asarray(getattr(batch, name)[b]), np.asarray(getattr(solo, name)), err_msg=name
        )
