"""CasADi SQP NMPC of the same single-UGV closed loop: an independent direct-method baseline.

Written from SPEC §1-§2 (not from the JAX code); used as a speed baseline against the
Pontryagin costate-shooting NMPC of ``jaxugv`` (issue 4, item 8) and as a loose cross-check.

Problem (thesis parameters, one UGV, plain NMPC): state s = (x, v, theta), control u = (F, omega),
    xdot = v,   vdot = F cos(theta) + w1,   thetadot = omega + w2
(``jaxugv.models.dynamics.ugv`` with d = 0). The controller predicts with w = 0; only the plant
gets the
true constant w. At each sample t_k, over [t_k, t_k + Tp],
    min  int (s-r)'Q(s-r) + u'Ru dt + (s(T)-r)'P(s(T)-r)   s.t.  |u_i| <= u_max,
Q = diag(1e4, 500, 200), R = diag(15, 15), P = diag(30, 50, 50), u_max = 20, Tp = 0.1,
r = (20, 0, pi/6), s0 = (5, 0, 0), Ts = 0.01.

Discretisation (direct multiple shooting): N = 20 intervals of h = Tp/N, the control piecewise
constant per interval (decision variables U [2, N], box-bounded), shooting nodes X [3, N+1] with
X_0 = s_k (an equality constraint on a parameter) and X_{j+1} = Phi(X_j, U_j) (defect
constraints), Phi = one classic RK4 step of size h on the state **augmented by the running cost**
(cdot = L(s, u)), so the running cost is integrated by the same RK4 (4th order quadrature), not
by the rectangle rule; the objective is sum_j c_j + terminal cost at X_N.

Solver: ``nlpsol('solver', 'sqpmethod', ...)`` with the exact Hessian of the Lagrangian and the
built-in active-set QP solver ``qrqp`` (ships with the pip wheel), or ``ipopt`` for reference.
The Hessian is used as is (``convexify_strategy='none'``): sqpmethod's ``'regularize'`` slowed
the SQP to linear convergence (about 30 iterations per sample instead of 2-4) on this problem,
where the cost terms dominate the Lagrangian Hessian; if a QP ever fails, the sample reports
``success = False`` (checked by the test).

Receding horizon: each sample is warm-started from the previous solution shifted by
m = round(Ts / h) intervals (m = 2: Ts = Tp/10 = 2h; primal X, U and the multipliers, the last
interval repeated; the first node is then overwritten by the measured state). u_k =
U_0 (the control of the first interval of length h = 0.005 s) is applied for Ts to the plant, one
RK4 step of size Ts with the true w. The PMP controller instead applies u*(t_k), the continuous
optimal control at t_k; the two differ by O(h) while the control changes fast (u1 leaves
saturation in the first samples), and the closed loops drift apart accordingly. Measured over the
400-sample transient at N = 20: max |s_casadi - s_jax| = (0.22, 0.25, 0.008) in (x, v, theta),
max |u| difference (1.9, 0.05); it halves each time N doubles (N = 40, 80, 160: 0.107, 0.053,
0.026 in x), i.e. the CasADi closed loop converges to the JAX one at first order in h. So the two
agree only to about 1e-1 in the states at the default N = 20; this is the discretisation, not a
solver tolerance (both converge to 1e-8 or better at every sample).

Logs n_steps + 1 samples (as ``jaxugv.simulate`` and ``numpy_reference``): the last sample is
solved, not applied. Timing covers solve + plant step of every sample (NLP construction apart).

Needs the optional dependency ``casadi`` (``pip install 'jaxugv[bench]'`` or
``pip install casadi``); without it the module imports, and its functions raise ImportError.
"""

from __future__ import annotations

import time

import numpy as np

try:
    import casadi as ca
except ImportError:  # optional benchmark dependency
    ca = None

INSTALL_HINT = (
    "casadi is not installed: the CasADi baseline is an optional benchmark dependency; "
    "install it with  pip install 'jaxugv[bench]'  (or  pip install casadi)"
)

S0, REF = (5.0, 0.0, 0.0), (20.0, 0.0, np.pi / 6)
Q, R, P = (1e4, 500.0, 200.0), (15.0, 15.0), (30.0, 50.0, 50.0)
U_MAX, TP, TS, N_INTERVALS = 20.0, 0.1, 0.01, 20


def _require_casadi():
    if ca is None:
        raise ImportError(INSTALL_HINT)


def _plant_rk4(s, u, w, dt):
    """One RK4 step of the true plant (numpy), control and disturbance held."""
    f = lambda s: np.array([s[1], u[0] * np.cos(s[2]) + w[0], u[1] + w[1]])
    k1 = f(s)
    k2 = f(s + 0.5 * dt * k1)
    k3 = f(s + 0.5 * dt * k2)
    k4 = f(s + dt * k3)
    return s + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def build_nlp(
    solver="sqpmethod",
    *,
    ref=REF,
    Q=Q,
    R=R,
    P=P,
    u_max=U_MAX,
    tp=TP,
    n_intervals=N_INTERVALS,
    tol=1e-8,
    max_iter=50,
):
    """The multiple-shooting NLP as a CasADi solver; returns ``(solver, bounds dict, sizes)``.

    Decision vector ``z = [X (3 x (N+1), column-major), U (2 x N)]``; parameter ``p = s_k``;
    constraints ``g = [X_0 - p, X_{j+1} - Phi(X_j, U_j) for j < N]`` all equal to zero.
    """
    _require_casadi()
    N, h = n_intervals, tp / n_intervals
    r, Qd, Rd, Pd = (ca.DM(list(a)) for a in (ref, Q, R, P))
    s, u = ca.SX.sym("s", 3), ca.SX.sym("u", 2)
    e = s - r
    L = ca.dot(Qd * e, e) + ca.dot(Rd * u, u)
    f = ca.Function("f", [s, u], [ca.vertcat(s[1], u[0] * ca.cos(s[2]), u[1]), L])

    def aug(z, u):
        sd, l = f(z[:3], u)
        return ca.vertcat(sd, l)

    z0 = ca.vertcat(s, 0)
    k1 = aug(z0, u)
    k2 = aug(z0 + 0.5 * h * k1, u)
    k3 = aug(z0 + 0.5 * h * k2, u)
    k4 = aug(z0 + h * k3, u)
    zN = z0 + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
    phi = ca.Function("phi", [s, u], [zN[:3], zN[3]])

    X, U, p = ca.SX.sym("X", 3, N + 1), ca.SX.sym("U", 2, N), ca.SX.sym("p", 3)
    Xn, C = phi.map(N)(X[:, :N], U)
    eT = X[:, N] - r
    J = ca.sum2(C) + ca.dot(Pd * eT, eT)
    g = ca.vertcat(X[:, 0] - p, ca.vec(X[:, 1:] - Xn))
    nlp = {"x": ca.vertcat(ca.vec(X), ca.vec(U)), "p": p, "f": J, "g": g}
    nx, ng = 3 * (N + 1) + 2 * N, 3 * (N + 1)

    if solver == "sqpmethod":
        opts = {
            "qpsol": "qrqp",
            "qpsol_options": {"print_iter": False, "print_header": False, "error_on_fail": False},
            "convexify_strategy": "none",
            "max_iter": max_iter,
            "tol_pr": tol,
            "tol_du": tol,
            "print_time": False,
            "print_header": False,
            "print_iteration": False,
            "print_status": False,
        }
    elif solver == "ipopt":
        opts = {
            "print_time": False,
            "ipopt": {
                "print_level": 0,
                "sb": "yes",
                "tol": tol,
                "max_iter": max_iter,
                "warm_start_init_point": "yes",
                "mu_init": 1e-4,
            },
        }
    else:
        raise ValueError(f"solver must be 'sqpmethod' or 'ipopt', not {solver!r}")
    nlps = ca.nlpsol("solver", solver, nlp, opts)
    lbx = np.full(nx, -np.inf)
    ubx = np.full(nx, np.inf)
    lbx[3 * (N + 1) :], ubx[3 * (N + 1) :] = -u_max, u_max
    bounds = dict(lbx=lbx, ubx=ubx, lbg=np.zeros(ng), ubg=np.zeros(ng))
    return nlps, bounds, (N, nx, ng)


def _shift(x, lam_x, lam_g, N, m):
    """Shift a solution by ``m`` intervals (the last node / interval repeated)."""
    X, U = x[: 3 * (N + 1)].reshape(N + 1, 3), x[3 * (N + 1) :].reshape(N, 2)
    LX, LU = lam_x[: 3 * (N + 1)].reshape(N + 1, 3), lam_x[3 * (N + 1) :].reshape(N, 2)
    G = lam_g.reshape(N + 1, 3)
    sh = lambda A: np.concatenate([A[m:]] + [A[-1:]] * m) if m else A.copy()
    return (
        np.concatenate([sh(X).ravel(), sh(U).ravel()]),
        np.concatenate([sh(LX).ravel(), sh(LU).ravel()]),
        sh(G).ravel(),
    )


def simulate_casadi(
    n_steps, w=(0.0, 0.0), solver="sqpmethod", *, s0=S0, ts=TS, shift=True, **nlp_kw
):
    """Receding-horizon closed loop of one UGV with the CasADi NMPC; ``n_steps + 1`` samples.

    Returns a dict: ``s [T, 3]`` state at t_k, ``u [T, 2]`` applied control, ``wall_s`` (solve +
    plant over all T samples, Python loop included), ``per_step_us`` (= wall_s / T * 1e6),
    ``sqp_iters [T]`` (solver iterations per sample; Ipopt's for ``solver='ipopt'``),
    ``success [T]`` (solver reported success), ``build_s`` (NLP construction, not in wall_s),
    ``solver_wall_s`` (the time inside the solver calls alone, CasADi's argument conversion
    included: wall_s less the plant step, shifting and logging).
    ``nlp_kw`` go to :func:`build_nlp` (e.g. ``n_intervals``, ``tol``). ``shift=False`` reuses
    the previous solution unshifted (only its first node reset to the measured state): on the
    400-sample transient that needs about 20% fewer SQP iterations than the proper shift (2-3
    per sample either way, at tol 1e-8), so the shift is the default only because it is the
    textbook warm start.
    """
    _require_casadi()
    t0 = time.perf_counter()
    nlps, bounds, (N, nx, ng) = build_nlp(solver, **nlp_kw)
    build_s = time.perf_counter() - t0
    T = n_steps + 1
    out_s, out_u = np.zeros((T, 3)), np.zeros((T, 2))
    iters, success = np.zeros(T, dtype=int), np.zeros(T, dtype=bool)
    s = np.asarray(s0, dtype=float)
    w = np.asarray(w, dtype=float)
    x = np.concatenate([np.tile(s, N + 1), np.zeros(2 * N)])  # cold start: hold s, u = 0
    lam_x, lam_g = np.zeros(nx), np.zeros(ng)
    m = max(1, round(ts / (nlp_kw.get("tp", TP) / N))) if shift else 0  # intervals per sample
    solver_wall = 0.0
    t0 = time.perf_counter()
    for k in range(T):
        t1 = time.perf_counter()
        sol = nlps(x0=x, lam_x0=lam_x, lam_g0=lam_g, p=s, **bounds)
        solver_wall += time.perf_counter() - t1
        st = nlps.stats()
        iters[k], success[k] = st["iter_count"], st["success"]
        x = np.asarray(sol["x"]).ravel()
        lam_x, lam_g = np.asarray(sol["lam_x"]).ravel(), np.asarray(sol["lam_g"]).ravel()
        u = x[3 * (N + 1) : 3 * (N + 1) + 2]
        out_s[k], out_u[k] = s, u
        if k == n_steps:
            break
        s = _plant_rk4(s, u, w, ts)
        x, lam_x, lam_g = _shift(x, lam_x, lam_g, N, m)
        x[:3] = s  # the first node starts feasible
    wall = time.perf_counter() - t0
    return dict(
        s=out_s,
        u=out_u,
        wall_s=wall,
        per_step_us=wall / T * 1e6,
        sqp_iters=iters,
        success=success,
        build_s=build_s,
        solver_wall_s=solver_wall,
    )


def simulate_jax(n_steps, w=(0.0, 0.0)):
    """The same closed loop by ``jaxugv.simulate`` (PMP costate shooting): ``s [T,3], u [T,2]``."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository root
    import jax
    import jax.numpy as jnp

    import jaxugv

    f = lambda v: jnp.asarray(np.asarray(v, dtype=np.float64))
    params = jaxugv.ScenarioParams(
        s0=f([S0]),
        master_ref=f(REF),
        Q=f([Q]),
        R=f([R]),
        P=f([P]),
        w=f(w),
        inv_gamma=f(0.0),
        w_bound=f([np.inf, np.inf]),
        u_max=f(U_MAX),
        tp=f(TP),
        ts=f(TS),
        formation_radius=f(3.0),
    )
    problem = jaxugv.Problem(n_agents=1, n_steps=n_steps)
    traj = jax.jit(jaxugv.simulate, static_argnums=0)(problem, params)
    return dict(
        s=np.asarray(traj.s[:, 0]), u=np.asarray(traj.u[:, 0]), status=np.asarray(traj.status[:, 0])
    )


def main(n_steps=400, repeats=3):
    if ca is None:
        print(INSTALL_HINT)
        return 0
    nominal = (-0.050183952461055, 0.180285722563966)  # thesis_disturbance(42)
    for solver in ("sqpmethod", "ipopt"):
        runs = [simulate_casadi(n_steps, solver=solver) for _ in range(repeats)]
        best = min(runs, key=lambda o: o["wall_s"])
        it = best["sqp_iters"]
        all_us = ", ".join(f"{o['per_step_us']:.0f}" for o in runs)
        print(
            f"{solver:9s} ideal, {n_steps} steps (t_stop {n_steps * TS:g} s): "
            f"best of {repeats} {best['per_step_us']:.0f} us/UGV-step "
            f"(all: {all_us}), "
            f"build {best['build_s'] * 1e3:.0f} ms, iterations median {np.median(it):.0f} "
            f"max {it.max()} total {it.sum()}, all converged: {bool(best['success'].all())}"
        )
    for name, w in (("ideal", (0.0, 0.0)), ("nominal", nominal)):
        cas = simulate_casadi(n_steps, w=w)
        jx = simulate_jax(n_steps, w=w)
        d = np.abs(cas["s"] - jx["s"])
        du = np.abs(cas["u"] - jx["u"])
        print(
            f"\n{name}: |s_casadi - s_jax| max over samples per component {d.max(0)}, "
            f"|u| diff max {du.max(0)}"
        )
        for k in sorted({0, 10, 50, 100, 200, n_steps}):
            if k <= n_steps:
                print(
                    f"  k={k:4d} t={k * TS:5.2f}  casadi {cas['s'][k]}  jax {jx['s'][k]}  "
                    f"|diff| {d[k].max():.2e}"
                )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
