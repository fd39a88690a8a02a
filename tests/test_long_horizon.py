"""Long horizons in the closed loop (SPEC §11): multiple shooting against single shooting, M
against M, the Riccati offsets, the critical gamma of the game, gradients, bad input.

Expected values come from single shooting (same discretisation), from scipy's Riccati
integration (``riccati_S0``), from the linearised critical gamma (``jaxugv.ocp.robust``, a separate
numpy Riccati analysis) and from central differences, never from multiple shooting itself.
Compiled shapes: three closed loops (Tp = 0.1 with M = 1 / 4, Tp = 1 with M = 10 / 20 as one
batch each) and one gradient, shared by the tests through module-level caches.
"""

from __future__ import annotations

import functools
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import riccati_S0, theta_offset
from scenarios import scenario, stack

import jaxugv
from jaxugv import FAILURE_NAMES
from jaxugv.analysis import gradients as G
from jaxugv.models.dynamics import THESIS
from jaxugv.ocp.robust import model_critical_gammas
from jaxugv.options import ConfigError

STEADY_REF = (5.5, 0.0, np.pi / 6)  # reached from (5, 0, 0) without saturating (SPEC §11)
W = (0.08, -0.1)  # nominal constant disturbance
LONG_STEPS = 400  # 4 s: the Tp = 1 closed loop has settled (theta ~0.3 s, x-v ~2 s)
simulate_batch = jaxugv.simulate_batch


def _long(inv_gamma=0.0, w=W, ref=STEADY_REF, w_bound=(np.inf, np.inf)):
    p = scenario(1, w=w, inv_gamma=inv_gamma, master_ref=ref, w_bound=w_bound)
    return p._replace(tp=jnp.asarray(1.0))


GAMMAS = (12.0, 40.0)  # below / above the linearised critical gamma at Tp = 1 (checked below)
THESIS_START_REF = (10.0, 0.0, np.pi / 6)  # from (5, 0, 0): u1 saturates at once
LANES = [
    _long(),
    *(_long(inv_gamma=1 / g) for g in GAMMAS),
    _long(inv_gamma=1 / 40, ref=THESIS_START_REF),  # unbounded player: no saddle (SPEC §11)
    _long(inv_gamma=1 / 40, ref=THESIS_START_REF, w_bound=(0.2, 0.2)),  # the bounded remedy
]


@functools.cache
def long_loop(segments: int, method: str = "broyden") -> jaxugv.Trajectory:
    """Tp = 1 (200 RK4 steps of 5 ms). M = 10: every lane of ``LANES``; M = 20: the nominal.
    ``method``: the segment Jacobians carried across samples (the default), or exact Newton."""
    solver = {"horizon_steps": 200, "segments": segments, "method": method}
    problem = jaxugv.Problem(n_agents=1, n_steps=LONG_STEPS, solver=solver)
    return simulate_batch(problem, stack(LANES if segments == 10 else LANES[:1]))


@functools.cache
def short_loop(segments: int) -> jaxugv.Trajectory:
    """The thesis transient at Tp = 0.1 (20 steps): 30 samples from (5, 0, 0), nominal."""
    problem = jaxugv.Problem(
        n_agents=1, n_steps=30, solver={"horizon_steps": 20, "segments": segments}
    )
    return simulate_batch(problem, stack([scenario(1, w=W, master_ref=(10.0, 0.0, np.pi / 6))]))


def _rel(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


@pytest.mark.slow
def test_multiple_shooting_at_the_thesis_horizon_is_single_shooting():
    single, multi = short_loop(1), short_loop(4)
    assert np.all(np.asarray(single.status) == jaxugv.CONVERGED)
    assert np.all(np.asarray(multi.status) == jaxugv.CONVERGED)
    # the same discrete TPBVP at every sample, each solved to 1e-10 absolute on lam ~ 3e4
    # (single shooting by Broyden, multiple by Newton): 1e-9 relative is ~1e5 x the tolerance
    assert _rel(multi.lam, single.lam) < 1e-9
    assert _rel(multi.s, single.s) < 1e-9


@pytest.mark.slow
def test_ten_and_twenty_segments_give_the_same_closed_loop():
    a, b = long_loop(10), long_loop(20)
    nominal = slice(0, 1)
    assert np.all(np.asarray(a.status[nominal]) == jaxugv.CONVERGED)
    assert np.all(np.asarray(b.status[nominal]) == jaxugv.CONVERGED)
    # grouping the same 200 RK4 steps differently leaves the root unchanged: the closed loops
    # differ by the solver tolerance only (1e-10 on the residual, amplified by ~10 in lam)
    assert _rel(a.s[nominal], b.s[nominal]) < 1e-8
    assert _rel(a.lam[nominal], b.lam[nominal]) < 1e-8


@pytest.mark.slow
def test_carried_jacobians_give_exact_newtons_closed_loop():
    """The simplified Newton on carried segment Jacobians and exact Newton solve every sample
    to the same tolerance, so the closed loops agree as closely as two segment counts do (the
    test above); the simplified one takes more, cheaper steps."""
    carried, newton = long_loop(20), long_loop(20, "newton")
    assert np.all(np.asarray(carried.status) == jaxugv.CONVERGED)
    assert np.all(np.asarray(newton.status) == jaxugv.CONVERGED)
    assert _rel(carried.s, newton.s) < 1e-8
    assert _rel(carried.lam, newton.lam) < 1e-8
    assert int(carried.iterations.sum()) > int(newton.iterations.sum())


@pytest.mark.slow
def test_steady_offsets_at_one_second_are_the_riccati_ones():
    traj = long_loop(10)
    m = jaxugv.summarise(jax.tree.map(lambda a: a[0], traj), LANES[0], model=THESIS)
    # SPEC §8/§11: at rest u2 = -w2, lam3 = 2 R22 w2 = 2 S(0) e3 on the linear theta channel,
    # err_theta = -R22 w2 / S(0), S from -Sdot = Q33 - S^2 / R22, S(Tp) = P33 over Tp = 1
    S0 = float(riccati_S0([[0.0]], [[1.0]], [200.0], [15.0], [50.0], 1.0)[0, 0])
    assert abs(S0 - np.sqrt(200.0 * 15.0)) < 0.1  # near the infinite-horizon value 54.77
    expected = theta_offset(W[1], Tp=1.0)
    # 5e-4 as at Tp = 0.1 (tests/test_rollout.py): the x-v channel couples in at second order
    # through lam2 u1 sin(theta), u1 = -w1 / cos(theta); the Tp = 0.1 value (52.4) is 4 % off
    assert abs(float(m["err_theta"][0]) - expected) < 5e-4, (float(m["err_theta"][0]), expected)
    assert abs(float(m["err_v"][0])) < 1e-6  # xdot = v at rest


@pytest.mark.slow
def test_gamma_below_the_long_horizon_critical_value_is_flagged():
    model = jaxugv.THESIS
    crit = model_critical_gammas(model, model.Q, model.R, model.P, 1.0, heading_ref=np.pi / 6)
    critical = max(crit.values())  # x-v channel, ~19.6 at this heading (SPEC §11)
    assert GAMMAS[0] < critical < GAMMAS[1]
    traj = long_loop(10)
    status = np.asarray(traj.status)
    assert np.any(status[1] == jaxugv.DIVERGED)  # gamma = 12: no saddle point over 1 s
    assert np.all(status[2] == jaxugv.CONVERGED)  # gamma = 40 converges at every sample
    m = jax.vmap(lambda t, p: jaxugv.summarise(t, p, model=THESIS))(traj, stack(LANES))
    assert FAILURE_NAMES[int(m["failure"][1, 0])] != "none"
    assert FAILURE_NAMES[int(m["failure"][2, 0])] == "none"
    # at Tp = 0.1 the same gamma = 12 is far above critical (~5): the horizon made it fail
    assert max(model_critical_gammas(model, model.Q, model.R, model.P, 0.1, np.pi / 6).values()) < 6


@pytest.mark.slow
def test_saturated_unbounded_game_is_named_and_the_bounded_game_rescues_it():
    """SPEC §11: while u1 sits at its bound the disturbance player's Riccati equation escapes
    within ~0.3 s, so from the thesis' start the unbounded game has no solution over 1 s at
    gamma = 40 (above the linearised critical value, test above); a box on w* removes it."""
    traj = long_loop(10)
    m = jax.vmap(lambda t, p: jaxugv.summarise(t, p, model=THESIS))(traj, stack(LANES))
    assert np.any(np.asarray(traj.status[3]) == jaxugv.DIVERGED)
    assert FAILURE_NAMES[int(m["failure"][3, 0])] == "saturated_game"
    assert float(m["failed_at"][3, 0]) < 0.3
    assert np.all(np.asarray(traj.status[4]) == jaxugv.CONVERGED)
    assert FAILURE_NAMES[int(m["failure"][4, 0])] == "none"
    assert np.all(np.abs(np.asarray(traj.w_star[4])) <= 0.2 + 1e-12)  # the box holds


@pytest.mark.slow
def test_gradient_through_multiple_shooting_matches_central_differences():
    """Tp = 0.5 (single shooting diverges from here on, SPEC §11; 10 ms RK4 steps) with M = 5
    segments: the implicit derivative of the whole multiple-shooting root (lam0 and the nodes)."""
    problem = jaxugv.Problem(
        n_agents=1, n_steps=8, solver={"horizon_steps": 50, "segments": 5, "continuation": 1}
    )
    params = stack([_long()._replace(tp=jnp.asarray(0.5)), _long(w=(-0.05, 0.1))])
    params = params._replace(tp=jnp.full((2,), 0.5))
    start = G.weights_of(jax.tree.map(lambda a: a[0], params))
    check = G.finite_difference_check(problem, start, params, G.Objective(), eps=1e-5)
    assert check["rel_err"] < 1e-4, check["pairs"]


@pytest.mark.parametrize(
    ("segments", "message"),
    [
        (3, "= 3: must divide horizon_steps = 20"),
        (0, "= 0: must be >= 1"),
        (2.5, "= 2.5: must be an integer"),
    ],
)
def test_bad_segments_are_rejected_before_compiling(segments, message, request):
    jax.clear_caches()  # no executable cached by an earlier test: every compile is seen
    request.getfixturevalue("no_compile")  # from here on a compile raises AssertionError
    with pytest.raises(ConfigError, match=re.escape(f"config key 'solver.segments' {message}")):
        jaxugv.Problem(n_agents=1, n_steps=2, solver={"horizon_steps": 20, "segments": segments})
