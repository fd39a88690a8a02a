"""The full thesis grid as one vectorised experiment: wall time, UGV-steps/s, peak memory.

Workload (issue 4): ``scenario=[ideal,nominal,robust] x gamma=[2,4,10,25] x apf.radius=[1,2,3.5]
x apf.intensity=[5,10,17.5,25]``, 6 agents, 4000 samples (Ts = 0.01, t_stop = 40), seed 42,
thesis weights, metrics-only mode: 144 study points = 864 UGV rollouts x 4001 samples. Plain
NMPC points repeat across gamma, so 72 distinct lanes run (the rows of the others are copies).

Every configuration runs in a fresh worker process (``XLA_FLAGS`` must be set before JAX starts,
and the peak RSS is per process): ``wall s`` is the whole call including trace and compile,
``peak MiB`` the worker's maximum resident set. ``UGV-steps/s`` counts the 864 x 4001 UGV-steps of
the grid (the rows a user gets), ``computed`` the distinct ones. Baselines in the same run:

- the plain-numpy closed loop (``numpy_reference.simulate_numpy``, exact Newton, vectorised over
  lanes) on single UGVs, the nominal thesis problem, 400 transient samples, B = 512 lanes;
- the CasADi SQP NMPC of the same problem (``casadi_reference``, optional: ``pip install
  ".[bench]"``), one UGV, 400 transient samples.

Per UGV-step ratios compare the grid's us/UGV-step with the baselines', in both units: per UGV-step
of the grid (864 x 4001, what a user gets; the unit of issue 23's target, whose baseline figures,
89x and 87x CasADi, divide the wall time by the 864 rollouts) and per computed UGV-step (the 432
agents of the 72 distinct lanes, the work the solver does: twice the microseconds, half the ratio).
``--layouts default,vmap`` runs every device count with each residual layout (the default
lanes last, :mod:`jaxugv.ocp.lanes`; ``vmap``: ``solver.lanes_last=false``), one after the other.

Usage:  python benchmarks/bench_grid.py [--devices 1,2] [--t-stop 40] [--out grid.json]
        python benchmarks/bench_grid.py --devices 2 --layouts default,vmap --no-baselines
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
GRID = dict(
    scenario=["ideal", "nominal", "robust"],
    gamma=[2.0, 4.0, 10.0, 25.0],
    apf={"radius": [1.0, 2.0, 3.5], "intensity": [5.0, 10.0, 17.5, 25.0]},
)


def grid_config(t_stop: float) -> dict:
    """The grid's config: the repo's default config with :data:`GRID`, metrics only, the APF on
    the prediction (the thesis placement). Puts the checkout and ``tests/`` on ``sys.path``."""
    sys.path[:0] = [str(ROOT), str(ROOT / "tests")]
    from tests_support import base_config

    cfg = base_config(plots=False, t_stop=t_stop, **GRID)
    cfg["apf"]["placement"] = "prediction"
    return cfg


def build_batch(cfg: dict):
    """The entry points' config-to-batch builder: ``study_batch(validate(cfg))``."""
    from jaxugv.studies.build import study_batch
    from jaxugv.studies.config import validate

    return study_batch(validate(cfg))


def run_batch(batch, chunk_size: int | None) -> dict:
    """Run a batch's distinct lanes once, metrics only: lane metrics ``{name: [L, N]}`` (trace
    and compile included on the first call with this structure)."""
    import jaxugv

    options = jaxugv.MetricOptions(safety_radius=batch.study.apf.min_search_radius)
    metrics, _ = jaxugv.run_chunked(
        batch.problem, batch.params, chunk_size=chunk_size, metric_options=options
    )
    return metrics


def worker(t_stop: float, chunk_size: int | None, vmap_layout: bool = False) -> dict:
    """Run the grid once in this process (JAX configured by the parent's XLA_FLAGS)."""
    import resource

    cfg = grid_config(t_stop)
    cfg["solver"]["lanes_last"] = False if vmap_layout else None
    import jax

    import jaxugv

    t0 = time.perf_counter()
    batch = build_batch(cfg)
    metrics = run_batch(batch, chunk_size)
    wall = time.perf_counter() - t0
    status = metrics["status"][batch.inverse]
    samples = batch.study.n_steps + 1
    return dict(
        devices=jax.local_device_count(),
        layout="vmap" if vmap_layout else "default",
        chunk_size=chunk_size,
        points=len(batch.points),
        computed_lanes=len(batch.first),
        rollouts=int(status.size),
        samples=samples,
        wall_s=wall,
        ugv_steps_per_s=status.size * samples / wall,
        us_per_ugv_step=wall / (status.size * samples) * 1e6,
        us_per_computed_ugv_step=wall / (len(batch.first) * batch.study.n_agents * samples) * 1e6,
        peak_mib=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        diverged_rollouts=int((status == jaxugv.DIVERGED).sum()),
        mean_iterations=float(metrics["newton_iters_mean"].mean()),
    )


def numpy_baseline(b: int = 512, t_stop: float = 4.0) -> dict:
    sys.path[:0] = [str(ROOT), str(ROOT / "benchmarks")]
    import numpy as np
    from numpy_reference import simulate_numpy

    import jaxugv

    w = np.stack([jaxugv.thesis_disturbance(seed) for seed in range(b)])
    rows = lambda v: [v] * b
    t0 = time.perf_counter()
    out = simulate_numpy(
        rows((5, 0, 0)),
        rows((20, 0, np.pi / 6)),
        rows((1e4, 500, 200)),
        rows((15, 15)),
        rows((30, 50, 50)),
        w,
        rows(0.0),
        u_max=20.0,
        Tp=0.1,
        Ts=0.01,
        t_stop=t_stop,
        horizon_steps=20,
    )
    wall = time.perf_counter() - t0
    return dict(B=b, us_per_ugv_step=wall / (b * out["s"].shape[0]) * 1e6)


def casadi_baseline(n_steps: int = 400) -> dict | None:
    sys.path[:0] = [str(ROOT), str(ROOT / "benchmarks")]
    try:
        from casadi_reference import simulate_casadi
    except ImportError as err:  # optional dependency
        return {"skipped": str(err)}
    out = simulate_casadi(n_steps)
    return dict(n_steps=n_steps, us_per_ugv_step=out["per_step_us"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--devices", default="1,2", help="host device counts to run")
    parser.add_argument("--t-stop", type=float, default=40.0)
    parser.add_argument("--chunk-size", type=int, default=None)
    parser.add_argument("--layouts", default="default", help="default,vmap: residual layouts")
    parser.add_argument("--no-baselines", action="store_true")
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--vmap-layout", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        print(json.dumps(worker(args.t_stop, args.chunk_size, args.vmap_layout)))
        return
    layouts = args.layouts.split(",")
    if not set(layouts) <= {"default", "vmap"}:
        parser.error(f"--layouts {args.layouts!r}: expected default and/or vmap")
    results = {"grid": []}
    runs = [(int(n), layout) for n in args.devices.split(",") for layout in layouts]
    for n, layout in runs:
        env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={n}")
        cmd = [sys.executable, __file__, "--worker", "--t-stop", str(args.t_stop)]
        if args.chunk_size:
            cmd += ["--chunk-size", str(args.chunk_size)]
        if layout == "vmap":
            cmd += ["--vmap-layout"]
        out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
        row = json.loads(out.stdout.strip().splitlines()[-1])
        results["grid"].append(row)
        print(
            f"devices={row['devices']} {row['layout']} chunk={row['chunk_size']}: "
            f"{row['rollouts']} rollouts "
            f"({row['computed_lanes']} lanes x 6 computed) x {row['samples']} samples in "
            f"{row['wall_s']:.1f} s incl. compile = {row['ugv_steps_per_s']:.3g} UGV-steps/s, "
            f"{row['us_per_ugv_step']:.2f} us/UGV-step "
            f"({row['us_per_computed_ugv_step']:.2f} computed), "
            f"peak {row['peak_mib']:.0f} MiB, {row['diverged_rollouts']} diverged, "
            f"mean iterations {row['mean_iterations']:.2f}",
            flush=True,
        )
    if not args.no_baselines:
        results["numpy"] = numpy_baseline()
        print(f"numpy closed loop (B=512): {results['numpy']['us_per_ugv_step']:.1f} us/UGV-step")
        results["casadi"] = casadi_baseline()
        if "skipped" in results["casadi"]:
            print(f"casadi baseline skipped: {results['casadi']['skipped']}")
        else:
            print(f"casadi SQP NMPC: {results['casadi']['us_per_ugv_step']:.1f} us/UGV-step")
        best = min(results["grid"], key=lambda r: r["wall_s"])
        for name in ("numpy", "casadi"):
            base = results[name].get("us_per_ugv_step")
            if base:
                print(
                    f"grid (best) vs {name}: {base / best['us_per_ugv_step']:.1f}x per UGV-step "
                    f"of the grid, {base / best['us_per_computed_ugv_step']:.1f}x per computed one"
                )
    if args.out:
        args.out.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
