"""Plain-numpy reference: Pontryagin costate-shooting NMPC closed loop for a UGV.

Written independently from the equations (not from the JAX code); used as a speed
baseline and as a cross-check in tests.

Model, state s = (x, v, theta), control u = (u1, u2), disturbance w = (w1, w2):
    xdot = v,   vdot = u1 cos(theta) + w1,   thetadot = u2 + w2
Horizon cost on [t_k, t_k + Tp], r = (xr, vr, thr) constant:
    J = int (s-r)'Q(s-r) + u'Ru dt + (s(T)-r)'P(s(T)-r),  Q, R, P diagonal.
PMP with H = L + lam'f:
    u1* = clip(-lam2 cos(theta) / (2 R1), -umax, umax),  u2* = clip(-lam3 / (2 R2), -umax, umax)
    w*  = inv_gamma * (lam2, lam3) / 2      (worst case, prediction model only; no clip)
    lam1dot = -2 Q1 (x - xr)
    lam2dot = -2 Q2 (v - vr) - lam1
    lam3dot = -2 Q3 (theta - thr) + lam2 u1* sin(theta)
    boundary lam(T) = 2 P (s(T) - r).
Shooting: unknown lam(t_k). z = (s, lam) is integrated forward from (s_k, lam_k) with
`horizon_steps` classic RK4 steps; F(lam_k) = lam(T) - 2 P (s(T) - r).
Newton: lam <- lam - J^{-1} F, where J = dF/dlam_k comes from the variational equations
dZ/dt = A(z) Z, Z(0) = [0; I] (A = dg/dz derived by hand, du*/dz = 0 where clipped),
integrated with the same RK4 stages, so J is the exact Jacobian of the discrete map.
Closed loop: at each sample solve (warm start from the previous lam), apply u_k = u*(s_k, lam_k)
to the plant for one RK4 step of size Ts (zero-order hold) with the true constant w_plant.
"""

import time

import numpy as np


def _controls(th, l2, l3, R, umax):
    """Clipped optimal controls u1*, u2* and masks that are True where they are not saturated."""
    u1r = -l2 * np.cos(th) / (2.0 * R[:, 0])
    u2r = -l3 / (2.0 * R[:, 1])
    return (
        np.clip(u1r, -umax, umax),
        np.clip(u2r, -umax, umax),
        np.abs(u1r) < umax,
        np.abs(u2r) < umax,
    )


def _aug_rhs(z, Z, ref, Q, R, ig, umax):
    """Augmented field g(z) [B,6] and variational field A(z) Z [B,6,3]."""
    x, v, th, l1, l2, l3 = z.T
    u1, u2, a1, a2 = _controls(th, l2, l3, R, umax)
    c, s = np.cos(th), np.sin(th)
    g = np.stack(
        [
            v,
            u1 * c + 0.5 * ig * l2,
            u2 + 0.5 * ig * l3,
            -2.0 * Q[:, 0] * (x - ref[:, 0]),
            -2.0 * Q[:, 1] * (v - ref[:, 1]) - l1,
            -2.0 * Q[:, 2] * (th - ref[:, 2]) + l2 * u1 * s,
        ],
        axis=1,
    )
    # Partial derivatives of u* (zero where saturated).
    du1_dth = np.where(a1, l2 * s / (2.0 * R[:, 0]), 0.0)
    du1_dl2 = np.where(a1, -c / (2.0 * R[:, 0]), 0.0)
    du2_dl3 = np.where(a2, -1.0 / (2.0 * R[:, 1]), 0.0)
    # Nonzero entries of A = dg/dz.
    a_v_th = du1_dth * c - u1 * s
    a_v_l2 = du1_dl2 * c + 0.5 * ig
    a_th_l3 = du2_dl3 + 0.5 * ig
    a_l3_th = -2.0 * Q[:, 2] + l2 * (du1_dth * s + u1 * c)
    a_l3_l2 = u1 * s + l2 * du1_dl2 * s
    Zx, Zv, Zth, Zl1, Zl2, Zl3 = (Z[:, i, :] for i in range(6))
    col = lambda a: a[:, None]
    dZ = np.stack(
        [
            Zv,
            col(a_v_th) * Zth + col(a_v_l2) * Zl2,
            col(a_th_l3) * Zl3,
            col(-2.0 * Q[:, 0]) * Zx,
            col(-2.0 * Q[:, 1]) * Zv - Zl1,
            col(a_l3_th) * Zth + col(a_l3_l2) * Zl2,
        ],
        axis=1,
    )
    return g, dZ


def _shoot(s0, lam0, ref, Q, R, P, ig, umax, Tp, N):
    """Residual F [B,3] and Jacobian dF/dlam0 [B,3,3] via RK4 of state+variational eqs."""
    B = s0.shape[0]
    h = Tp / N
    z = np.concatenate([s0, lam0], axis=1)
    Z = np.zeros((B, 6, 3))
    Z[:, 3:, :] = np.eye(3)
    for _ in range(N):
        k1, K1 = _aug_rhs(z, Z, ref, Q, R, ig, umax)
        k2, K2 = _aug_rhs(z + 0.5 * h * k1, Z + 0.5 * h * K1, ref, Q, R, ig, umax)
        k3, K3 = _aug_rhs(z + 0.5 * h * k2, Z + 0.5 * h * K2, ref, Q, R, ig, umax)
        k4, K4 = _aug_rhs(z + h * k3, Z + h * K3, ref, Q, R, ig, umax)
        z = z + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        Z = Z + (h / 6.0) * (K1 + 2.0 * K2 + 2.0 * K3 + K4)
    F = z[:, 3:] - 2.0 * P * (z[:, :3] - ref)
    J = Z[:, 3:, :] - 2.0 * P[:, :, None] * Z[:, :3, :]
    return F, J


def _solve3(J, F):
    """Batched 3x3 solve J x = F; a lane with a singular J gets NaN instead of raising."""
    try:
        return np.linalg.solve(J, F[:, :, None])[:, :, 0]
    except np.linalg.LinAlgError:  # rare: only when some lane has diverged
        x = np.full_like(F, np.nan)
        for i in range(F.shape[0]):
            try:
                x[i] = np.linalg.solve(J[i], F[i])
            except np.linalg.LinAlgError:
                pass
        return x


def _newton(s, lam, ref, Q, R, P, ig, umax, Tp, N, max_iter, tol):
    """Batched masked Newton on F(lam) = 0. Returns lam, #steps [B], max|F| [B].

    Converged lanes keep lam fixed (hence stay converged); a lane whose residual is
    non-finite (diverged) also stops, and reports that residual."""
    it = np.zeros(s.shape[0], dtype=int)
    for n in range(max_iter + 1):
        F, J = _shoot(s, lam, ref, Q, R, P, ig, umax, Tp, N)
        res = np.abs(F).max(axis=1)
        active = (res >= tol) & np.isfinite(res) & np.isfinite(J).all(axis=(1, 2))
        if n == max_iter or not active.any():
            break
        lam = lam.copy()
        lam[active] -= _solve3(J[active], F[active])
        it += active
    return lam, it, res


def _plant_f(s, u, w):
    """True plant dynamics f(s, u, w) [B,3]."""
    return np.stack([s[:, 1], u[:, 0] * np.cos(s[:, 2]) + w[:, 0], u[:, 1] + w[:, 1]], axis=1)


def simulate_numpy(
    s0,
    ref,
    Q,
    R,
    P,
    w_plant,
    inv_gamma,
    *,
    u_max=20.0,
    Tp=0.1,
    Ts=0.01,
    t_stop=40.0,
    horizon_steps=20,
    max_iter=20,
    tol=1e-10,
):
    """Receding-horizon closed loop for a batch of B UGVs; returns logs of n_steps+1 samples.

    Keys: 's' [n+1,B,3], 'u' [n+1,B,2], 'lam' [n+1,B,3], 'iterations' [n+1,B] (Newton steps),
    'residual' [n+1,B] (max|F| at the returned lam). The last sample is solved, not applied.
    """
    f64 = lambda a: np.asarray(a, dtype=float)
    s, ref, Q, R, P, w = map(f64, (s0, ref, Q, R, P, w_plant))
    ig = f64(inv_gamma).reshape(-1)
    B = s.shape[0]
    n = int(round(t_stop / Ts))
    out = {
        "s": np.zeros((n + 1, B, 3)),
        "u": np.zeros((n + 1, B, 2)),
        "lam": np.zeros((n + 1, B, 3)),
        "iterations": np.zeros((n + 1, B), dtype=int),
        "residual": np.zeros((n + 1, B)),
    }
    lam = np.zeros((B, 3))
    for k in range(n + 1):
        lam, it, res = _newton(s, lam, ref, Q, R, P, ig, u_max, Tp, horizon_steps, max_iter, tol)
        u1, u2, _, _ = _controls(s[:, 2], lam[:, 1], lam[:, 2], R, u_max)
        u = np.stack([u1, u2], axis=1)
        out["s"][k], out["u"][k], out["lam"][k] = s, u, lam
        out["iterations"][k], out["residual"][k] = it, res
        if k == n:
            break
        k1 = _plant_f(s, u, w)
        k2 = _plant_f(s + 0.5 * Ts * k1, u, w)
        k3 = _plant_f(s + 0.5 * Ts * k2, u, w)
        k4 = _plant_f(s + Ts * k3, u, w)
        s = s + (Ts / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return out


if __name__ == "__main__":
    args = dict(
        s0=[[5.0, 0.0, 0.0]],
        ref=[[20.0, 0.0, np.pi / 6]],
        Q=[[10000.0, 500.0, 200.0]],
        R=[[15.0, 15.0]],
        P=[[30.0, 50.0, 50.0]],
    )
    for name, w in [("ideal", [0.0, 0.0]), ("nominal", [-0.050183952461055, 0.180285722563966])]:
        t0 = time.perf_counter()
        out = simulate_numpy(**args, w_plant=[w], inv_gamma=[0.0], t_stop=40.0)
        wall = time.perf_counter() - t0
        err = np.asarray(args["ref"])[0] - out["s"][-1, 0]
        print(
            f"{name}: final error ref - s = {err}, wall {wall:.2f} s, "
            f"max residual {out['residual'].max():.2e}, "
            f"median iterations {np.median(out['iterations']):.0f}"
        )
