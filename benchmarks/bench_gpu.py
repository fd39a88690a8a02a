"""UGV-steps/s of the thesis grid and of a 100-seed Monte Carlo, float64 and float32, on the
default JAX backend (the GPU when there is one, else the CPU), with float32's accuracy.

Workloads, metrics only, ``t_stop`` 40 s (the thesis; ``--t-stop`` shortens it, and
``bench_gpu.sh`` runs 10 s by default), Ts = 0.01:

- ``grid``: the thesis grid of ``bench_grid.py`` (:data:`bench_grid.GRID`, built by
  ``bench_grid.grid_config``): 144 points = 864 agent rows, 72 distinct lanes x 6 agents computed;
- ``mc``: the robust thesis problem over seeds, as ``experiments/run.py scenario=robust gamma=10
  "seed=[0,...,99]"`` builds it (``jaxugv.studies.config.validate``, ``jaxugv.studies.build.
  study_batch``): 6 agents, gamma = 10, seeds ``0..--seeds-1``, APF off: 100 lanes x 6 agents.

Each (workload, dtype) runs in a fresh worker process, because x64 must be decided before JAX
starts: ``JAXUGV_X64=0`` (read by ``jaxugv/__init__.py``) gives float32. The worker builds the
batch, runs it once through ``jaxugv.run_chunked`` (``first s``: trace, compile and run) and
again (``warm s``: already compiled). ``UGV-steps/s`` = agent rows x samples / warm s (the rows a
user gets; ``computed`` counts the distinct lanes only). Per run it prints the backend, the
status counts of the agent rows and the solver's health (``residual_max``, iterations); for
float32 the accuracy against the float64 run of the same workload: max |f32 - f64| of the final
errors ``err_*``, ``consumption`` and ``min_distance`` over the agent rows where neither run
diverged, relative to max |f64| and the largest elementwise relative difference.

What float32 costs (``JAXUGV_X64=0``), from two CPU runs whose output is in the message of the
commit that added this file: A, ``bench_gpu.sh`` as it is (``--t-stop 10``, 100 seeds), and B,
``--t-stop 2 --seeds 8 --loose-float64`` (the transient, where the solves are hardest).

- It cannot meet the default ``solver.tol`` (1e-10 on ``max |lam(T) - 2P(s(T) - r)|``): with
  costates of order 1e3-1e4 its residual floor is about 3e-4 to 5e-4. At 1e-10 (or 1e-4) the first
  solve iterates on rounding noise until the costate escapes: on run B's Monte Carlo (``--dtypes
  float32 --f32-tol 1e-10``) all 48 of 48 agent rows diverge at t = 0, failure ``costate_escape``.
  At 3e-4 the master stays unconverged. The benchmark therefore runs float32 at ``--f32-tol`` = 1e-3
  (float64 keeps 1e-10); ``--f32-tol 1e-10`` shows the failure.
- At 1e-3 float32 converges where float64 does: run A, Monte Carlo, 600 of 600 agent rows converged
  in both (``residual_max`` at most 1e-3 against 1e-10); grid, the same status on all 432
  lane-agents, 24 lanes diverged in both (at 2 s these were robust lanes below the critical gamma:
  all 12 of gamma 4 and 9 of gamma 2, failure ``saturated_game``).
- Final errors ``err_*`` (over the lane-agents where neither diverged), run A: at most 1.8e-5 (grid)
  and 1.3e-5 (Monte Carlo) apart in absolute terms (m, m/s, rad), at most 5e-5 of the largest
  |float64| value; elementwise relative differences reach 3.5e-3, and more on an ``err_theta`` of
  order 1e-7. ``consumption``: 1.2e-5 (grid) and 1.8e-6 (Monte Carlo) relative; ``min_distance``:
  3.3e-5 and 1.3e-5 relative (the first approach of agents that start 0.1 m apart).
- How much is the tolerance, how much the rounding (run B, 2 s): float64 at the same 1e-3 is about
  as far from float64 at 1e-10 in ``consumption`` (2.0e-6 relative, float32 1.5e-6) and
  ``min_distance`` (4.3e-5, float32 3.3e-5), and a third (grid: 2.6e-6 against 7.3e-6) to a
  fifteenth (Monte Carlo: 2.5e-7 against 3.8e-6) as far in the final errors. Mean solver iterations
  per sample fall from 2.5-3.6 to 0.9-1.3 (float64 at 1e-3: 1.0-1.2). In the transient, lanes near
  the critical gamma diverge at different times: at 2 s float32 has lost 3 more gamma-2 lanes and
  saved 1 (float64 at 1e-3: the same 3, and 2); by 10 s the sets agree.
- Speed on the CPU (one device, 2 cores shared with other jobs, so noisy): float32's warm calls ran
  2.9x (run A) and 1.8x-1.9x (run B) as fast as float64's on the Monte Carlo, but 0.7x-1.9x on the
  grid; float64 at 1e-3 ran 2.4x-3.2x and 1.1x-1.5x as fast (run B): on the CPU the gain comes
  mostly from the looser tolerance (fewer iterations), not from the narrower type. The GPU's are
  this benchmark's to measure.

Usage:  python benchmarks/bench_gpu.py [--only grid|mc] [--t-stop 40] [--seeds 100]
                                       [--dtypes float64,float32] [--chunk-size N]
                                       [--f32-tol 1e-3] [--loose-float64] [--budget S]
                                       [--out bench_gpu.json]
        benchmarks/bench_gpu.sh [same options]   (--t-stop 10 --budget 420, JSON to $OUT or
                                                  ./bench_gpu.json)

``--budget S`` bounds the whole run: each worker gets an equal share of the time left and is
stopped at its end. It skips its warm call when the first call (less its trace and compile) says
it would not fit; then, or when it is stopped during the warm call, its row has ``warm s`` null
and UGV-steps/s from the first call, compile included. A worker stopped in its first call leaves a
``timed_out`` row. The JSON is rewritten after every run, so a cut-off run keeps what finished.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_grid import ROOT, build_batch, grid_config, run_batch  # noqa: E402

WORKLOADS = ("grid", "mc")
DTYPES = ("float64", "float32")
F32_TOL = 1e-3  # float32's residual floor is about 5e-4 on these problems (module docstring)
MC_GAMMA = 10.0
COMPARED = ("consumption", "min_distance")  # and every err_* metric
STATUS = ("converged", "not_converged", "diverged")  # jaxugv.STATUS_NAMES (no JAX here)
DIVERGED = STATUS.index("diverged")


def mc_config(t_stop: float, seeds: int) -> dict:
    """The robust thesis problem over seeds ``0..seeds-1`` (6 agents, gamma 10, APF off)."""
    grid_config(t_stop)  # puts the checkout and tests/ on sys.path
    from tests_support import base_config

    seed = list(range(seeds))
    return base_config(plots=False, t_stop=t_stop, scenario="robust", gamma=MC_GAMMA, seed=seed)


def _compile_seconds() -> list[float]:
    """A list that JAX's trace, lowering and compile durations are appended to from now on."""
    from jax import monitoring

    durations = []

    def listen(event: str, seconds: float, **_):
        if event.startswith("/jax/core/compile/"):
            durations.append(seconds)

    monitoring.register_event_duration_secs_listener(listen)
    return durations


def _row(args, batch, metrics: dict, times: dict) -> dict:
    """The report of a run: where it ran, its timings, rates, status counts and solver health."""
    import jax
    import numpy as np

    diverged = metrics["status"] == DIVERGED  # [L, N]
    rows = metrics["status"][batch.inverse]  # [P, N]: the rows a user gets
    samples = batch.study.n_steps + 1
    wall = times["first_s"] if times["warm_s"] is None else times["warm_s"]
    residual = metrics["residual_max"][~diverged]
    stats = jax.devices()[0].memory_stats() or {}
    return dict(
        workload=args.workload,
        run=args.label,
        dtype=args.dtype,
        backend=jax.default_backend(),
        devices=str(jax.devices()),
        device_kind=jax.devices()[0].device_kind,
        jax=jax.__version__,
        x64=bool(jax.config.jax_enable_x64),
        result_dtype=str(metrics["consumption"].dtype),
        tol=batch.problem.solver.tol,
        chunk_size=args.chunk_size,
        points=len(batch.points),
        lanes=len(batch.first),
        n_agents=batch.study.n_agents,
        agent_rows=int(rows.size),
        samples=samples,
        **times,
        ugv_steps_per_s=rows.size * samples / wall,
        computed_ugv_steps_per_s=diverged.size * samples / wall,
        status={name: int((rows == code).sum()) for code, name in enumerate(STATUS)},
        diverged_rows=int((rows == DIVERGED).sum()),
        diverged_lanes=int(diverged.any(axis=1).sum()),
        # over the lane-agents that did not diverge (converged ones: <= tol by definition)
        residual_median=float(np.median(residual)) if residual.size else None,
        residual_max=float(residual.max()) if residual.size else None,
        iters_mean=float(metrics["newton_iters_mean"][~diverged].mean()) if residual.size else None,
        iters_max=int(metrics["newton_iters_max"].max()),
        device_peak_mib=stats.get("peak_bytes_in_use", 0) / 2**20 or None,
    )


def worker(args) -> None:
    """One run in this process: build, first call, warm call (skipped if it would pass
    ``args.deadline``). Writes the lane metrics (model order) and lane labels to ``args.metrics``
    (npz) and the report beside it (``.json``) after the first call, and again after the warm
    one: a worker stopped in its warm call leaves its first call's."""
    import warnings

    if args.workload == "grid":
        cfg = grid_config(args.t_stop)
    else:
        cfg = mc_config(args.t_stop, args.seeds)
    import jax
    import numpy as np

    from jaxugv.sim.metrics import metric_names

    if jax.config.jax_enable_x64 != (args.dtype == "float64"):
        raise RuntimeError(f"{args.dtype} run with jax_enable_x64={jax.config.jax_enable_x64}")
    if args.tol is not None:
        cfg["solver"]["tol"] = args.tol
    if args.dtype == "float32":
        # the builders ask for float64/int64 by name; without x64 JAX truncates them (wanted)
        warnings.filterwarnings("ignore", message="Explicitly requested dtype")
    t0 = time.perf_counter()
    batch = build_batch(cfg)
    times = dict(build_s=time.perf_counter() - t0)
    compiles = _compile_seconds()
    t0 = time.perf_counter()
    metrics = run_batch(batch, args.chunk_size)
    times.update(first_s=time.perf_counter() - t0, compile_s=sum(compiles), warm_s=None)
    labels = np.asarray([batch.points[i].label for i in batch.first])
    names = metric_names(batch.problem.model)  # the model's order (jax sorts dict keys)
    np.savez(args.metrics, labels=labels, **{k: metrics[k] for k in names})
    report = args.metrics.with_suffix(".json")
    report.write_text(json.dumps(_row(args, batch, metrics, times)))
    expected = 1.25 * (times["first_s"] - times["compile_s"]) + 5.0  # the warm call, a margin
    if args.deadline is not None and time.time() + expected > args.deadline:
        return
    t0 = time.perf_counter()
    again = run_batch(batch, args.chunk_size)
    times["warm_s"] = time.perf_counter() - t0
    times["repeat_identical"] = all(np.array_equal(metrics[k], again[k]) for k in metrics)
    report.write_text(json.dumps(_row(args, batch, metrics, times)))


def _difference(low, ref) -> dict:
    """max |low - ref|, that over max |ref| and the largest elementwise relative difference,
    over the entries finite in both (``min_distance`` is inf for an agent without neighbours)."""
    import numpy as np

    low, ref = np.asarray(low, np.float64), np.asarray(ref, np.float64)
    finite = np.isfinite(low) & np.isfinite(ref)
    low, ref = low[finite], ref[finite]
    if not low.size:
        return dict(max_abs=None, rel=None, max_rel=None, n=0)
    d = np.abs(low - ref)
    scale = np.abs(ref).max()
    nonzero = ref != 0
    return dict(
        max_abs=float(d.max()),
        rel=float(d.max() / scale) if scale else None,
        max_rel=float((d[nonzero] / np.abs(ref[nonzero])).max()) if nonzero.any() else None,
        n=int(d.size),
    )


def accuracy(low: dict, ref: dict) -> dict:
    """float32 lane metrics ``low`` against float64's ``ref`` (npz contents ``{name: [L, N]}``)."""
    import numpy as np

    low_div, ref_div = low["status"] == DIVERGED, ref["status"] == DIVERGED
    both = ~low_div & ~ref_div
    names = [k for k in ref if k.startswith("err_")] + list(COMPARED)
    out = dict(
        compared_rows=int(both.sum()),
        rows=int(both.size),
        metrics={k: _difference(low[k][both], ref[k][both]) for k in names},
    )
    iters = np.abs(low["newton_iters_mean"][both] - ref["newton_iters_mean"][both])
    out["iters_mean_abs_diff"] = float(iters.max()) if iters.size else None
    out["status_differs"] = int((low["status"] != ref["status"]).sum())  # lane-agents
    lanes = lambda mask: [str(x) for x in ref["labels"][mask]]
    low_lane, ref_lane = low_div.any(axis=1), ref_div.any(axis=1)
    out["diverged_only_here"] = lanes(low_lane & ~ref_lane)
    out["diverged_only_float64"] = lanes(ref_lane & ~low_lane)
    return out


def _line(row: dict) -> str:
    name = f"{row['workload']} {row['run']}"
    if row.get("error"):
        return f"{name}: FAILED ({row['error']})"
    if row.get("timed_out"):
        return f"{name}: TIMED OUT after {row['wall_s']:.0f} s (its share of the budget)"
    warm = f"{row['warm_s']:.2f} s" if row["warm_s"] is not None else "skipped (budget)"
    if row.get("warm_cut_off"):
        warm = "stopped at the end of its share of the budget"
    rate = "" if row["warm_s"] is not None else " (from the first call, compile included)"
    status = ", ".join(f"{n} {c}" for n, c in row["status"].items())
    return (
        f"{name} on {row['backend']} {row['devices']} (x64={row['x64']}, results "
        f"{row['result_dtype']}, tol {row['tol']:g}): {row['agent_rows']} agent rows "
        f"({row['lanes']} lanes x {row['n_agents']} computed) x {row['samples']} samples; "
        f"build {row['build_s']:.1f} s, first call {row['first_s']:.1f} s (trace + compile "
        f"{row['compile_s']:.1f} s), warm call {warm}: {row['ugv_steps_per_s']:.3g} "
        f"UGV-steps/s{rate} ({row['computed_ugv_steps_per_s']:.3g} computed); status of the "
        f"rows: {status}; {row['diverged_lanes']} lanes diverged; residual_max of the others "
        f"median {_g(row['residual_median'])} max {_g(row['residual_max'])}; iterations mean "
        f"{_g(row['iters_mean'])} max {row['iters_max']}"
        + (f"; device peak {row['device_peak_mib']:.0f} MiB" if row["device_peak_mib"] else "")
    )


_g = lambda v: "-" if v is None else f"{v:.3g}"


def _accuracy_lines(label: str, acc: dict) -> list[str]:
    lines = [
        f"  {label} vs float64: {acc['compared_rows']} of {acc['rows']} lane-agents (neither "
        "diverged); max |diff|, that / max |float64|, largest elementwise relative diff:"
    ]
    for name, d in acc["metrics"].items():
        lines.append(
            f"    {name:<14} {_g(d['max_abs']):>9}  {_g(d['rel']):>9}  {_g(d['max_rel']):>9}"
        )
    lines.append(f"    newton_iters_mean: max |diff| {_g(acc['iters_mean_abs_diff'])}")
    lines.append(
        f"    status differs on {acc['status_differs']} lane-agents; lanes diverged only in "
        f"{label}: {', '.join(acc['diverged_only_here']) or 'none'}; only in float64: "
        f"{', '.join(acc['diverged_only_float64']) or 'none'}"
    )
    return lines


def _run_worker(args, run: tuple, deadline: float | None, metrics: Path) -> dict:
    workload, label, dtype, tol = run
    cmd = [sys.executable, __file__, "--worker", "--workload", workload, "--label", label]
    cmd += ["--dtype", dtype, "--t-stop", str(args.t_stop), "--seeds", str(args.seeds)]
    cmd += ["--metrics", str(metrics)]
    for flag, value in (
        ("--tol", tol),
        ("--chunk-size", args.chunk_size),
        ("--deadline", deadline),
    ):
        if value is not None:
            cmd += [flag, repr(value)]
    env = dict(os.environ, JAXUGV_X64="1" if dtype == "float64" else "0")
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [env.get("PYTHONPATH")])])
    t0 = time.perf_counter()
    timeout = None if deadline is None else max(1.0, deadline - time.time())
    report = metrics.with_suffix(".json")
    try:
        out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        if report.exists():  # stopped in its warm call: the first call's report
            return dict(json.loads(report.read_text()), warm_cut_off=True)
        return dict(workload=workload, run=label, timed_out=True, wall_s=time.perf_counter() - t0)
    if out.returncode or not report.exists():
        print(out.stderr[-4000:], file=sys.stderr)
        tail = out.stderr.strip().splitlines()[-1:] or [f"exit {out.returncode}"]
        return dict(workload=workload, run=label, error=tail[0])
    return json.loads(report.read_text())


def plan(workloads, dtypes, f32_tol: float, loose: bool) -> list[tuple]:
    """``(workload, label, dtype, tol)`` of every run, float64 (the reference) first; ``tol``
    None keeps the config's ``solver.tol``."""
    runs = []
    for w in workloads:
        if "float64" in dtypes:
            runs.append((w, "float64", "float64", None))
        if "float32" in dtypes:
            runs.append((w, "float32", "float32", f32_tol))
        if loose:
            runs.append((w, f"float64 tol {f32_tol:g}", "float64", f32_tol))
    return runs


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--only", choices=WORKLOADS, default=None, help="one workload (both)")
    parser.add_argument("--t-stop", type=float, default=40.0, help="simulated s (thesis: 40)")
    parser.add_argument("--seeds", type=int, default=100, help="Monte-Carlo seeds 0..n-1")
    parser.add_argument("--dtypes", default="float64,float32")
    parser.add_argument("--chunk-size", type=int, default=None, help="lanes a call (all)")
    parser.add_argument("--f32-tol", type=float, default=F32_TOL, help="float32 solver.tol")
    parser.add_argument(
        "--loose-float64",
        action="store_true",
        help="also float64 at --f32-tol: the looser tolerance's share of float32's effect",
    )
    parser.add_argument("--budget", type=float, default=None, help="seconds for everything")
    parser.add_argument("--out", type=Path, default=None, help="JSON of every run")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--workload", choices=WORKLOADS, help=argparse.SUPPRESS)
    parser.add_argument("--label", help=argparse.SUPPRESS)
    parser.add_argument("--dtype", choices=DTYPES, help=argparse.SUPPRESS)
    parser.add_argument("--tol", type=float, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--deadline", type=float, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--metrics", type=Path, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        worker(args)
        return
    dtypes = [d for d in args.dtypes.split(",") if d]
    if not dtypes or set(dtypes) - set(DTYPES):
        parser.error(f"--dtypes {args.dtypes!r}: a comma-separated subset of {','.join(DTYPES)}")
    workloads = [args.only] if args.only else list(WORKLOADS)
    runs = plan(workloads, dtypes, args.f32_tol, args.loose_float64)
    end = None if args.budget is None else time.time() + args.budget
    meta = {k: getattr(args, k) for k in ("t_stop", "seeds", "chunk_size", "f32_tol", "budget")}
    results = dict(meta=meta, runs=[], accuracy={})
    print(
        f"bench_gpu: {', '.join(f'{w} {label}' for w, label, _, _ in runs)}; t_stop "
        f"{args.t_stop:g} s, {args.seeds} seeds, float32 tol {args.f32_tol:g}"
        + ("" if end is None else f", budget {args.budget:.0f} s"),
        flush=True,
    )
    import numpy as np

    with tempfile.TemporaryDirectory() as tmp:
        done = {}  # (workload, label) -> metrics file of a run that reported
        for i, (workload, label, dtype, tol) in enumerate(runs):
            deadline = None if end is None else time.time() + (end - time.time()) / (len(runs) - i)
            path = Path(tmp) / f"{i}.npz"
            row = _run_worker(args, (workload, label, dtype, tol), deadline, path)
            results["runs"].append(row)
            print(_line(row), flush=True)
            if "error" not in row and "timed_out" not in row:
                done[workload, label] = path
            ref = done.get((workload, "float64"))
            if label != "float64" and ref and (workload, label) in done:
                acc = accuracy(dict(np.load(path)), dict(np.load(ref)))
                results["accuracy"].setdefault(workload, {})[label] = acc
                print("\n".join(_accuracy_lines(label, acc)), flush=True)
            if args.out:
                args.out.write_text(json.dumps(results, indent=2))
    if args.out:
        print(f"written to {args.out}")


if __name__ == "__main__":
    main()
