"""Memory-bounded execution of a batch of scenarios: chunks of one compiled shape.

:func:`run_chunked` splits the leading batch axis ``B`` into chunks of ``chunk_size`` lanes (the
last one padded by repeating its last lane, so every chunk has the same shape and the function
compiles once), runs each chunk as one ``jit(vmap(...))`` call, and hands every finished chunk to
``on_chunk`` (to store it, report progress) before the next one starts. In ``metrics_only`` mode
the lanes run :func:`jaxugv.online.simulate_metrics`: nothing of size ``T`` is kept, so peak
memory is bounded by the chunk, whatever the grid size. Lanes are independent, so results do not
depend on the chunk size (tested).
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial

import jax
import numpy as np

from jaxugv.metrics import summarise
from jaxugv.online import simulate_metrics
from jaxugv.rollout import Problem, ScenarioParams, simulate


def _axes(shared: tuple[bool, ...]) -> ScenarioParams:
    return ScenarioParams(*(None if is_shared else 0 for is_shared in shared))


@partial(jax.jit, static_argnums=(0, 2, 3, 4))
def _metrics_batch(problem, params, shared, saturation_tail, safety_radius):
    one = partial(
        simulate_metrics, problem, saturation_tail=saturation_tail, safety_radius=safety_radius
    )
    return jax.vmap(one, in_axes=(_axes(shared),))(params)


@partial(jax.jit, static_argnums=(0, 2, 3, 4))
def _full_batch(problem, params, shared, saturation_tail, safety_radius):
    def one(p):
        traj = simulate(problem, p)
        return traj, summarise(traj, p, saturation_tail, safety_radius)

    return jax.vmap(one, in_axes=(_axes(shared),))(params)


def batch_size(params: ScenarioParams) -> int:
    """``B``, the leading axis of the batched fields."""
    return int(np.shape(params.s0)[0])


def take_lanes(params: ScenarioParams, lanes: np.ndarray) -> ScenarioParams:
    """The lanes ``lanes`` of a batch (plain-number fields are shared and kept as they are)."""
    return ScenarioParams(
        *(f if isinstance(f, int | float) else np.asarray(f)[lanes] for f in params)
    )


def run_chunked(
    problem: Problem,
    params: ScenarioParams,
    *,
    chunk_size: int | None = None,
    metrics_only: bool = True,
    saturation_tail: int = 100,
    safety_radius: float = 0.5,
    on_chunk: Callable[[int, np.ndarray, dict], None] | None = None,
    skip: Callable[[int], dict | None] | None = None,
):
    """Run a batch in chunks; return ``(metrics {name: [B, N]}, trajectory or None)``.

    ``on_chunk(index, lanes, metrics)`` is called after each chunk with numpy metrics of its
    real lanes. ``skip(index)`` may return the metrics of a chunk finished earlier (resume):
    that chunk is not recomputed. Trajectories (``metrics_only=False``) are gathered on the host.
    """
    n = batch_size(params)
    chunk = n if chunk_size is None else max(1, min(int(chunk_size), n))
    shared = tuple(isinstance(f, int | float) for f in params)
    metrics, trajs = [], []
    for index, start in enumerate(range(0, n, chunk)):
        lanes = np.arange(start, min(start + chunk, n))
        done = skip(index) if skip is not None else None
        if done is not None and metrics_only:
            metrics.append(done)
            continue
        padded = np.concatenate([lanes, np.full(chunk - len(lanes), lanes[-1])])
        sub = take_lanes(params, padded)
        if metrics_only:
            out = _metrics_batch(problem, sub, shared, saturation_tail, safety_radius)
        else:
            traj, out = _full_batch(problem, sub, shared, saturation_tail, safety_radius)
            trajs.append(jax.tree.map(lambda a: np.asarray(a)[: len(lanes)], traj))
        out = {k: np.asarray(v)[: len(lanes)] for k, v in jax.device_get(out).items()}
        if on_chunk is not None:
            on_chunk(index, lanes, out)
        metrics.append(out)
    merged = {k: np.concatenate([m[k] for m in metrics]) for k in metrics[0]}
    traj = None if metrics_only else jax.tree.map(lambda *a: np.concatenate(a), *trajs)
    return merged, traj
