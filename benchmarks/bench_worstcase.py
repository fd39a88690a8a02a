"""Cost of one ascent iteration of the worst-case search against one forward pass (issue 11).

Workload: the thesis formation (6 agents, master to (10, 0, pi/6)), ``--scenario`` (default
robust, gamma 10), ``--t-stop`` seconds (default 10: 1001 samples), ``--pairs`` (point,
restart) lanes batched by vmap on one device, K = 10 intervals.

- ``forward``: :func:`jaxugv.analysis.worstcase.evaluate` of the lanes (the plain closed loop with a
  ``sequence`` disturbance folded into the damage, what every comparison of the study runs);
- ``metrics``: the plain metrics-only closed loop of the study (:func:`jaxugv.run_chunked`'s
  compiled chunk), for reference;
- ``ascent``: :func:`jaxugv.analysis.worstcase.ascend` with ``--iterations`` steps (value and
  gradient
  through the implicit costate and the checkpointed scan, the Adam step, the projection), per
  iteration.

Each is timed as the best of ``--repeats`` calls of the compiled function (compile reported
apart); ``us/UGV-step`` divides by lanes x agents x samples. Ratios are within one run.

Usage:  python benchmarks/bench_worstcase.py [--t-stop 10] [--pairs 4] [--iterations 5]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]


def timed(fn, *args, repeats: int):
    import jax

    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return first - best, best  # (compile estimate, run)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--t-stop", type=float, default=10.0)
    parser.add_argument("--agents", type=int, default=6)
    parser.add_argument("--pairs", type=int, default=4)
    parser.add_argument("--iterations", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--scenario", default="robust")
    parser.add_argument("--gamma", type=float, default=10.0)
    args = parser.parse_args(argv)

    import jax
    import numpy as np
    from tests_support import base_config

    from jaxugv.analysis import worstcase as wc
    from jaxugv.runtime.chunks import compiled_batch, take_lanes
    from jaxugv.studies.build import study_batch
    from jaxugv.studies.config import validate

    cfg = base_config(
        scenario=args.scenario, gamma=args.gamma, n_agents=args.agents, t_stop=args.t_stop
    )
    batch = study_batch(validate(cfg))
    problem = batch.problem
    B = args.pairs
    params = take_lanes(batch.params, np.zeros(B, dtype=np.int64))
    attack = wc.Attack(intervals=10, iterations=args.iterations, learning_rate=0.1)
    T = problem.n_steps + 1
    z = np.asarray(wc.random_starts(0, B, wc.profile_shape(attack, problem)))  # [B, K, 1, nw]
    w = z * np.asarray(params.w_bar)[:, None, None, :]
    sequences = w[:, (np.arange(T) * attack.intervals) // T]  # [B, T, 1, nw]

    forward = jax.jit(jax.vmap(lambda p, s: wc.evaluate(problem, p, s, attack)[:3]))
    ascent = jax.jit(jax.vmap(lambda p, z0: wc.ascend(problem, p, z0[None], attack).damage))
    shared = tuple(isinstance(f, int | float) for f in params)
    metrics = compiled_batch(problem, shared, 1)

    steps = B * args.agents * T
    out = {"lanes": B, "agents": args.agents, "samples": T, "iterations": args.iterations}
    for name, fn, fargs in (
        ("forward", forward, (params, sequences)),
        ("metrics", metrics, (params,)),
        ("ascent", ascent, (params, z)),
    ):
        compile_s, run_s = timed(fn, *fargs, repeats=args.repeats)
        per = run_s / (args.iterations if name == "ascent" else 1)
        out[name] = {"compile_s": compile_s, "run_s": run_s, "us_per_ugv_step": 1e6 * per / steps}
        print(
            f"{name:8s} compile {compile_s:7.1f} s   run {run_s:8.3f} s   "
            f"{1e6 * per / steps:8.2f} us/UGV-step{' per iteration' if name == 'ascent' else ''}",
            flush=True,
        )
    ratio = out["ascent"]["us_per_ugv_step"] / out["forward"]["us_per_ugv_step"]
    out["ascent_over_forward"] = ratio
    out["ascent_over_metrics"] = (
        out["ascent"]["us_per_ugv_step"] / out["metrics"]["us_per_ugv_step"]
    )
    print(
        f"one ascent iteration = {ratio:.2f} x one forward pass "
        f"({out['ascent_over_metrics']:.2f} x the metrics-only closed loop)"
    )
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
