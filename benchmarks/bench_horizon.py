"""Closed-loop speed against the horizon: single vs multiple shooting, and CasADi, in one run.

Workload (bench_closed_loop.py's): B independent single UGVs of the thesis problem, s0 = (5,0,0),
ref = (20,0,pi/6), Q = (1e4,500,200), R = (15,15), P = (30,50,50), u_max = 20, Ts = 0.01, plain
NMPC, float64, one JAX CPU device; lane b has the plant disturbance ``thesis_disturbance(b)``;
--t-stop 4 (400 samples: the transient, where the solves work hardest). Rows (JAX, B = each of
--batch-sizes, default 1 and 64):

  Tp = 0.1, H = 20,  M = 1   single shooting (broyden: the default Problem, the ratio reference;
                             newton: exact Newton, the like-for-like single-shooting row)
  Tp = 0.1, H = 20,  M = 4   multiple shooting at the thesis horizon (its overhead)
  Tp = 1.0, H = 200, M = --long-segments (default 10 and 20), 5 ms RK4 steps as at Tp = 0.1,
                             broyden (the segment Jacobians carried, the default) and newton

compile s = trace + lower + XLA compile, timed apart; run s = best of --repeats calls of the
compiled loop (--long-repeats for the slow Tp = 1 rows); us/UGV-step = run s / (B (n_steps + 1))
1e6; ratio = us/UGV-step over that of the Tp = 0.1 M = 1 broyden row at the same B. "nc / div"
counts lane-samples not converged (diverged included) / diverged. A diverged lane is frozen and
costs no more solves, so a row with div > 0 (flagged "!!") times the stall before the freeze
(continuation plus `patience` samples at the Newton cap), not the workload.

CasADi rows (benchmarks/casadi_reference.py, ``simulate_casadi``): direct multiple shooting of
the same optimal control problem, N = Tp / 5 ms intervals (--casadi-intervals 200 at Tp = 1, and
N = 20 at Tp = 0.1 for context), one RK4 step of h = 5 ms per interval on the state augmented by
the running cost, piecewise-constant control boxed by |u_i| <= u_max, SQP (``sqpmethod``, exact
Hessian, qrqp, tol 1e-8), warm start shifted by Ts = 2h; it applies U_0 for Ts to the RK4 plant
with the true w; the time is the whole receding-horizon Python loop (solve + plant step). CasADi
solves one lane at a time, so it runs lane 0 (seed 0) only; its us/UGV-step at B = 64 is that of
B = 1 (64 lanes cost 64 times one lane on one core), listed as "64 (scaled)" with the ratio
against the JAX B = 64 reference.

Agreement (JAX Tp = 1 lane 0 against CasADi at Tp = 1, max over the 401 samples per state
component): the two discretise differently. JAX applies the continuous PMP control u*(t_k), the
direct method the optimal constant control over its first 5 ms interval; while the control moves
(u1 leaves saturation) the closed loops drift apart by O(h), which halves when CasADi's N
doubles (--casadi-check-intervals 400 runs N = 400, h = 2.5 ms, to show it). Expected, and
checked: |dx| <= 0.05, |dv| <= 0.12 (about twice what was measured at N = 200), x and v
differences halve from N = 200 to 400 (ratio 1.6-2.4), the final state (t_stop, after the
transient) agrees to 1e-3. theta is not O(h): at Tp = 1 the PMP feedback on theta is stiff
while u1 is saturated (rate sqrt(|lam2 u1| / (2 R22)), over 200/s), so held for Ts = 10 ms it
overshoots: the JAX loop's omega alternates in sign from sample to sample, growing to about 11
rad/s and dying out as u1 leaves saturation, and theta dips to about -0.055 rad where CasADi's
stays near +1e-3 (measured: with Ts = 5 ms the JAX loop does not oscillate and its theta matches
CasADi's). So theta is checked to 0.1 rad only, and the size of that oscillation is printed.
A diverged JAX row is reported, not compared.

Cost split (on by default; --no-split skips it, --split-only runs only it): one Newton step of
``jaxugv.ocp.multishoot.solve_multiple_shooting`` at Tp = 1, M = each of --split-segments (default
10: 57 unknowns; 20: 117), at the thesis first sample (the iterate of a 10-stage continuation
solve), in its pieces: the Jacobian (``segment_flows``: the vmapped jacfwd over segments, the
residual and the terminal row), the linear solve by the backward Riccati sweep the solver uses
(``_riccati_sweep``) and, as the baseline it replaced, the dense assembly of ``dG/dX`` solved for
``[-G, e_lam]`` by ``jnp.linalg.solve`` (LAPACK), and one line-search trial (``_full_residual``:
a plain integration). Each piece is
compiled alone, vmapped over B lanes, repeated K times inside one ``lax.fori_loop`` (each
repetition depends on the last, so nothing is hoisted) and timed best of --repeats; us per call
of the B lanes and the share of a step (Jacobian + solve + one trial) are printed.

Usage:  python benchmarks/bench_horizon.py [--t-stop 4] [--batch-sizes 1,64] [--out rows.json]
        python benchmarks/bench_horizon.py --split-only --split-segments 10,20
"""

import argparse
import json
import sys
import time
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import jaxugv as J  # noqa: I001  (enables float64 before jax arrays are made)
from jaxugv.models.dynamics import THESIS
from jaxugv.ocp import multishoot as ms

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_closed_loop as bc  # noqa: E402
import casadi_reference as cr  # noqa: E402

H_STEP = 0.005  # RK4 step of every row (Tp / horizon_steps)
TOL = dict(x=0.05, v=0.12, theta=0.1, final=1e-3, ratio=(1.6, 2.4))


def jax_rows(args, n_steps):
    cases = [(0.1, 20, 1, "broyden"), (0.1, 20, 1, "newton"), (0.1, 20, 4, "newton")]
    cases += [(1.0, 200, m, method) for m in args.long_segments for method in ("broyden", "newton")]
    rows, paths = [], {}
    for tp, h, m, method in cases:
        for b in args.batch_sizes:
            repeats = args.repeats if tp == 0.1 else args.long_repeats
            row, lane0 = bc.bench_jax(
                method, b, n_steps, repeats, tp=tp, horizon_steps=h, segments=m
            )
            row["solver"] = f"jax {method}" if m == 1 else f"jax {method} (ms)"
            rows.append(row)
            if (tp, m) not in paths:  # lane 0 (seed 0): the same path at every B
                paths[(tp, m)] = (lane0, row["diverged"])
            print(
                f"  jax Tp={tp:g} H={h} M={m} {method} B={b}: compile {row['compile_s']:.1f} s, "
                f"run {row['run_s']:.2f} s, {row['us_per_step']:.1f} us/UGV-step, "
                f"nc/div {row['not_converged']}/{row['diverged']}",
                flush=True,
            )
    return rows, paths


def casadi_row(tp, n_intervals, n_steps, repeats):
    w = np.asarray(J.thesis_disturbance(0))
    runs = [
        cr.simulate_casadi(n_steps, w=w, tp=tp, n_intervals=n_intervals) for _ in range(repeats)
    ]
    best = min(runs, key=lambda o: o["wall_s"])
    row = dict(
        impl="casadi",
        solver=f"casadi sqp N={n_intervals}",
        method="sqpmethod",
        B=1,
        n_steps=n_steps,
        tp=tp,
        horizon_steps=n_intervals,
        segments=n_intervals,
        compile_s=best["build_s"],
        run_s=best["wall_s"],
        us_per_step=best["per_step_us"],
        mean_iter=float(best["sqp_iters"].mean()),
        lane_max_iter=float(best["sqp_iters"].mean()),  # one lane
        not_converged=int((~best["success"]).sum()),
        diverged=0,
    )
    print(
        f"  casadi Tp={tp:g} N={n_intervals}: build {row['compile_s']:.2f} s, "
        f"run {row['run_s']:.2f} s, {row['us_per_step']:.0f} us/UGV-step",
        flush=True,
    )
    return row, best["s"], best["u"]


def print_table(rows):
    ref = {
        r["B"]: r["us_per_step"]
        for r in rows
        if r["impl"] == "jax" and r["tp"] == 0.1 and r["segments"] == 1 and r["method"] == "broyden"
    }
    print(
        "\n| solver | Tp s | H | M | B | compile s | run s | us/UGV-step | ratio vs Tp=0.1 M=1 "
        "| mean iter/sample | lane-max iter/sample | nc / div |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    out = []
    for r in rows:
        scaled = [r]
        if r["impl"] == "casadi":  # per lane: B lanes cost B times one lane
            scaled += [dict(r, B=b, scaled=True) for b in sorted(ref) if b != 1]
        for s in scaled:
            ratio = s["us_per_step"] / ref[s["B"]] if s["B"] in ref else float("nan")
            b = f"{s['B']} (scaled)" if s.get("scaled") else str(s["B"])
            m = "-" if s["impl"] == "casadi" else s["segments"]
            run = "-" if s.get("scaled") else f"{s['run_s']:.3f}"
            flag = " !!" if s["diverged"] else ""
            print(
                f"| {s['solver']} | {s['tp']:g} | {s['horizon_steps']} | {m} | {b} | "
                f"{s['compile_s']:.2f} | {run} | {s['us_per_step']:.1f} | {ratio:.2f}x | "
                f"{s['mean_iter']:.2f} | {s['lane_max_iter']:.2f} | "
                f"{s['not_converged']} / {s['diverged']}{flag} |"
            )
            out.append(dict(s, ratio=ratio))
    print(
        "H: RK4 steps over Tp (casadi: intervals, one RK4 step each); compile: casadi's NLP "
        "build; iter: Newton steps (jax; broyden: Broyden steps) or SQP iterations (casadi), "
        "lane-max: per sample the most of any of the B lanes (a vmapped while loop runs that "
        "many); "
        "nc / div: lane-samples not converged / diverged (!!: diverged lanes are frozen, so "
        "that row's time is not the workload's)."
    )
    return out


def agreement(paths, cas, n_steps):
    """Print and check JAX Tp=1 lane 0 against CasADi (see the module docstring)."""
    print("\nagreement, lane 0 (seed 0), JAX Tp=1 vs CasADi Tp=1, max over samples |ds|:")
    ok_all, n_lo = True, min(cas)
    for (tp, m), (s_jax, diverged) in sorted(paths.items()):
        if tp != 1.0:
            continue
        if diverged:
            print(f"  M={m}: DIVERGED (lane-samples: {diverged}), not compared")
            continue
        d = {n: np.abs(s - s_jax) for n, (s, _) in cas.items()}
        for n in sorted(d):
            mx, fin = d[n].max(0), d[n][-1].max()
            print(
                f"  M={m} vs N={n}: x {mx[0]:.2e}  v {mx[1]:.2e}  theta {mx[2]:.2e}  "
                f"at t_stop {fin:.2e}"
            )
        mx, fin = d[n_lo].max(0), d[n_lo][-1].max()
        checks = [
            ("|dx| <= 0.05", mx[0] <= TOL["x"]),
            ("|dv| <= 0.12", mx[1] <= TOL["v"]),
            ("|dtheta| <= 0.1", mx[2] <= TOL["theta"]),
            ("final |ds| <= 1e-3", fin <= TOL["final"]),
        ]
        if len(d) > 1:
            n_hi = max(d)
            ratio = d[n_lo].max(0)[:2] / d[n_hi].max(0)[:2]
            lo, hi = TOL["ratio"]
            checks.append(
                (
                    f"x, v halve N={n_lo}->{n_hi} (ratios {ratio[0]:.2f}, {ratio[1]:.2f})",
                    bool(np.all((ratio > lo) & (ratio < hi))),
                )
            )
        for name, ok in checks:
            ok_all &= ok
            print(f"    {'PASS' if ok else 'FAIL'}  {name}")
        d2 = np.diff(s_jax[:, 2]) / bc.TS  # theta rate over each sample: omega + w2
        flips = int((np.sign(d2[1:]) * np.sign(d2[:-1]) < 0).sum())
        print(
            f"    theta: JAX min {s_jax[:, 2].min():+.4f} rad, CasADi N={n_lo} min "
            f"{cas[n_lo][0][:, 2].min():+.4f}; JAX theta-rate sign flips between consecutive "
            f"samples: {flips}, max |theta rate| {np.abs(d2).max():.2f} rad/s (CasADi "
            f"{np.abs(np.diff(cas[n_lo][0][:, 2]) / bc.TS).max():.2f})"
        )
    return ok_all


# ----------------------------------------------------------------------------- cost split


def _repeat(piece, k):
    """``x -> `` ``piece`` applied ``k`` times in one ``fori_loop``, each on an input that
    depends on the previous output (``x + 1e-300 acc``: the same value, not foldable)."""

    def run(*xs):
        def body(_, acc):
            out = piece(*(x + 1e-300 * acc for x in xs))
            return acc + 1e-300 * sum(jnp.sum(o) for o in jax.tree.leaves(out))

        return jax.lax.fori_loop(0, k, body, jnp.zeros((), xs[0].dtype))

    return run


def _time_piece(piece, args, repeats, target_s=0.3):
    """us per call of ``piece(*args)`` (already vmapped), compiled, best of ``repeats``."""

    def timed(k):
        f = jax.jit(_repeat(piece, k)).lower(*args).compile()
        f(*args).block_until_ready()
        best = np.inf
        for _ in range(repeats):
            t0 = time.perf_counter()
            f(*args).block_until_ready()
            best = min(best, time.perf_counter() - t0)
        return best

    t = timed(4) / 4  # calibrate the repeat count to about target_s per timing
    k = int(np.clip(target_s / max(t, 1e-7), 4, 20000))
    return timed(k) / k * 1e6, k


def cost_split(segments, batch_sizes, repeats):
    tp, h = 1.0, 200
    cp = J.ControllerParams(
        Q=jnp.asarray(bc.Q, jnp.float64),
        R=jnp.asarray(bc.R, jnp.float64),
        P=jnp.asarray(bc.P, jnp.float64),
        u_max=jnp.asarray(bc.U_MAX),
        inv_gamma=jnp.asarray(0.0),
        w_bound=jnp.asarray([np.inf, np.inf]),
        tp=jnp.asarray(tp),
    )
    s0, r, d = (jnp.asarray(a, jnp.float64) for a in (bc.S0, bc.REF, np.zeros(3)))
    kw = dict(horizon_steps=h, model=THESIS, field=None)
    sol = jax.jit(
        partial(
            ms.continuation_solve, segments=segments, tp_steps=10, horizon_steps=h, model=THESIS
        )
    )(s0, r, d, cp)
    X = ms.pack(sol.lam0, sol.nodes)
    n, nx = X.shape[0], s0.shape[0]
    print(
        f"\ncost split of one Newton step, Tp={tp:g} H={h} M={segments} ({n} unknowns), "
        f"thesis first sample (continuation iterate: status {int(sol.status)}, "
        f"residual {float(sol.residual):.1e}):"
    )

    def flows(X):  # what both solves start from: segment Jacobians, residual, terminal row
        Z0 = ms._unpack(X, s0, segments)
        Z_end, Jac = ms.segment_flows(Z0, r, d, cp, **kw)
        C = jax.jacfwd(ms._terminal)(Z_end[-1], r, cp)
        return Jac, ms._residual(Z0, Z_end, r, cp), C

    def dense(Jac, G, C):  # the baseline: dG/dX assembled densely, [A | -G, e_lam] solved
        A = _dense_jacobian(Jac, C)
        rhs = jnp.concatenate([-G[:, None], jnp.eye(n, nx, -n + nx)], 1)
        return jnp.linalg.solve(A, rhs)

    trial = partial(
        ms._full_residual, s0=s0, r=r, d=d, cp=cp, segments=segments, **kw
    )  # one line-search trial
    Jac1, G1, C1 = jax.jit(flows)(X)
    x_dense = dense(Jac1, G1, C1)[:, 0]
    x_sweep = ms._riccati_sweep(Jac1, G1, C1)[0]
    err = float(jnp.abs(x_dense - x_sweep).max() / jnp.abs(x_dense).max())
    cond = float(jnp.linalg.cond(_dense_jacobian(Jac1, C1)))
    rows = []
    for b in batch_sizes:
        Xb = jnp.broadcast_to(X, (b, n))
        args = tuple(jnp.broadcast_to(a, (b, *a.shape)) for a in (Jac1, G1, C1))
        t = {}
        t["jacobian (segment_flows)"] = _time_piece(jax.vmap(flows), (Xb,), repeats)
        t["solve: dense LAPACK (before)"] = _time_piece(jax.vmap(dense), args, repeats)
        t["solve: Riccati sweep (jaxugv)"] = _time_piece(
            jax.vmap(lambda *a: ms._riccati_sweep(*a)[0]), args, repeats
        )
        t["line-search trial (residual)"] = _time_piece(jax.vmap(trial), (Xb,), repeats)
        jac, den, swp, tri = (v[0] for v in t.values())
        for name, (us, k) in t.items():
            rows.append(dict(B=b, piece=name, us_per_call=us, us_per_lane=us / b, k=k))
        rows.append(dict(B=b, piece="step (dense)", us_per_call=jac + den + tri))
        rows.append(dict(B=b, piece="step (sweep)", us_per_call=jac + swp + tri))
        for row in rows[-6:]:
            row["share_dense_step"] = row["us_per_call"] / (jac + den + tri)
            row["share_sweep_step"] = row["us_per_call"] / (jac + swp + tri)
            row["us_per_lane"] = row["us_per_call"] / b
    print("\n| B | piece | us per call (B lanes) | us per lane | share of dense step "
          "| share of sweep step |")  # fmt: skip
    print("|---:|---|---:|---:|---:|---:|")
    for row in rows:
        print(
            f"| {row['B']} | {row['piece']} | {row['us_per_call']:.1f} | "
            f"{row['us_per_lane']:.2f} | {row['share_dense_step']:.0%} | "
            f"{row['share_sweep_step']:.0%} |"
        )
    print(
        f"step = jacobian + solve + one trial (the line search takes >= 1 trial per step); "
        f"the sweep's step equals the dense one to {err:.1e} (relative to max |dX|), "
        f"cond(dG/dX) = {cond:.1e}."
    )
    return rows


def _dense_jacobian(Jac, C):
    """``dG/dX`` assembled densely (the solver's layout before the Riccati sweep): identity on
    ``z_j``, ``-J_j`` on ``z_{j-1}`` (only ``lam0``'s columns of ``z_0``), ``C J_M`` last."""
    M, n2, _ = Jac.shape
    nx = n2 // 2
    m = (M - 1) * n2
    eye = jnp.eye(M - 1, dtype=Jac.dtype)
    sub = jnp.einsum("ij,iab->iajb", eye, -Jac[:-1]).reshape(m, m)
    cont = jnp.concatenate([sub, jnp.zeros((m, n2), Jac.dtype)], 1)
    cont = cont + jnp.concatenate([jnp.zeros((m, n2), Jac.dtype), jnp.eye(m, dtype=Jac.dtype)], 1)
    term = jnp.concatenate([jnp.zeros((nx, m), Jac.dtype), C @ Jac[-1]], 1)
    return jnp.concatenate([cont, term])[:, nx:]


def ints(text):
    return [int(x) for x in text.split(",") if x]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--batch-sizes", type=ints, default=[1, 64])
    ap.add_argument("--t-stop", type=float, default=4.0, help="simulated seconds (4: transient)")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs, best kept")
    ap.add_argument("--long-segments", type=ints, default=[10, 20], help="M at Tp = 1")
    ap.add_argument(
        "--long-repeats", type=int, default=2, help="timed runs of the Tp = 1 rows (slow)"
    )
    ap.add_argument("--casadi-intervals", type=int, default=200, help="CasADi N at Tp = 1")
    ap.add_argument(
        "--casadi-check-intervals",
        type=int,
        default=400,
        help="a second CasADi N at Tp = 1 for the O(h) check (0: skip)",
    )
    ap.add_argument("--casadi-repeats", type=int, default=2)
    ap.add_argument("--no-casadi", action="store_true")
    ap.add_argument("--split-segments", type=ints, default=[10], help="M of the cost split")
    split = ap.add_mutually_exclusive_group()
    split.add_argument("--no-split", action="store_true", help="skip the Newton-step cost split")
    split.add_argument("--split-only", action="store_true", help="only the cost split")
    ap.add_argument("--out", type=Path, default=None, help="write all rows as JSON here")
    args = ap.parse_args()
    n_steps = int(round(args.t_stop / bc.TS))
    dev = jax.devices()
    print(
        f"jax {jax.__version__}, {len(dev)} device(s) {dev[0].device_kind} ({dev[0].platform}), "
        f"x64={jax.config.jax_enable_x64}, t_stop={args.t_stop} s ({n_steps} steps), "
        f"repeats={args.repeats}, B={args.batch_sizes}",
        flush=True,
    )
    if len(dev) != 1:
        print("!!! expected one JAX device: unset XLA_FLAGS device counts !!!")
    t_start = time.perf_counter()
    result = dict(jax=jax.__version__, device=dev[0].device_kind, t_stop=args.t_stop)
    ok = True
    if not args.split_only:
        rows, paths = jax_rows(args, n_steps)
        cas = {}
        if args.no_casadi or cr.ca is None:
            print(cr.INSTALL_HINT if cr.ca is None else "  casadi skipped")
        else:
            row, *_ = casadi_row(0.1, int(round(0.1 / H_STEP)), n_steps, args.casadi_repeats)
            rows.append(row)
            for n in [args.casadi_intervals, args.casadi_check_intervals]:
                if n:  # the check run is not a timing: one repeat
                    reps = args.casadi_repeats if n == args.casadi_intervals else 1
                    row, s, u = casadi_row(1.0, n, n_steps, reps)
                    rows.append(row)
                    cas[n] = (s, u)
        result["rows"] = print_table(rows)
        if cas:
            ok = agreement(paths, cas, n_steps)
    if not args.no_split:
        result["split"] = [
            cost_split(m, args.batch_sizes, args.repeats) for m in args.split_segments
        ]
    print(f"\nwall {time.perf_counter() - t_start:.0f} s")
    if args.out:
        args.out.write_text(json.dumps(result, indent=2, default=float))
        print(f"rows written to {args.out}")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
