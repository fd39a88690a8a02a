"""The two ways a study is spread over devices (``jax.shard_map``; the same code on CPUs and GPUs).

- :func:`over_devices`, **lanes**: the scenarios of a chunk are independent, so each device
  runs its lanes' closed loops with no collective inside the loop (:mod:`jaxugv.runtime.chunks`);
- :func:`over_agents`, **agents** (a study with fewer lanes than devices, e.g. one big
  formation): inside every sample the per-agent shooting solves are independent given the
  references and APF forces (computed on the whole formation first), so the agents of the
  sample are split over the devices and gathered back. ``Problem.agent_shards`` turns it on;
  :func:`jaxugv.runtime.chunks.device_plan` chooses it for a lone big formation with neighbour
  lists.
  The split solves take their Newton steps without LAPACK (``solve_shooting(lapack=False)``):
  with jaxlib's batched LU, a run of 10,000 unicycles on 2 CPU devices deadlocked, both
  intra-op pool threads waiting in the LU's ``ParallelBatchMap`` for work queued behind them
  (native stacks by ``gdb``; see :mod:`jaxugv.ocp.linalg`).

On this 2-core CPU, ``XLA_FLAGS=--xla_force_host_platform_device_count=2`` exposes both cores as
devices (one device runs a vmapped loop on one thread).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
from jax.sharding import AxisType, NamedSharding
from jax.sharding import PartitionSpec as P

LANES = "lanes"  # mesh axis the batch of scenarios is sharded over
AGENTS = "agents"  # mesh axis the agents of one sample are sharded over


def lane_mesh(n_devices: int) -> jax.sharding.Mesh:
    """The 1-D mesh of the first ``n_devices`` local devices, axis :data:`LANES`."""
    return jax.make_mesh((n_devices,), (LANES,), devices=jax.local_devices()[:n_devices])


def agent_mesh(n_shards: int) -> jax.sharding.Mesh:
    """The 1-D mesh of the first ``n_shards`` local devices, axis :data:`AGENTS`, of ``Auto``
    type: the compiler reshards what the loop hands it (arrays of no particular sharding,
    inside a jitted loop). A ``Problem`` may name more shards than this host has (a plan for
    another machine); running it here is refused, naming the count."""
    if n_shards > jax.local_device_count():
        raise ValueError(
            f"agent_shards = {n_shards}: only {jax.local_device_count()} local devices"
        )
    devices = jax.local_devices()[:n_shards]
    return jax.make_mesh((n_shards,), (AGENTS,), (AxisType.Auto,), devices=devices)


def program_mesh(n_devices: int, agent_shards: int = 1) -> jax.sharding.Mesh | None:
    """The mesh a program of :func:`over_devices` over ``n_devices`` (or, on one device, of a
    problem whose agents are split over ``agent_shards``, :func:`over_agents`) runs on;
    ``None`` for a plain one-device program."""
    if n_devices > 1:
        return lane_mesh(n_devices)
    return agent_mesh(agent_shards) if agent_shards > 1 else None


def over_devices(batch: Callable, n_devices: int, in_specs=P(LANES)) -> Callable:
    """``jit(batch)`` on one device; on several, ``batch`` sharded over their leading lane
    axis with ``jax.shard_map`` (``in_specs``: a prefix pytree of the arguments,
    ``P(LANES)`` for lane-batched leaves, ``P()`` for shared ones; outputs are lane-batched).

    The lane count of a call must be a multiple of ``n_devices`` (:func:`jaxugv.runtime.chunks.
    chunk_plan`).
    """
    if n_devices == 1:
        return jax.jit(batch)
    mesh = lane_mesh(n_devices)
    # check_vma=False: the per-lane while loops carry solver state that starts replicated
    # (identities, zeros) and becomes lane-varying; every lane is independent by construction.
    sharded = jax.shard_map(
        batch, mesh=mesh, in_specs=in_specs, out_specs=P(LANES), check_vma=False
    )
    is_spec = lambda x: isinstance(x, P)
    shardings = jax.tree.map(lambda spec: NamedSharding(mesh, spec), in_specs, is_leaf=is_spec)
    run = jax.jit(sharded)
    return lambda *args: run(*jax.device_put(args, shardings))


def over_agents(fn: Callable, n_shards: int) -> Callable:
    """``fn(per_agent, shared)`` with the agents split over ``n_shards`` devices: the leaves of
    ``per_agent`` (and of the outputs) have the agent axis ``N`` first, ``shared`` is the same
    for every agent. ``N`` is padded to a multiple of ``n_shards`` with copies of the last agent
    (their results are dropped: the agents' computations must be independent). Called inside a
    traced function (the closed loop's step); ``n_shards = 1`` is ``fn`` itself."""
    if n_shards == 1:
        return fn
    mesh = agent_mesh(n_shards)
    sharded = jax.shard_map(
        fn, mesh=mesh, in_specs=(P(AGENTS), P()), out_specs=P(AGENTS), check_vma=False
    )

    def run(per_agent, shared):
        n = jax.tree.leaves(per_agent)[0].shape[0]
        pad = -n % n_shards
        grow = lambda a: jnp.concatenate([a, jnp.repeat(a[-1:], pad, axis=0)]) if pad else a
        out = sharded(jax.tree.map(grow, per_agent), shared)
        return jax.tree.map(lambda a: a[:n], out)

    return run
