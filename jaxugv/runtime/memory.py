"""Memory a chunk of a study needs, estimated before anything compiles (issue 12).

:func:`chunk_bytes` is a **lower bound** on the memory one device holds for a chunk of ``lanes``
lanes of a :class:`jaxugv.Problem`, from the arrays the closed loop cannot avoid:

- **pairwise geometry**: every sample of a formation (``N > 1``) forms the planar differences
  ``p_i - p_j`` of all pairs (``jaxugv.formation.geometry.pairwise``, for the APF, the radius
  topology and
  the ``min_distance`` metric), ``[lanes, N, N, 2]`` float64 plus an ``[N, N]`` mask:
  ``17 N^2`` bytes a lane (XLA's own failed allocation for ``N = 100,000`` was
  170,044,403,528 bytes, ``17.0 N^2``); with ``Problem.apf.max_neighbors`` the neighbour lists of
  :mod:`jaxugv.formation.neighbors` instead: ``M = 9 cell_capacity`` candidates an agent, their
  ``[N, M, 2]`` differences, ``[N, M]`` distances and mask, ``25 N M`` bytes a lane;
- **recorded trajectories** (``metrics_only=False``): every field of :class:`jaxugv.Trajectory`
  for ``ceil(T / record_every)`` samples, in float64.

Being a lower bound, it never refuses a study that fits; :func:`check` refuses one whose bound
already exceeds the memory available, naming the keys that size it.
"""

from __future__ import annotations

import math
import os

import jax

from jaxugv.formation.neighbors import candidate_slots
from jaxugv.sim.problem import Problem

PAIR_BYTES = 17  # [N, N, 2] float64 differences + [N, N] bool mask, per pair (see above)
CANDIDATE_BYTES = 25  # [N, M, 2] + [N, M] float64 + [N, M] bool, per candidate slot


def trajectory_floats(problem: Problem) -> int:
    """Numbers per agent and sample of a recorded :class:`jaxugv.Trajectory`."""
    m = problem.model
    # s, ref, lam [nx]; u [nu]; w_star, w [nw]; apf_force [2]; iterations, residual, status, failed
    # (and nearest, overflow with neighbour lists)
    return 3 * m.nx + m.nu + 2 * m.nw + 2 + 4 + (0 if problem.apf.max_neighbors is None else 2)


def chunk_bytes(
    problem: Problem, lanes: int, *, metrics_only: bool = True, record_every: int = 1
) -> int:
    """Lower bound on the bytes one device holds for ``lanes`` lanes (module docstring)."""
    n = problem.n_agents
    if n == 1:
        pairwise = 0
    elif problem.apf.max_neighbors is None:
        pairwise = PAIR_BYTES * n * n
    else:
        pairwise = CANDIDATE_BYTES * n * candidate_slots(problem.apf.cell_capacity)
    recorded = 0
    if not metrics_only:
        samples = math.ceil((problem.n_steps + 1) / record_every)
        recorded = 8 * trajectory_floats(problem) * n * samples
    return lanes * (pairwise + recorded)


def available_bytes(device=None) -> int | None:
    """Memory a device can use: the accelerator's limit (``memory_stats``), or for the CPU the
    host's available memory (``/proc/meminfo``'s ``MemAvailable``); None when unknown."""
    device = jax.local_devices()[0] if device is None else device
    stats = device.memory_stats() if hasattr(device, "memory_stats") else None
    if stats and stats.get("bytes_limit"):
        return int(stats["bytes_limit"]) - int(stats.get("bytes_in_use", 0))
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_AVPHYS_PAGES")
    except (ValueError, OSError):
        return None


def gib(n: float) -> str:
    return f"{n / 2**30:.3g} GiB"


def check(
    problem: Problem,
    chunk: int,
    n_devices: int = 1,
    *,
    metrics_only: bool = True,
    record_every: int = 1,
    available: int | None = None,
) -> int:
    """Refuse (``MemoryError`` naming ``n_agents``, ``chunk_size`` and the estimate) a chunk of
    ``chunk`` lanes sharded over ``n_devices`` whose lower bound exceeds ``available`` (default
    :func:`available_bytes`; the CPU devices of one host share its memory). Returns the bound."""
    per_device = -(-chunk // n_devices)
    cpu = jax.default_backend() == "cpu"
    need = chunk_bytes(problem, per_device, metrics_only=metrics_only, record_every=record_every)
    total = need * (n_devices if cpu else 1)  # CPU devices share the host's memory
    have = available_bytes() if available is None else available
    if have is not None and total > have:
        dense = problem.apf.max_neighbors is None
        counted = [
            f"{PAIR_BYTES} N^2 bytes of pairwise geometry a lane"
            if dense
            else f"{CANDIDATE_BYTES} N M bytes of neighbour lists a lane (M = 9 cell_capacity)"
        ]
        remedies = ["lower chunk_size"]
        if not metrics_only:
            counted.append("the recorded trajectories")
            remedies.append("record fewer samples (record_every, plots=false)")
        remedies += ["n_agents"] if dense else ["topology_cell_capacity", "n_agents"]
        hint = ", or set topology_max_neighbors (neighbour lists, O(N) memory)" if dense else ""
        where = "the host" if cpu else "one device"
        raise MemoryError(
            f"study too large: n_agents = {problem.n_agents}, chunk_size = {chunk} lanes"
            f" ({per_device} per device) need at least {gib(total)} on {where}"
            f" ({', plus '.join(counted)}), {gib(have)} available; {' or '.join(remedies)}{hint}"
        )
    return total
