"""Memory-bounded, sharded execution of a batch of scenarios: chunks of one compiled shape.

:func:`run_chunked` splits the leading batch axis ``B`` into chunks of ``chunk_size`` lanes (the
last one padded by repeating its last lane, so every chunk has the same shape and the function
compiles once), runs each chunk as one compiled ``vmap`` over lanes, and hands every finished
chunk to ``on_chunk`` (to store it, report progress) before the next one starts.

- **Metrics-only** (default): lanes run :func:`jaxugv.sim.online.simulate_metrics`; nothing of size
  ``T`` is kept, so peak memory is bounded by the chunk, whatever the grid size.
- **Trajectories** (``metrics_only=False``): :func:`jaxugv.sim.online.simulate_recorded` keeps every
  ``record_every``-th sample (memory ``O(T / record_every)``); metrics still see every sample.
- **Devices** (:mod:`jaxugv.runtime.sharding`): a chunk is split over ``devices`` local devices
  (default: all) with ``jax.shard_map``; each device runs its lanes' loops independently (no
  collective inside the loop). The chunk is padded to a multiple of the device count; a lone big
  formation has its **agents** split over the devices instead (with neighbour lists), or runs on
  one CPU device (all pairs): :func:`device_plan`; ``Problem.agent_shards`` asks for the split.
  On this 2-core CPU, run with ``XLA_FLAGS=--xla_force_host_platform_device_count=2`` to use
  both cores (a single CPU device runs the vmapped loop on one thread); the same code shards
  over GPUs.
- **Warm runs** (``export_dir``, default off): the chunk program is serialized with
  ``jax.export`` (:mod:`jaxugv.runtime.exported`, sharded programs included), so a later process
  with
  the same structure, code and environment loads it instead of tracing; results are bitwise the
  same.

Lanes are independent, so results do not depend on the chunk size or the device count (tested;
Broyden iteration counts may differ by one where a residual sits at the tolerance, see
:func:`jaxugv.ocp.pmp.solve_shooting`).
"""

from __future__ import annotations

from collections.abc import Callable
from functools import lru_cache, partial

import jax
import numpy as np
from jax.sharding import PartitionSpec as P

from jaxugv.runtime import exported
from jaxugv.runtime.sharding import LANES, over_devices, program_mesh
from jaxugv.sim.metrics import MetricOptions
from jaxugv.sim.online import simulate_metrics, simulate_recorded
from jaxugv.sim.problem import Problem, ScenarioParams, Trajectory, shared_fields
from jaxugv.sim.reporting import listening

exported.serializable(ScenarioParams, Trajectory)  # the chunk function's argument and result


def _axes(shared: tuple[bool, ...]) -> ScenarioParams:
    return ScenarioParams(*(None if is_shared else 0 for is_shared in shared))


@lru_cache(maxsize=64)
def compiled_batch(
    problem: Problem,
    shared: tuple[bool, ...],
    n_devices: int,
    metrics_only: bool = True,
    record_every: int = 1,
    options: MetricOptions = MetricOptions(),
    export_dir: str | None = None,
    report_every: int = 0,
):
    """The jitted chunk function ``params [C, ...] -> metrics`` (or ``(metrics, traj)``).

    Cached per static configuration: every chunk of every call with the same structure reuses
    one compiled executable (values never recompile). With ``export_dir``, the program is
    serialized there (:func:`jaxugv.runtime.exported.cached_export`): a later process with the same
    structure, code and environment loads it instead of tracing. ``report_every > 0``: the
    samples done are reported from inside the scan (:mod:`jaxugv.sim.reporting`); such a program
    holds a host callback, which ``jax.export`` cannot serialize, so it is never exported.
    """
    report = {"options": options, "report_every": report_every}
    if metrics_only:
        one = partial(simulate_metrics, problem, **report)
    else:
        one = partial(simulate_recorded, problem, every=record_every, **report)
    batch = jax.vmap(one, in_axes=(_axes(shared),))
    specs = ScenarioParams(*(P() if is_shared else P(LANES) for is_shared in shared))
    fn = over_devices(batch, n_devices, (specs,))
    if export_dir is None or report_every:
        return fn
    static = {
        "function": "jaxugv.runtime.chunks.compiled_batch",
        "problem": problem,
        "shared": shared,
        "n_devices": n_devices,
        "metrics_only": metrics_only,
        "record_every": record_every,
        "options": options,
    }
    mesh = program_mesh(n_devices, problem.agent_shards)  # the shard_map's mesh, if any
    return exported.cached_export(fn, static, export_dir, mesh)


def batch_size(params: ScenarioParams) -> int:
    """``B``, the leading axis of the batched fields."""
    return int(np.shape(params.s0)[0])


def take_lanes(params: ScenarioParams, lanes: np.ndarray) -> ScenarioParams:
    """The lanes ``lanes`` of a batch (shared fields, :func:`~jaxugv.sim.problem.shared_fields`,
    are kept as they are)."""
    shared = shared_fields(params)
    return ScenarioParams(*(f if s else np.asarray(f)[lanes] for f, s in zip(params, shared)))


def device_count(devices: int | None = None) -> int:
    """Local devices to shard over: ``devices`` (checked) or all of them."""
    available = jax.local_device_count()
    if devices is None:
        return available
    if isinstance(devices, bool) or not isinstance(devices, int) or not 1 <= devices <= available:
        raise ValueError(f"devices = {devices!r}: expected an integer in 1..{available}")
    return devices


#: Agents a device must get before a lone formation's agents are split over the devices or it is
#: kept on one CPU device (:func:`device_plan`; below, the padding copies cost nothing noticeable)
MIN_AGENTS_PER_DEVICE = 64


def device_plan(problem: Problem, n_lanes: int, n_devices: int) -> tuple[Problem, int]:
    """``(problem, lane devices)`` for ``n_lanes`` lanes on ``n_devices`` devices.

    - Agents split by the caller (``Problem.agent_shards > 1``): every lane on those devices.
    - At least as many lanes as devices, or a small formation: the lanes are split (padded to
      a multiple of the device count).
    - Fewer lanes than devices and a big formation (:data:`MIN_AGENTS_PER_DEVICE` agents a
      device or more) with neighbour lists (``Problem.apf.max_neighbors``): the **agents** are
      split over the devices (``agent_shards = n_devices``), every lane on all of them. The
      per-agent solves are then the bulk of a sample (measured on 2 CPU devices, 100 samples of
      the unicycle grid of ``benchmarks/bench_scale.py``, against one device: 1.7-2.1x at
      ``N = 1000``, 1.5-1.8x at ``N = 10,000``; not measured on GPUs).
    - The same with all pairs, on the CPU: one device. The split covers the solves only, and
      every device would still form all ``N^2`` pairs of the formation (``N = 1000``: 4.4 s
      split against 4.6 s on one device, for twice the compile; a padding copy of the lane
      instead: 23.0 s against 16.4 s).
    """
    if problem.agent_shards > 1:  # the caller split the agents: lanes stay together
        return problem, 1
    big = problem.n_agents >= MIN_AGENTS_PER_DEVICE * n_devices
    if n_lanes < n_devices and big:
        if problem.apf.max_neighbors is not None:
            return problem.replace(agent_shards=n_devices), 1
        if jax.default_backend() == "cpu":
            return problem, 1
    return problem, n_devices


def chunk_plan(n_lanes: int, chunk_size: int | None, n_devices: int = 1) -> int:
    """Lanes per compiled call: ``chunk_size`` (or all lanes), at most ``n_lanes``, rounded up to
    a multiple of the device count."""
    chunk = n_lanes if chunk_size is None else max(1, min(int(chunk_size), n_lanes))
    return -(-chunk // n_devices) * n_devices


def map_chunks(
    fn: Callable,
    take: Callable[[np.ndarray], object],
    n_lanes: int,
    chunk: int,
    on_chunk: Callable | None = None,
    skip: Callable[[int], object] | None = None,
) -> list:
    """``fn(take(lanes))`` for consecutive chunks of ``chunk`` lanes of ``0..n_lanes-1``; the
    last chunk is padded by repeating its last lane (one compiled shape) and the padding is cut
    from the outputs (a pytree of arrays with the lane axis first, brought to numpy).

    ``skip(index)`` may return a finished chunk's outputs (resume: not recomputed);
    ``on_chunk(index, lanes, outputs)`` sees every computed chunk before the next one starts.
    Returns the outputs of every chunk, in order.
    """
    outs = []
    for index, start in enumerate(range(0, n_lanes, chunk)):
        lanes = np.arange(start, min(start + chunk, n_lanes))
        done = skip(index) if skip is not None else None
        if done is not None:
            outs.append(done)
            continue
        padded = np.concatenate([lanes, np.full(chunk - len(lanes), lanes[-1])])
        out = jax.device_get(fn(take(padded)))
        out = jax.tree.map(lambda a: np.asarray(a)[: len(lanes)], out)
        if on_chunk is not None:
            on_chunk(index, lanes, out)
        outs.append(out)
    return outs


def run_chunked(
    problem: Problem,
    params: ScenarioParams,
    *,
    chunk_size: int | None = None,
    metrics_only: bool = True,
    record_every: int = 1,
    metric_options: MetricOptions = MetricOptions(),
    devices: int | None = None,
    on_chunk: Callable[[int, np.ndarray, dict], None] | None = None,
    skip: Callable[[int], dict | None] | None = None,
    export_dir: str | None = None,
    on_sample: Callable[[int], None] | None = None,
    report_every: int = 0,
):
    """Run a batch in chunks; return ``(metrics {name: [B, N]}, trajectory or None)``.

    ``on_chunk(index, lanes, metrics)`` is called after each chunk with numpy metrics of its
    real lanes (and ``traj=`` its numpy trajectory when ``metrics_only=False``). ``skip(index)``
    may return what a chunk finished earlier gave (resume): its metrics, or ``(metrics, traj)``
    when trajectories are recorded; that chunk is not recomputed. Trajectories (recorded every
    ``record_every`` samples) are gathered on the host. ``export_dir`` (default: off) keeps the
    serialized chunk program there, so a repeated run skips tracing (:mod:`jaxugv.runtime.exported`;
    results are bitwise the same). ``on_sample(done)`` hears the samples done of the running
    chunk after every ``report_every``-th, from inside its scan (:mod:`jaxugv.sim.reporting`).
    """
    n = batch_size(params)
    problem, n_devices = device_plan(problem, n, device_count(devices))
    chunk = chunk_plan(n, chunk_size, n_devices)
    shared = shared_fields(params)
    report_every = report_every if on_sample is not None else 0
    fn = compiled_batch(
        problem, shared, n_devices, metrics_only, record_every, metric_options, export_dir,
        report_every,
    )  # fmt: skip

    def stored(index, lanes, out):
        if on_chunk is not None:
            extra = {} if metrics_only else {"traj": out[1]}
            on_chunk(index, lanes, out if metrics_only else out[0], **extra)

    with listening(on_sample):
        outs = map_chunks(fn, lambda lanes: take_lanes(params, lanes), n, chunk, stored, skip)
    metrics = outs if metrics_only else [out[0] for out in outs]
    trajs = [] if metrics_only else [out[1] for out in outs]
    merged = {k: np.concatenate([m[k] for m in metrics]) for k in metrics[0]}
    traj = None if metrics_only else jax.tree.map(lambda *a: np.concatenate(a), *trajs)
    return merged, traj
