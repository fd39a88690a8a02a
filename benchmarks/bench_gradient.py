"""Cost of one closed-loop gradient against its forward pass (issue 5 item 5).

Workload: the tuning objective of :mod:`jaxugv.analysis.gradients` (tracking + consumption +
safety) of a
6-agent robust formation (gamma = 10, thesis weights, master to (10, 0, pi/6)) over 16
disturbance seeds (0..15), 40 s = 4000 samples. ``forward`` = :func:`batch_objective` (the
differentiable closed loop, value only), ``gradient`` = :func:`batch_objective_and_grad`
(value and gradient with respect to log Q, log R, log P, 1/gamma and m). For reference, the
plain metrics-only closed loop (:func:`jaxugv.run_chunked`) of the same lanes is timed too.

Each mode runs in a fresh worker process, so ``peak MiB`` (maximum resident set of the process,
compile included) is its own; ``compile s`` is trace + lower + XLA compile, ``run s`` the best
of ``--repeats`` calls of the compiled function. Ratios are taken within one invocation.

Usage:  python benchmarks/bench_gradient.py [--t-stop 40] [--seeds 16] [--agents 6]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def worker(mode: str, t_stop: float, seeds: int, agents: int, repeats: int) -> dict:
    import resource

    sys.path[:0] = [str(ROOT), str(ROOT / "tests")]
    import jax
    import numpy as np
    from tests_support import base_config

    from jaxugv.analysis import gradients as G
    from jaxugv.studies.build import study_batch
    from jaxugv.studies.config import validate

    cfg = base_config(
        scenario="robust", gamma=10.0, seed=list(range(seeds)), n_agents=agents, t_stop=t_stop
    )
    batch = study_batch(validate(cfg))
    problem, params = batch.problem, batch.params
    weights = G.weights_of(jax.tree.map(lambda a: a[0], params))
    objective = G.Objective(consumption_weight=1.0, safety_weight=100.0)
    if mode == "forward":
        fn = jax.jit(lambda w: G.batch_objective(problem, w, params, objective))
        args = (weights,)
    elif mode == "gradient":
        fn = jax.jit(lambda w: G.batch_objective_and_grad(problem, w, params, objective))
        args = (weights,)
    else:  # the plain (non-differentiable) metrics-only closed loop
        from jaxugv.runtime.chunks import compiled_batch

        shared = tuple(isinstance(f, int | float) for f in params)
        fn = compiled_batch(problem, shared, 1)
        args = (params,)
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile() if mode != "metrics" else None
    compile_s = time.perf_counter() - t0
    run = compiled if compiled is not None else fn
    if compiled is None:  # compile through the first call
        t0 = time.perf_counter()
        jax.block_until_ready(run(*args))
        compile_s = time.perf_counter() - t0
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(run(*args))
        best = min(best, time.perf_counter() - t0)
    value = out[0] if mode != "metrics" else out["consumption"].mean()
    return dict(
        mode=mode,
        compile_s=compile_s,
        run_s=best,
        peak_mib=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        value=float(value),
        ugv_steps=seeds * agents * (batch.study.n_steps + 1),
        excluded=int(np.sum(np.asarray(out[1] if mode == "forward" else out.excluded)))
        if mode != "metrics"
        else 0,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--t-stop", type=float, default=40.0)
    parser.add_argument("--seeds", type=int, default=16)
    parser.add_argument("--agents", type=int, default=6)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--modes", default="metrics,forward,gradient")
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        row = worker(args.worker, args.t_stop, args.seeds, args.agents, args.repeats)
        print(json.dumps(row))
        return
    rows = {}
    for mode in args.modes.split(","):
        cmd = [sys.executable, __file__, "--worker", mode, "--t-stop", str(args.t_stop)]
        cmd += ["--seeds", str(args.seeds), "--agents", str(args.agents)]
        cmd += ["--repeats", str(args.repeats)]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode:
            sys.exit(proc.stderr[-4000:])
        rows[mode] = row = json.loads(proc.stdout.strip().splitlines()[-1])
        print(
            f"{mode:9s} compile {row['compile_s']:6.1f} s  run {row['run_s']:7.2f} s  "
            f"peak {row['peak_mib']:6.0f} MiB  "
            f"{row['run_s'] / row['ugv_steps'] * 1e6:6.2f} us/UGV-step  value {row['value']:.6g}",
            flush=True,
        )
    if "forward" in rows and "gradient" in rows:
        ratio = rows["gradient"]["run_s"] / rows["forward"]["run_s"]
        print(f"gradient / forward run time: {ratio:.2f}x")
        if "metrics" in rows:
            plain = rows["gradient"]["run_s"] / rows["metrics"]["run_s"]
            print(f"gradient / plain metrics-only closed loop: {plain:.2f}x")
    if args.out:
        args.out.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
