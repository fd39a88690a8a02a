"""Closed-loop NMPC speed: JAX (``jaxugv.simulate_batch``) against the plain-numpy reference.

Workload (identical for both): B independent single UGVs (``Problem(n_agents=1)``), the thesis
problem s0=(5,0,0), ref=(20,0,pi/6), Q=(1e4,500,200), R=(15,15), P=(30,50,50), u_max=20,
Tp=0.1, Ts=0.01, plain NMPC (inv_gamma=0, w_bound=inf), float64, 20 RK4 horizon steps; lane b
has plant disturbance ``thesis_disturbance(b)`` (a Monte-Carlo batch over seeds 0..B-1).

Per batch size B: compile s = trace + lower + XLA compile (``simulate_batch.lower().compile()``),
timed apart; run s = best of --repeats calls of the compiled loop (``block_until_ready``);
us/UGV-step = run s / (B * (n_steps + 1)) * 1e6. The numpy loop (``numpy_reference.
simulate_numpy``, exact Newton) is timed in the same run; speed-up = numpy us/UGV-step over JAX
us/UGV-step at the same B, else at the nearest numpy B (named in brackets). --t-stop 4 (400
steps, default) covers the transient, where solves take the most iterations (the expensive part);
--t-stop 40 is the full run (B >= 1024 then runs in chunks of 512 lanes through one compiled
function, to bound memory). Numpy at B=1 is Python-loop bound, so it runs only --numpy-b1-t-stop
(0.5 s) of the transient: an upper bound on its per-step cost. Correctness in passing: lane 0
(seed 0) of every numpy run must match the JAX state at the same sample to 1e-8.

Long horizons (SPEC §11): --tp, --horizon-steps and --segments time the same workload with
another horizon (``ScenarioParams.tp``), RK4 step count and multiple-shooting segment count
(``Problem(solver={"segments": M})``; rows labelled ``ms M=.. broyden`` (the segment
Jacobians carried across samples, the default) and ``ms M=.. newton`` (exact Newton); the numpy
reference, single shooting only, is skipped). E.g. Tp = 1 with the thesis' 5 ms RK4 steps:
--tp 1 --horizon-steps 200 --segments 40. Defaults (0.1, 20, 1) are the thesis problem above.
benchmarks/bench_horizon.py tabulates several horizons in one run.

One core (``--cores 1``, the default): the process is pinned to one CPU before JAX starts its CPU
client, whose intra-op thread pool is sized by the affinity mask. With both cores of this 2-core
machine visible (``--cores all``), XLA splits the loop's small kernels over the pool, and that runs
slower here: at B = 512, 11.4-14.7 us/UGV-step against 7.6-8.2 us pinned (issue 12; the lane-0
states agree with numpy to the same 1.6e-14 either way).

Usage:  python benchmarks/bench_closed_loop.py [--t-stop 40] [--out rows.json]
        python benchmarks/bench_closed_loop.py --layouts default   # one layout only
        python benchmarks/bench_closed_loop.py --batch-sizes 512 --methods broyden --rtols 0,1e-12
        python benchmarks/bench_closed_loop.py --tp 1 --horizon-steps 200 --segments 20
"""

import argparse
import json
import os
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import jaxugv as J  # noqa: I001  (enables float64 before jax arrays are made)
from jaxugv.ocp.options import SolverOptions
from jaxugv.sim import rollout

sys.path.insert(0, str(Path(__file__).resolve().parent))
from numpy_reference import simulate_numpy  # noqa: E402

S0, REF, Q, R, P = (5, 0, 0), (20, 0, np.pi / 6), (1e4, 500, 200), (15, 15), (30, 50, 50)
U_MAX, TP, TS, RADIUS = 20.0, 0.1, 0.01, 3.0
CHUNK, MAX_LANE_SAMPLES = 512, 4096 * 401  # above this many lane-samples per call: chunk


ints = lambda text: [int(x) for x in text.split(",") if x]
disturbances = lambda b: np.stack([J.thesis_disturbance(seed) for seed in range(b)])


def scenario_params(w, tp=TP):
    """ScenarioParams with leading axis B = len(w) on every field (horizon ``tp``)."""
    b = len(w)
    tile = lambda a, *shape: jnp.broadcast_to(jnp.asarray(a, jnp.float64), (b, *shape))
    given = dict(
        s0=tile([S0], 1, 3),
        master_ref=tile(REF, 3),
        Q=tile([Q], 1, 3),
        R=tile([R], 1, 2),
        P=tile([P], 1, 3),
        w=jnp.asarray(w),
        inv_gamma=tile(0.0),
        w_bound=tile([np.inf] * 2, 2),
        u_max=tile(U_MAX),
        tp=tile(tp),
        ts=tile(TS),
        formation_radius=tile(RADIUS),
    )
    rest = {
        k: tile(v, *np.shape(v))
        for k, v in J.ScenarioParams._field_defaults.items()
        if k not in given
    }  # any defaulted field (e.g. APF off) also gets the batch axis
    return J.ScenarioParams(**given, **rest)


def bench_jax(
    method,
    b,
    n_steps,
    repeats,
    tp=TP,
    horizon_steps=20,
    segments=1,
    lanes_last=None,
    rtol=SolverOptions.rtol,
):
    """Time the compiled closed loop; returns ``(row, lane-0 state path [n_steps+1, 3])``."""
    problem = J.Problem(
        n_agents=1,
        n_steps=n_steps,
        solver={
            "horizon_steps": horizon_steps,
            "method": method,
            "segments": segments,
            "lanes_last": lanes_last,
            "rtol": rtol,
        },
    )
    chunk = CHUNK if b * (n_steps + 1) > MAX_LANE_SAMPLES and b > CHUNK else b
    n_chunks = -(-b // chunk)
    w = disturbances(n_chunks * chunk)  # last chunk padded with extra seeds (timed, not counted)
    chunks = [scenario_params(w[i * chunk : (i + 1) * chunk], tp) for i in range(n_chunks)]
    t0 = time.perf_counter()
    shared = (False,) * len(chunks[0])  # every field batched (see scenario_params)
    lowered = rollout._simulate_batch.lower(problem, chunks[0], shared)
    compiled = lowered.compile()
    compile_s = time.perf_counter() - t0
    best = np.inf
    for _ in range(repeats):
        it_sum, it_lane_max, n_fail, n_div, traj = 0, 0, 0, 0, None
        t0 = time.perf_counter()
        for i, par in enumerate(chunks):
            traj = jax.block_until_ready(compiled(par))
            if i == 0:
                lane0 = np.asarray(traj.s[0, :, 0])  # [n+1, 3] path of seed 0
            it_sum += int(traj.iterations.sum())
            it_lane_max += int(traj.iterations.max(axis=(0, 2)).sum())  # [T]: max over lanes
            n_fail += int((traj.status != J.CONVERGED).sum())
            n_div += int((traj.status == J.DIVERGED).sum())
        best = min(best, time.perf_counter() - t0)
        del traj
    lane_steps, padded = b * (n_steps + 1), n_chunks * chunk * (n_steps + 1)
    return dict(
        impl="jax",
        method=(method if segments == 1 else f"ms M={segments} {method}")
        + (" vmap-layout" if lanes_last is False else "")
        + (f" rtol={rtol:g}" if rtol != SolverOptions.rtol else ""),
        B=b,
        n_steps=n_steps,
        tp=tp,
        horizon_steps=horizon_steps,
        segments=segments,
        chunk=chunk,
        compile_s=compile_s,
        run_s=best,
        us_per_step=best / lane_steps * 1e6,
        steps_per_s=lane_steps / best,
        mean_iter=it_sum / padded,
        # per sample, the most iterations of any lane of a chunk (what a vmapped loop runs)
        lane_max_iter=it_lane_max / (n_chunks * (n_steps + 1)),
        not_converged=n_fail,  # lane-samples not CONVERGED (diverged ones included)
        diverged=n_div,  # lane-samples DIVERGED (frozen lanes: their solves cost nothing)
    ), lane0


def bench_numpy(b, t_stop, repeats, tp=TP, horizon_steps=20):
    w = disturbances(b)
    best, out = np.inf, None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = simulate_numpy(
            [S0] * b,
            [REF] * b,
            [Q] * b,
            [R] * b,
            [P] * b,
            w,
            [0.0] * b,
            u_max=U_MAX,
            Tp=tp,
            Ts=TS,
            t_stop=t_stop,
            horizon_steps=horizon_steps,
        )
        best = min(best, time.perf_counter() - t0)
    n_steps = out["s"].shape[0] - 1
    lane_steps = b * (n_steps + 1)
    return dict(
        impl="numpy",
        method="newton (numpy)",
        B=b,
        n_steps=n_steps,
        compile_s=0.0,
        run_s=best,
        us_per_step=best / lane_steps * 1e6,
        steps_per_s=lane_steps / best,
        mean_iter=float(out["iterations"].mean()),
        not_converged=int((out["residual"] > 1e-10).sum()),
    ), out["s"][:, 0]


def pin_to_one_core() -> None:
    """Run this process on one CPU (the lowest it may use). Must run before JAX's first operation:
    the CPU client sizes its thread pool by the affinity mask when it starts."""
    from jax._src import xla_bridge

    if xla_bridge.backends_are_initialized():
        raise RuntimeError("pin_to_one_core: JAX's backends are already started")
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--batch-sizes", type=ints, default=[1, 8, 64, 512, 1024, 4096])
    ap.add_argument(
        "--t-stop",
        type=float,
        default=4.0,
        help="simulated seconds (4 = 400 steps, the transient; 40 = full run)",
    )
    ap.add_argument("--numpy-batch-sizes", type=ints, default=[1, 64, 512])
    ap.add_argument(
        "--numpy-b1-t-stop",
        type=float,
        default=0.5,
        help="shorter t_stop for numpy at B=1 (Python-loop bound)",
    )
    ap.add_argument(
        "--repeats",
        type=int,
        default=3,
        help="timed runs, best kept (a first call carries one-off cost)",
    )
    ap.add_argument("--methods", default="broyden,newton")
    ap.add_argument(
        "--cores",
        choices=["1", "all"],
        default="1",
        help="1: pin the process to one CPU before JAX starts (one core, its thread pool "
        "one thread); all: leave the affinity as it is",
    )
    ap.add_argument(
        "--layouts",
        default="default,vmap",
        help="residual batch layouts to time: default (lanes last, jaxugv/ocp/lanes.py) and/or "
        'vmap (lanes first, Problem(solver={"lanes_last": False}))',
    )
    ap.add_argument(
        "--rtols",
        default=str(SolverOptions.rtol),
        help="relative tolerances to time (solver.rtol, jaxugv.ocp.pmp.tolerance; default: the "
        "solver's; 0: the absolute tol = 1e-10 only)",
    )
    ap.add_argument("--out", type=Path, default=None, help="write all rows as JSON here")
    ap.add_argument("--tp", type=float, default=TP, help="prediction horizon Tp (s)")
    ap.add_argument(
        "--horizon-steps", type=int, default=20, help="RK4 steps over Tp (step Tp/this)"
    )
    ap.add_argument(
        "--segments",
        type=int,
        default=1,
        help="multiple-shooting segments M (divides --horizon-steps; 1 = single shooting; "
        "M > 1: one exact-Newton row, no numpy reference)",
    )
    args = ap.parse_args()
    if args.cores == "1":
        pin_to_one_core()
    if args.horizon_steps % args.segments:
        ap.error(f"--horizon-steps {args.horizon_steps} is not a multiple of --segments")
    n_steps = int(round(args.t_stop / TS))
    horizon = dict(tp=args.tp, horizon_steps=args.horizon_steps)
    default_horizon = (args.tp, args.horizon_steps, args.segments) == (TP, 20, 1)
    print(
        f"jax {jax.__version__}, device {jax.devices()[0].device_kind} "
        f"({jax.devices()[0].platform}), x64={jax.config.jax_enable_x64}, "
        f"cpus={len(os.sched_getaffinity(0))}, t_stop={args.t_stop} s ({n_steps} steps), "
        f"repeats={args.repeats}"
        + (
            ""
            if default_horizon
            else f", Tp={args.tp:g} s, horizon_steps={args.horizon_steps}, segments={args.segments}"
        ),
        flush=True,
    )
    methods = args.methods.split(",")
    if args.segments > 1:  # multiple shooting: no numpy reference
        args.numpy_batch_sizes = []
        print("  multiple shooting: numpy reference skipped", flush=True)

    rows, np_paths = [], {}
    for b in args.numpy_batch_sizes:
        t_stop = min(args.numpy_b1_t_stop, args.t_stop) if b == 1 else args.t_stop
        row, np_paths[b] = bench_numpy(b, t_stop, args.repeats, **horizon)
        rows.append(row)
        print(f"  numpy B={b}: {row['run_s']:.2f} s ({row['n_steps']} steps)", flush=True)
    np_rows = {r["B"]: r for r in rows}
    max_diff = {}
    layouts = args.layouts.split(",")
    rtols = [float(x) for x in args.rtols.split(",")]
    for method, layout, rtol in ((m, y, t) for m in methods for y in layouts for t in rtols):
        for b in args.batch_sizes:
            row, lane0 = bench_jax(
                method,
                b,
                n_steps,
                args.repeats,
                **horizon,
                segments=args.segments,
                lanes_last=False if layout == "vmap" else None,
                rtol=rtol,
            )
            nb = b if b in np_rows else min(np_rows, key=lambda x: (abs(x - b), x), default=None)
            if nb is not None:
                row["speedup_vs_numpy"] = np_rows[nb]["us_per_step"] / row["us_per_step"]
                row["numpy_B"] = nb
            for path in np_paths.values():  # lane 0 of numpy vs JAX at the same sample
                d = float(np.abs(path[-1] - lane0[len(path) - 1]).max())
                max_diff[row["method"]] = max(max_diff.get(row["method"], 0.0), d)
            rows.append(row)
            print(
                f"  jax {row['method']} B={b}: compile {row['compile_s']:.1f} s, "
                f"run {row['run_s']:.2f} s",
                flush=True,
            )

    print(
        "\n| method | B | compile s | run s | us/UGV-step | UGV-steps/s | speed-up vs numpy "
        "| mean iter/sample |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        if r["impl"] == "numpy":
            sp = "1 (ref)" + (f", {r['n_steps']} steps" if r["n_steps"] != n_steps else "")
        elif "numpy_B" in r:
            sp = f"{r['speedup_vs_numpy']:.1f}x" + (
                "" if r["numpy_B"] == r["B"] else f" (np B={r['numpy_B']})"
            )
        else:
            sp = "-"
        name = f"jax {r['method']}" if r["impl"] == "jax" else r["method"]
        print(
            f"| {name} | {r['B']} | {r['compile_s']:.2f} | {r['run_s']:.3f} | "
            f"{r['us_per_step']:.2f} | {r['steps_per_s']:.3g} | {sp} | {r['mean_iter']:.2f} |"
        )
    if 1 in np_rows and np_rows[1]["n_steps"] != n_steps:
        print(
            f"\nnote: numpy B=1 ran t_stop={np_rows[1]['n_steps'] * TS:g} s "
            f"({np_rows[1]['n_steps']} steps, transient only: its per-step cost is an upper "
            "bound, so the B=1 speed-up is biased towards JAX)."
        )
    print(
        "iterations: JAX rows count solver steps per sample (Broyden steps for broyden, after "
        "one exact-Newton seed); numpy rows count exact Newton steps."
    )
    print(f"samples not converged to 1e-10 (all rows): {sum(r['not_converged'] for r in rows)}")
    n_div = sum(r.get("diverged", 0) for r in rows)
    if n_div:
        print(
            f"!!! {n_div} lane-samples DIVERGED (frozen lanes cost no solve: their run time "
            "is not the workload's) !!!"
        )
    for method, d in max_diff.items():
        ok = d <= 1e-8
        print(
            f"lane-0 state, numpy vs jax {method}: max |diff| = {d:.2e} "
            f"{'OK (<= 1e-8)' if ok else '!!! WARNING: EXCEEDS 1e-8 !!!'}"
        )
    if args.out:
        meta = dict(
            jax=jax.__version__, device=jax.devices()[0].device_kind, t_stop=args.t_stop, **horizon
        )
        meta["segments"] = args.segments
        args.out.write_text(json.dumps(dict(**meta, rows=rows), indent=2))
        print(f"rows written to {args.out}")


if __name__ == "__main__":
    main()
