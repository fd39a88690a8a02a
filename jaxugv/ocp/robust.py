"""The disturbance player of the robust min-max NMPC (thesis 2.2.5-2.2.6, SPEC §3).

The game is ``min_u max_w J - gamma ∫ |w|^2 dt`` on the prediction model. By theorem 6 one costate
serves both players, and because ``f`` is affine in ``w`` the maximiser of the joint Hamiltonian is

    w* = D(s)' lam / (2 gamma),      D = df/dw   (for the UGV: w* = (lam2, lam3) / (2 gamma)),

projected on the box ``|w_i| <= w_bound_i`` when a bound is configured (``inf`` = no bound, as in
2.2.6). We carry ``inv_gamma = 1/gamma`` so that plain NMPC is the same code path with
``inv_gamma = 0`` (then ``w* = 0``), and ideal / nominal / robust scenarios share one batch.

The ``-gamma |w|^2`` term does not depend on ``s`` or ``u``: it changes neither the costate equation
nor ``u*``, so :func:`jaxugv.ocp.pmp.hamiltonian` leaves it out.
"""

from __future__ import annotations

import functools

import jax.numpy as jnp
import numpy as np

from jaxugv._types import Array


def worst_case_disturbance(d_lam: Array, inv_gamma: Array, w_bound: Array) -> Array:
    """Saddle-point disturbance ``w* = clip(inv_gamma * D' lam / 2, -w_bound, w_bound)`` [nw].

    ``d_lam = D(s)' lam = d(lam' f)/dw`` (computed by :func:`jaxugv.ocp.pmp.saddle_point`).
    """
    return jnp.clip(0.5 * inv_gamma * d_lam, -w_bound, w_bound)


# --- Critical gamma of the linearised game (host-side analysis, numpy) -------------------------
#
# Linearised about the reference, each channel is a linear-quadratic game
#     edot = A e + B u + D w,   J = ∫ e'Qe + u'Ru - gamma |w|^2 dt + e(T)'P e(T),
# whose value e'S(t)e solves  -Sdot = Q + A'S + SA - S (B R^-1 B' - D D' / gamma) S,  S(T) = P.
# A saddle point exists over the horizon iff S stays finite on [0, Tp]; below a critical gamma
# it escapes (a conjugate point). theta channel: A = 0, B = D = 1; x-v channel:
# A = [[0, 1], [0, 0]], B = [0, cos(theta_ref)]', D = [0, 1]'.


def _hamiltonian_flow(A, B, D, Q, R, P, gammas, horizon: float, steps: int):
    """Yield ``Z = [X; Y]`` [G, 2n, n] along ``d/dtau [X; Y] = [[-A, G], [Q, A']] [X; Y]``
    (RK4, ``steps`` steps), ``S = Y X^-1``, for every ``gamma`` of ``gammas [G]`` at once.

    This is the game Riccati equation ``dS/dtau = Q + A'S + SA - S G S`` (``tau = T - t``,
    ``S(tau=0) = P``, ``G = B R^-1 B' - D D' / gamma``) written as a linear flow, which stays
    finite where ``S`` escapes: ``S`` blows up exactly where ``det X`` vanishes. Far below the
    critical gamma (long horizons) the flow itself can overflow: a non-finite ``det X`` is an
    escape too. The gammas share each numpy call; every gamma's arithmetic is that of a flow of
    its own (a stacked matmul is one BLAS call per matrix), so a batch gives the solo bits.
    """
    A, B, D = (np.atleast_2d(np.asarray(m, dtype=np.float64)) for m in (A, B, D))
    Q, R, P = (np.diag(np.atleast_1d(np.asarray(m, dtype=np.float64))) for m in (Q, R, P))
    gammas = np.asarray(gammas, dtype=np.float64).reshape(-1, 1, 1)
    n = A.shape[0]
    M = np.empty((gammas.shape[0], 2 * n, 2 * n))
    M[:, :n, :n], M[:, n:, :n], M[:, n:, n:] = -A, Q, A.T
    M[:, :n, n:] = B @ np.linalg.inv(R) @ B.T - D @ D.T / gammas
    Z = np.repeat(np.vstack([np.eye(n), P])[None], gammas.shape[0], axis=0)
    h = horizon / steps
    for _ in range(steps):
        k1 = M @ Z
        k2 = M @ (Z + 0.5 * h * k1)
        k3 = M @ (Z + 0.5 * h * k2)
        k4 = M @ (Z + h * k3)
        Z = Z + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
        yield Z


def riccati_escapes(A, B, D, Q, R, P, gammas, horizon: float, steps: int = 400):
    """Whether the game Riccati equation escapes to infinity within ``horizon`` (``det X`` not
    positive at some step): a bool, or bool [G] for each gamma of ``gammas [G]``."""
    scalar = np.ndim(gammas) == 0
    gammas = np.atleast_1d(np.asarray(gammas, dtype=np.float64))
    n, chunk = np.atleast_2d(A).shape[0], 50  # det X checked every `chunk` steps, in one call
    escaped, block = np.zeros(gammas.shape, bool), []
    with np.errstate(over="ignore", invalid="ignore"):  # an overflowing flow: nan, an escape
        for step, Z in enumerate(_hamiltonian_flow(A, B, D, Q, R, P, gammas, horizon, steps)):
            block.append(Z[:, :n])
            if len(block) == chunk or step == steps - 1:
                escaped |= np.any(~(np.linalg.det(np.stack(block)) > 0.0), axis=0)
                if escaped.all():
                    break
                block = []
    return bool(escaped[0]) if scalar else escaped


def riccati_value(A, B, D, Q, R, P, gamma: float, horizon: float, steps: int = 2000) -> np.ndarray:
    """``S(0)`` of the game Riccati equation over ``horizon`` (``inf`` entries if it escapes).

    ``gamma = inf`` gives plain LQ. The value of the channel game is ``e' S(0) e`` and its
    costate ``lam(0) = 2 S(0) e``: the steady-state offsets of SPEC §8 follow from it.
    """
    n = np.atleast_2d(A).shape[0]
    for Z in _hamiltonian_flow(A, B, D, Q, R, P, [gamma], horizon, steps):
        if not np.linalg.det(Z[0, :n]) > 0.0:  # escaped (nan: the flow overflowed past it)
            return np.full((n, n), np.inf)
    return Z[0, n:] @ np.linalg.inv(Z[0, :n])


def channel_matrices(channel: str, theta_ref: float = 0.0):
    """``(A, B, D)`` of the linearised ``"theta"`` or ``"xv"`` channel of the thesis UGV."""
    from jaxugv.models.dynamics import thesis_channels

    channels = thesis_channels((0.0,) * 3, (0.0,) * 2, (0.0,) * 3, theta_ref)
    if channel not in channels:
        raise ValueError(f"channel = {channel!r}: expected one of {', '.join(channels)}")
    return channels[channel][:3]


def critical_gamma_of(
    A, B, D, Q, R, P, horizon: float, *, lo: float = 1e-3, hi: float = 1e4, iterations: int = 50
) -> float:
    """Smallest gamma whose linear channel game ``(A, B, D)`` with diagonal weights ``Q, R, P``
    has a saddle point over ``horizon``: bisection in log gamma on :func:`riccati_escapes`
    (escaping is monotone in gamma). ``inf`` if even ``hi`` escapes.

    The bisection looks :data:`LOOKAHEAD` halvings ahead: it flows the tree of every midpoint
    those halvings could visit in one batch, then walks it. The midpoints, their order and so
    the result are the one-at-a-time bisection's, bit for bit, with 11 batched flows instead of
    52 single ones; a repeated call returns its first answer (the studies ask per agent, and
    the theta channel's gamma is the same for every heading)."""
    frozen = tuple((np.shape(m), tuple(np.ravel(m).tolist())) for m in (A, B, D, Q, R, P))
    return _critical_gamma_of(frozen, float(horizon), float(lo), float(hi), int(iterations))


#: Halvings of :func:`critical_gamma_of`'s bisection flown in one batch (2^5 - 1 = 31 flows):
#: the fastest of 4 to 7 (numpy calls on small stacks cost their overhead, a wider stack adds
#: a BLAS call per matrix).
LOOKAHEAD = 5


@functools.lru_cache(maxsize=256)
def _critical_gamma_of(frozen, horizon: float, lo: float, hi: float, iterations: int) -> float:
    """:func:`critical_gamma_of` on hashable inputs ``((shape, values), ...)``."""
    A, B, D, Q, R, P = (np.reshape(np.asarray(v, np.float64), s) for s, v in frozen)
    escapes = lambda gammas: riccati_escapes(A, B, D, Q, R, P, gammas, horizon)
    low_escapes, high_escapes = escapes([lo, hi])
    if not low_escapes:
        return lo
    if high_escapes:
        return float("inf")
    while iterations:
        depth = min(LOOKAHEAD, iterations)
        brackets, mids = [(lo, hi)], []  # the tree of brackets, heap order: children 2i+1, 2i+2
        for i in range(2**depth - 1):
            low, high = brackets[i]
            mids.append(np.sqrt(low * high))
            brackets += [(mids[i], high), (low, mids[i])]  # escapes at mid: raise lo, else hi
        escaped, i = escapes(mids), 0
        for _ in range(depth):
            lo, hi, i = (mids[i], hi, 2 * i + 1) if escaped[i] else (lo, mids[i], 2 * i + 2)
        iterations -= depth
    return float(hi)


def critical_gamma(
    channel: str,
    Q,
    R,
    P,
    horizon: float,
    theta_ref: float = 0.0,
    **bisection,
) -> float:
    """Critical gamma of the thesis UGV's linearised ``channel`` (``"theta"`` or ``"xv"``).

    ``Q, P`` are the channel's diagonal state weights (theta: ``[Q33]``; x-v: ``[Q11, Q22]``) and
    ``R`` the channel's control weight. Defaults give about 4.12 for theta, 4.69 for x-v at
    ``theta_ref = 0`` (SPEC §3). Any model: :func:`model_critical_gammas`.
    """
    A, B, D = channel_matrices(channel, theta_ref)
    return critical_gamma_of(A, B, D, Q, R, P, horizon, **bisection)


def model_critical_gammas(model, Q, R, P, horizon: float, heading_ref: float = 0.0) -> dict:
    """``{channel: critical gamma}`` of every linearised channel of ``model`` (a
    :class:`jaxugv.models.model.Model` with ``channels``), full diagonal weights ``Q [nx], R [nu],
    P [nx]``, about a reference at rest with heading ``heading_ref``."""
    if model.channels is None:
        raise ValueError(f"model {model.name!r} defines no linearised channels")
    return {
        name: critical_gamma_of(A, B, D, Qc, Rc, Pc, horizon)
        for name, (A, B, D, Qc, Rc, Pc) in model.channels(Q, R, P, heading_ref).items()
    }


def closed_loop_bracket(gammas, diverged) -> tuple[float, float]:
    """The closed-loop critical-gamma bracket of a batch of robust runs: ``(largest diverged
    gamma not above the smallest surviving one, smallest surviving gamma)``, ``nan`` where a
    side is missing. ``gammas [B]``, ``diverged [B]`` bool (any agent of the run diverged)."""
    gammas, diverged = np.asarray(gammas, float), np.asarray(diverged, bool)
    survived = gammas[~diverged]
    hi = float(np.min(survived)) if survived.size else float("nan")
    below = gammas[diverged & ~(gammas > hi)]
    return (float(np.max(below)) if below.size else float("nan")), hi


def refinement_gammas(lo: float, hi: float, n: int) -> np.ndarray:
    """``n`` gammas evenly inside the bracket ``(lo, hi)`` (none if a side is not finite): the
    next step of the closed-loop bisection."""
    if not (np.isfinite(lo) and np.isfinite(hi)):
        return np.zeros(0)
    return np.linspace(lo, hi, n + 2)[1:-1]
