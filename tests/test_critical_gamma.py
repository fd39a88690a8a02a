"""The linearised critical gamma of the robust game (SPEC §3, §11) against independent references.

Expected values come from ``helpers``: the game Riccati equation integrated by scipy (DOP853 at
rtol 1e-10) with an escape detector, the critical gamma certified to a relative ``TOL`` by that
detector (escape at ``g (1 - TOL)``, none at ``g (1 + TOL)``); the theta channel's closed form
(escape time ``(pi/2 - atan(P sqrt(kappa/Q))) / sqrt(Q kappa)``); the x-v channel's heading map
``1/gamma = cos^2(theta_ref) / R11 + kappa(Tp)`` and its limit ``R11 / cos^2(theta_ref)``.
jaxugv's bisection on its RK4 Hamiltonian flow (400 steps) agrees with them to ~3e-13, far
inside ``TOL``. SPEC's printed tables are checked against the reference, never against jaxugv.
"""

import numpy as np
import pytest
from helpers import (
    THESIS_P,
    THESIS_Q,
    THESIS_R,
    THETA_CHANNEL,
    critical_gamma_reference,
    theta_critical_gamma_closed_form,
    xv_channel,
    xv_critical_gammas,
)

import jaxugv
from jaxugv.ocp import robust
from jaxugv.ocp.robust import critical_gamma, model_critical_gammas

TOL = 1e-10  # relative: the reference's certified bracket (its error: < 4e-12, measured)

OTHER = ((400.0, 30.0, 80.0), (2.0, 7.0), (5.0, 1.0, 3.0))  # R11 != R22, P and Q unlike
CASES = [  # (weights, Tp, heading, entry point)
    pytest.param((THESIS_Q, THESIS_R, THESIS_P), 0.1, 0.0, "channel", id="thesis-Tp0.1-heading0"),
    pytest.param(OTHER, 1.0, 0.85, "model", id="other-weights-Tp1-heading0.85"),
]


@pytest.mark.parametrize("weights, tp, heading, api", CASES)
def test_critical_gamma_is_where_the_game_riccati_escapes(weights, tp, heading, api):
    (Q, R, P), c2 = weights, np.cos(heading) ** 2
    if api == "channel":  # the per-channel entry point (channel weights only)
        got = {
            "theta": critical_gamma("theta", [Q[2]], [R[1]], [P[2]], tp),
            "xv": critical_gamma("xv", list(Q[:2]), [R[0]], list(P[:2]), tp, heading),
        }
    else:  # the model entry point (full weights; what the studies and diagnoses call)
        got = model_critical_gammas(jaxugv.THESIS, Q, R, P, tp, heading)
    assert set(got) == {"theta", "xv"}

    # theta channel: the closed form, which the escape-detector reference reproduces
    closed = theta_critical_gamma_closed_form(Q[2], R[1], P[2], tp)
    ode = critical_gamma_reference(*THETA_CHANNEL, [Q[2]], [R[1]], [P[2]], tp, hi=R[1], tol=TOL)
    assert ode == pytest.approx(closed, rel=TOL)
    assert got["theta"] == pytest.approx(closed, rel=TOL)
    assert got["theta"] < R[1]  # the infinite-horizon limit R22 bounds it

    # x-v channel: the reference at this heading
    xv = [list(Q[:2]), [R[0]], list(P[:2])]
    ref = critical_gamma_reference(*xv_channel(heading), *xv, tp, hi=R[0] / c2, tol=TOL)
    assert got["xv"] == pytest.approx(ref, rel=TOL)
    assert got["xv"] < R[0] / c2  # the limit R11 / cos^2(theta_ref) bounds it


def test_long_horizon_xv_critical_gamma_lies_just_below_its_limit():
    # from Tp ~2.4 the library's flow overflows at the bracket's lower end (gamma = 1e-3): a nan
    # det X must read as an escape, not as "no escape" (which returned 1e-3)
    Q, R, P = THESIS_Q, THESIS_R, THESIS_P
    limit = R[0] / np.cos(np.pi / 6) ** 2
    xv = [list(Q[:2]), [R[0]], list(P[:2])]
    got = critical_gamma("xv", *xv, 3.0, np.pi / 6)
    ref = critical_gamma_reference(*xv_channel(np.pi / 6), *xv, 3.0, hi=limit, tol=TOL)
    assert limit * (1 - 1e-3) < got < limit
    assert got == pytest.approx(ref, rel=1e-8)


def test_the_reference_reproduces_spec_tables():
    # SPEC's numbers are rounded (half a unit of the last printed digit); they check that the
    # reference solves the problem SPEC states (signs, gamma vs gamma^2, channel gains)
    Q, R, P = THESIS_Q, THESIS_R, THESIS_P

    def xv(tp, headings):
        return xv_critical_gammas(Q[0], Q[1], R[0], P[0], P[1], tp, headings, tol=TOL)

    def theta(tp):
        return theta_critical_gamma_closed_form(Q[2], R[1], P[2], tp)

    # SPEC §11's table, its headings as printed; SPEC §3's x-v values at 0 and 0.85 rad
    headings = [0.524, 0.748, 0.715, 0.333, 0.299]
    table = {
        0.1: (4.12, [5.09, 5.48, 5.42, 4.85, 4.82]),
        0.5: (11.13, [17.14, 22.63, 21.57, 14.73, 14.44]),
        1.0: (13.39, [19.63, 27.19, 25.66, 16.53, 16.17]),
        2.0: (14.47, [19.98, 27.86, 26.26, 16.77, 16.41]),
    }
    for tp, (theta_spec, xv_spec) in table.items():
        got = xv(tp, [*headings, 0.0, 0.85])
        assert theta(tp) == pytest.approx(theta_spec, abs=5e-3), tp  # SPEC §3: 4.12 at 0.1
        np.testing.assert_allclose(got[:5], xv_spec, atol=5e-3, err_msg=f"Tp={tp}")
        if tp == 0.1:  # SPEC §3: about 4.69 at theta_ref = 0 and 5.7 at 0.85 rad
            assert got[5] == pytest.approx(4.69, abs=5e-3) and got[6] == pytest.approx(
                5.7, abs=0.05
            )
    # inf row: R22 and R11 / cos^2(theta_ref) (SPEC §11), approached from below as Tp grows
    limit = R[0] / np.cos(headings) ** 2
    np.testing.assert_allclose(limit, [20.01, 27.91, 26.31, 16.79, 16.43], atol=5e-3)
    rows = np.array([table[tp][1] for tp in sorted(table)] + [limit])
    assert np.all(np.diff(rows, axis=0) > 0)
    assert np.all(np.diff([theta(tp) for tp in sorted(table)] + [R[1]]) > 0)
    # the heading map xv_critical_gammas rests on, against the reference at that heading
    direct = critical_gamma_reference(
        *xv_channel(0.748), [Q[0], Q[1]], [R[0]], [P[0], P[1]], 1.0, hi=limit[1], tol=TOL
    )
    assert xv(1.0, [0.748])[0] == pytest.approx(direct, rel=3 * TOL)


def _one_at_a_time(A, B, D, Q, R, P, horizon, lo=1e-3, hi=1e4, iterations=50, steps=400):
    """The plain bisection: one gamma per flow, 2-D numpy, stopping at the first escape."""
    A, B, D = (np.atleast_2d(np.asarray(m, float)) for m in (A, B, D))
    Q, R, P = (np.diag(np.atleast_1d(np.asarray(m, float))) for m in (Q, R, P))
    n, h = A.shape[0], horizon / steps

    def escapes(gamma):
        M = np.block([[-A, B @ np.linalg.inv(R) @ B.T - D @ D.T / gamma], [Q, A.T]])
        Z = np.vstack([np.eye(n), P])
        with np.errstate(over="ignore", invalid="ignore"):
            for _ in range(steps):
                k1 = M @ Z
                k2 = M @ (Z + 0.5 * h * k1)
                k3 = M @ (Z + 0.5 * h * k2)
                k4 = M @ (Z + h * k3)
                Z = Z + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
                if not np.linalg.det(Z[:n]) > 0.0:
                    return True
        return False

    if not escapes(lo):
        return lo
    if escapes(hi):
        return float("inf")
    for _ in range(iterations):
        mid = np.sqrt(lo * hi)
        lo, hi = (mid, hi) if escapes(mid) else (lo, mid)
    return float(hi)


@pytest.mark.parametrize("tp, heading, scale", [(0.1, 0.3, 1.0), (3.0, np.pi / 6, 0.3)])
def test_the_batched_bisection_is_the_plain_one_bit_for_bit(tp, heading, scale):
    # the batched look-ahead visits the plain bisection's midpoints with each gamma's own
    # arithmetic, so every channel's result is the same float (Tp = 3: the flow overflows);
    # iterations = 7 is not a multiple of the look-ahead (a shorter last round)
    Q, R, P = THESIS_Q, np.asarray(THESIS_R) * scale, THESIS_P
    for A, B, D, Qc, Rc, Pc in jaxugv.THESIS.channels(Q, R, P, heading).values():
        for iterations in (50, 7):
            want = _one_at_a_time(A, B, D, Qc, Rc, Pc, tp, iterations=iterations)
            got = robust.critical_gamma_of(A, B, D, Qc, Rc, Pc, tp, iterations=iterations)
            assert got == want
            if iterations == 7:
                continue
            gammas = [want * (1 - 1e-9), want, want * (1 + 1e-9), 1e-3, 1e4]
            batch = robust.riccati_escapes(A, B, D, Qc, Rc, Pc, gammas, tp)
            solo = [robust.riccati_escapes(A, B, D, Qc, Rc, Pc, g, tp) for g in gammas]
            assert batch.tolist() == solo and solo[:3] == [True, False, False]
