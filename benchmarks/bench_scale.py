"""Big formations (issue 12): agents split over the devices, neighbour lists, memory.

Workload: one lane (one formation), the unicycle (``--model``; the thesis vehicle squeezes big
formations onto rays from the origin) with its weights, nominal scenario (disturbance
``thesis_disturbance(42)``), ``grid`` formation of spacing 1.5 around the master, which drives
from the model's first initial state 10 m straight ahead (a turn of a 150 m wide formation
swings its far slots faster than the saturated followers can follow: with the unicycle's
default reference ``(10, 5, 0, 0)``, agent 9900 stops converging and the lane diverges at 0.31 s);
the followers start on their slots (so the formation
moves as a whole and the APF acts between neighbours 1.5 apart), APF intensity 10, radius 2,
``prediction`` placement, ``radius`` topology (link radius 10), metrics-only. Rows:

- all pairs (``N <= 2000``) on 2 devices: :func:`jaxugv.runtime.chunks.device_plan` keeps a lone
  all-pairs lane on one CPU device;
- neighbour lists (``max_neighbors = k``, a cell list, :mod:`jaxugv.formation.neighbors`) on one
  device
  (the baseline) and on two, where ``device_plan`` splits the agents over them
  (``agent_shards`` in the row): speed-up, CPU use, largest difference of the metrics; peak
  resident memory against the all-pairs memory bound.

Each row runs in a fresh process (``XLA_FLAGS`` before JAX starts; peak RSS is per process).
``wall`` is the first call (trace + compile + run), ``run`` a second call of the compiled
function; ``us/UGV-step = run / (N x samples)``, ``cpu`` = process CPU time / wall of the run.

Usage:  python benchmarks/bench_scale.py [--samples 100] [--k 8] [--sizes 1000,10000]
        python benchmarks/bench_scale.py --model thesis
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def worker(n: int, k: int | None, samples: int, model_name: str = "unicycle") -> dict:
    import resource

    import jax
    import jax.numpy as jnp
    import numpy as np

    import jaxugv
    from jaxugv.formation.shapes import formation_references
    from jaxugv.runtime import memory
    from jaxugv.runtime.chunks import device_plan

    model = jaxugv.get_model(model_name)
    problem = jaxugv.Problem(
        model=model,
        n_agents=n,
        n_steps=samples - 1,
        apf={"placement": "prediction", "topology": "radius", "max_neighbors": k},
        formation={"shape": "grid"},
    )
    start = jnp.asarray(model.initial_states(1)[0])
    master = jnp.broadcast_to(start, (n, model.nx))
    goal = start.at[0].add(10.0)  # 10 m straight ahead: a turn swings the far slots too fast
    s0 = formation_references(master, goal, 1.5, model, "grid").at[0].set(start)
    tile = lambda v: jnp.broadcast_to(jnp.asarray(v, jnp.float64), (1, n, len(v)))
    f = lambda v: jnp.asarray([v], jnp.float64)
    params = jaxugv.ScenarioParams(
        s0=s0[None],
        master_ref=goal[None],
        Q=tile(model.Q),
        R=tile(model.R),
        P=tile(model.P),
        w=jnp.asarray(jaxugv.thesis_disturbance(42))[None],
        inv_gamma=f(0.0),
        w_bound=jnp.full((1, 2), jnp.inf),
        u_max=f(20.0),
        tp=f(0.1),
        ts=f(0.01),
        formation_radius=f(1.5),
        apf_radius=f(2.0),
        apf_intensity=f(10.0),
        topology_radius=f(10.0),
    )
    t0 = time.perf_counter()
    m, _ = jaxugv.run_chunked(problem, params)
    wall = time.perf_counter() - t0
    c0, t1 = time.process_time(), time.perf_counter()
    m, _ = jaxugv.run_chunked(problem, params)
    run, cpu = time.perf_counter() - t1, time.process_time() - c0
    dense_bound = memory.chunk_bytes(problem.replace(apf={"max_neighbors": None}), 1)
    status = np.asarray(m["status"])
    return dict(
        n_agents=n,
        k=k,
        devices=jax.local_device_count(),
        agent_shards=device_plan(problem, 1, jax.local_device_count())[0].agent_shards,
        samples=samples,
        wall_s=round(wall, 2),
        run_s=round(run, 3),
        us_per_ugv_step=round(run / (n * samples) * 1e6, 2),
        cpu_use=round(cpu / run, 2),
        peak_mib=round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024),
        dense_pairs_bound_mib=round(dense_bound / 2**20),
        converged=int((status == jaxugv.CONVERGED).sum()),
        diverged=int((status == jaxugv.DIVERGED).sum()),
        overflow_samples=int(np.asarray(m["neighbor_overflow"]).sum()),
        min_distance=float(np.min(m["min_distance"])),
        metrics={key: np.asarray(v, float).tolist() for key, v in m.items()},
    )


def spawn(n: int, k: int | None, samples: int, devices: int, model: str = "unicycle") -> dict:
    """:func:`worker` in a fresh process with ``devices`` host devices."""
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}")
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    code = (
        f"import json, sys; sys.path.insert(0, {str(ROOT / 'benchmarks')!r}); "
        "from bench_scale import worker; "
        f"print(json.dumps(worker({n}, {k!r}, {samples}, {model!r})))"
    )
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    if proc.returncode:
        raise RuntimeError(proc.stderr[-3000:])
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=100)
    parser.add_argument("--k", type=int, default=8)
    parser.add_argument("--sizes", default="1000,10000")
    parser.add_argument(
        "--model", default="unicycle", help="a registered model (jaxugv.models.model)"
    )
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    import numpy as np

    sizes = [int(x) for x in args.sizes.split(",")]
    rows = []
    for n in sizes:
        if n <= 2000:
            rows.append(spawn(n, None, args.samples, 2, args.model))  # all pairs
        one = spawn(n, args.k, args.samples, 1, args.model)  # neighbour lists: the baseline
        two = spawn(n, args.k, args.samples, 2, args.model)  # the agents split over two devices
        two["speedup_vs_1_device"] = round(one["run_s"] / two["run_s"], 2)
        two["max_metric_diff_vs_1_device"] = max(
            float(np.max(np.abs(np.asarray(two["metrics"][key]) - np.asarray(value))))
            for key, value in one["metrics"].items()
            if not key.startswith("newton_iters")
        )
        rows += [one, two]
    header = ("n_agents", "k", "devices", "agent_shards", "wall_s", "run_s", "us_per_ugv_step")
    header += ("cpu_use", "peak_mib", "dense_pairs_bound_mib", "converged", "diverged")
    header += ("overflow_samples",)
    print(" | ".join(header + ("speedup_vs_1_device", "max_metric_diff_vs_1_device")))
    for row in rows:
        extra = [row.get("speedup_vs_1_device", ""), row.get("max_metric_diff_vs_1_device", "")]
        print(" | ".join(str(v) for v in [*(row[h] for h in header), *extra]))
    if args.out:
        for row in rows:
            row.pop("metrics")
        args.out.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
