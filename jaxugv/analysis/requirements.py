"""Requirements as robustness values (issue 24): a number that is negative exactly when the
closed loop violates the requirement, the quantity a falsifier minimises.

With positions ``p_i(t_k)`` (``model.position``), references ``r_i(t_k)``, ``t_k = k Ts``:

- ``safety``:   ``rho = min_k min_{i != j} |p_i - p_j| - d_safe`` (``threshold = d_safe``;
  ``+inf`` for one agent: no pair);
- ``settling``: ``rho = eps - max_{t_k >= T_s} max_i |p_i - position(r_i)|`` (``threshold = eps``:
  every agent at its reference after ``T_s``, the followers in their slots, the master at its);
- ``heading``:  ``rho = theta_max - max_{t_k >= T_s} max_i |theta_i - theta_ref_i|``.

Each is a fold over the samples (:func:`running`: ``acc <- update(acc, log)``, then
``finish(acc)``), so it runs inside the closed loop's scan at ``O(N)`` memory
(:func:`jaxugv.sim.rollout.fold_samples`, :func:`jaxugv.analysis.gradients.fold_closed_loop`),
or over a stored trajectory (:func:`robustness`).

**Smooth values** (``tau > 0``, for gradients): the ``min`` / ``max`` over the samples and over
the agents become ``-tau logsumexp(-x / tau)`` / ``tau logsumexp(x / tau)`` over their ``n``
terms; safety's distance to the closest other agent stays an exact minimum (its sub-gradient is
the closest pair's). The smooth maximum lies in ``[max, max + tau log n]``, the smooth minimum
in ``[min - tau log n, min]``, so the smooth ``rho`` is below the exact one by at most ``tau
log n`` per reduction: a conservative value. A falsifier follows its gradient and decides with
the exact value (``tau = 0``: ``jnp.min`` / ``jnp.max``, whose sub-gradient picks the extreme
term).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
from jax import lax

from jaxugv._types import Array
from jaxugv.formation.geometry import distances_to_others, safe_norm
from jaxugv.models.model import Model

REQUIREMENTS = ("safety", "settling", "heading")


@dataclass(frozen=True)
class Requirement:
    """One requirement of the module docstring: ``name``, its ``threshold`` (``d_safe``,
    ``eps`` or ``theta_max``) and, for ``settling`` and ``heading``, ``settle_time`` ``T_s``."""

    name: str
    threshold: float
    settle_time: float = 0.0

    def __post_init__(self):
        if self.name not in REQUIREMENTS:
            raise ValueError(
                f"requirement {self.name!r}: expected one of {', '.join(REQUIREMENTS)}"
            )
        if not self.threshold > 0:
            raise ValueError(f"requirement {self.name!r}: threshold {self.threshold!r} must be > 0")
        if self.settle_time < 0:
            raise ValueError(f"requirement {self.name!r}: settle_time {self.settle_time!r} < 0")


def _soft_max(x: Array, tau: float, axis=None) -> Array:
    return jnp.max(x, axis=axis) if tau == 0 else tau * jax.nn.logsumexp(x / tau, axis=axis)


def _soft_min(x: Array, tau: float, axis=None) -> Array:
    return -_soft_max(-x, tau, axis=axis)


def _combine(acc: Array, x: Array, tau: float, largest: bool) -> Array:
    """``max(acc, x)`` (``min``) of a running reduction, smooth for ``tau > 0``."""
    both = jnp.stack([acc, x])
    return _soft_max(both, tau, axis=0) if largest else _soft_min(both, tau, axis=0)


def sample_value(req: Requirement, log, model: Model) -> Array:
    """The per-agent quantity ``[N]`` of one sample that the requirement reduces over time:
    the distance to the closest other agent (safety), the position error (settling), the
    heading error (heading)."""
    if req.name == "safety":
        return jnp.min(distances_to_others(model.position(log.s)), axis=-1)
    if req.name == "settling":
        return safe_norm(model.position(log.s) - model.position(log.ref))
    theta = model.states.index("theta")
    return jnp.abs(log.s[..., theta] - log.ref[..., theta])


def running(
    req: Requirement, model: Model, n_agents: int, ts: float, tau: float = 0.0, threshold=None
):
    """``(acc0, update, finish)`` of the requirement's fold over the samples: ``acc = (k,
    reduced [N])``; ``finish(acc)`` is ``rho`` (module docstring). ``threshold`` (a traced
    number) replaces ``req.threshold``, so one compiled fold serves every threshold."""
    threshold = req.threshold if threshold is None else threshold
    safety = req.name == "safety"
    empty = jnp.inf if safety else -jnp.inf  # the reduction's identity: no sample yet
    acc0 = (jnp.int32(0), jnp.full(n_agents, empty))
    # t_k = k Ts >= T_s; the guard keeps a sample that lies on T_s (k Ts rounds)
    first = 0 if safety else max(math.ceil(req.settle_time / ts - 1e-9), 0)

    def update(acc, log):
        k, reduced = acc
        x = sample_value(req, log, model)
        new = _combine(reduced, x, tau, largest=not safety)
        return k + 1, jnp.where(k >= first, new, reduced)

    def finish(acc):
        reduced = acc[1]
        if safety:
            return _soft_min(reduced, tau) - threshold
        return threshold - _soft_max(reduced, tau)

    return acc0, update, finish


def robustness(req: Requirement, traj, model: Model, ts: float, tau: float = 0.0) -> Array:
    """``rho`` of a stored trajectory (``s, ref [T, N, nx]``), by the same fold as in the loop."""
    acc0, update, finish = running(req, model, traj.s.shape[1], ts, tau)
    acc, _ = lax.scan(lambda a, log: (update(a, log), None), acc0, traj)
    return finish(acc)


def falsified(rho: Array) -> Array:
    """Whether the requirement is violated: ``rho < 0``."""
    return rho < 0
