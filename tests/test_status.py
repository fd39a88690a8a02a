"""A status that means what it says (issue 21): the finalize rule on hand-made folds, the
reproductions as small closed loops, and the causes experiments/run.py logs for them."""

import logging

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scenarios import ROBUST_REF, scenario
from tests_support import base_config

import jaxugv
from jaxugv._types import FAILURE_CODES
from jaxugv.models.dynamics import THESIS
from jaxugv.ocp.robust import model_critical_gammas
from jaxugv.results import store
from jaxugv.sim import metrics
from jaxugv.sim.metrics import MetricOptions
from jaxugv.sim.online import simulate_metrics, simulate_recorded
from jaxugv.studies.build import study_batch
from jaxugv.studies.config import validate
from jaxugv.studies.diagnose import lane_diagnoses
from jaxugv.studies.run import run

C, NC, D = jaxugv.CONVERGED, jaxugv.NOT_CONVERGED, jaxugv.DIVERGED
CODE = FAILURE_CODES
TS = 0.01


def _log(T: int, N: int, *, status=None, failed=None, overflow=None) -> jaxugv.Trajectory:
    """A hand-made trajectory at rest on its reference (no saturation, no near collision)."""
    s = np.zeros((T, N, 3))
    s[:, :, 0] = 5.0 * np.arange(N)  # 5 m apart
    zeros = np.zeros((T, N))
    pick = lambda a, dtype: jnp.asarray(zeros if a is None else a, dtype)
    return jaxugv.Trajectory(
        s=jnp.asarray(s),
        u=jnp.zeros((T, N, 2)),
        ref=jnp.asarray(s),
        lam=jnp.zeros((T, N, 3)),
        w_star=jnp.zeros((T, N, 2)),
        iterations=jnp.zeros((T, N), jnp.int32),
        residual=jnp.zeros((T, N)),
        status=pick(status, jnp.int32),
        apf_force=jnp.zeros((T, N, 2)),
        failed=pick(failed, jnp.int32),
        nearest=None if overflow is None else jnp.full((T, N), jnp.inf),
        overflow=None if overflow is None else jnp.asarray(overflow, bool),
    )


def _summary(traj, **options) -> dict:
    m = metrics.summarise(traj, scenario(traj.s.shape[1]), model=THESIS, **options)
    return {k: np.asarray(v) for k, v in m.items()}


# ------------------------------------------------------------------ the rule, hand-made folds
@pytest.mark.parametrize("cause", ["not_converged", "plant", "costate_escape"])
def test_a_lane_frozen_at_its_last_sample_is_diverged_on_every_agent(cause):
    T, N = 6, 3
    status, failed = np.zeros((T, N)), np.zeros((T, N))
    status[-1, 1] = NC if cause == "not_converged" else (D if cause == "costate_escape" else C)
    failed[-1, 1] = CODE[cause]  # agent 1 freezes the lane at the last sample: no DIVERGED logged
    m = _summary(_log(T, N, status=status, failed=failed))
    assert m["status"].tolist() == [D] * N
    assert m["failure"].tolist() == [CODE[cause]] * N
    assert m["failed_agent"].tolist() == [1] * N
    np.testing.assert_allclose(m["failed_at"], (T - 1) * TS, rtol=1e-12)
    assert not m["saturated"].any()  # no control at a bound anywhere


def test_neighbour_overflow_makes_every_agent_of_the_lane_at_least_not_converged():
    T, N = 5, 3
    overflow = np.zeros((T, N), bool)
    overflow[2, 0] = True  # one agent's search missed agents once
    m = _summary(_log(T, N, overflow=overflow))
    assert m["neighbor_overflow"].tolist() == [1, 0, 0]
    assert m["status"].tolist() == [NC] * N
    clean = _summary(_log(T, N, overflow=np.zeros((T, N), bool)))
    assert clean["status"].tolist() == [C] * N
    # a diverged lane stays diverged
    failed = np.zeros((T, N))
    failed[3, 2] = CODE["costate_escape"]
    frozen = _summary(_log(T, N, failed=failed, overflow=overflow))
    assert frozen["status"].tolist() == [D] * N


def test_saturated_reports_the_agents_whose_game_failed_at_their_bound():
    T, N, k = 8, 3, 4
    failed = np.zeros((T, N))
    failed[k] = [0, CODE["saturated_game"], CODE["costate_escape"]]
    failed[k + 2, 0] = CODE["saturated_game"]  # after the freeze: not this lane's failure
    m = _summary(_log(T, N, failed=failed))
    assert m["saturated"].tolist() == [False, True, False]
    assert m["failure"].tolist() == [CODE["saturated_game"]] * N
    assert m["failed_agent"].tolist() == [1] * N
    np.testing.assert_allclose(m["failed_at"], k * TS, rtol=1e-12)
    assert m["status"].tolist() == [D] * N


def test_a_lane_diverged_by_saturation_alone_is_diverged_on_every_agent():
    T, N, tail = 40, 3, 10
    traj = _log(T, N)
    u = np.zeros((T, N, 2))
    u[-15:, 2, 1] = 20.0  # agent 2 pinned at u_max over its last 15 samples, error 0: stuck
    m = _summary(traj._replace(u=jnp.asarray(u)), saturation_tail=tail)
    assert m["saturated"].tolist() == [False, False, True]
    assert m["status"].tolist() == [D] * N
    assert m["failure"].tolist() == [CODE["saturation"]] * N
    assert m["failed_agent"].tolist() == [2] * N
    np.testing.assert_allclose(m["failed_at"], (T - 15) * TS, rtol=1e-12)


# ------------------------------------------------------------------ the reproductions, small
def test_overflowing_neighbour_search_is_not_converged_in_the_closed_loop():
    # the thesis formation starts 0.1 m apart: with one agent per cell every search overflows
    problem = jaxugv.Problem(n_agents=4, n_steps=3, apf={"max_neighbors": 2, "cell_capacity": 1})
    m = jax.jit(simulate_metrics, static_argnums=0)(problem, scenario(4))
    overflow, status = np.asarray(m["neighbor_overflow"]), np.asarray(m["status"])
    assert overflow.sum() > 0
    assert status.tolist() == [NC] * 4


def _recorded(problem, params, **options):
    f = jax.jit(simulate_recorded, static_argnums=(0, 2, 3))
    m, traj = f(problem, params, 1, MetricOptions(**options))
    return {k: np.asarray(v) for k, v in m.items()}, traj


def test_tiny_u_max_stuck_follower_makes_its_whole_lane_diverged():
    # the master rests on its reference; the follower backs away from its slot and u_max = 0.01
    # cannot stop it in time: pinned at the bound with a growing error (SPEC §3)
    tail, n_steps = 4, 12
    s0 = jnp.array([[*ROBUST_REF], [5.0, -2.0, 0.0]])
    params = scenario(2, master_ref=ROBUST_REF)._replace(u_max=jnp.asarray(0.01), s0=s0)
    m, traj = _recorded(jaxugv.Problem(n_agents=2, n_steps=n_steps), params, saturation_tail=tail)
    # independently, from the trajectory: the saturated streak at the end and the error's trend
    at_bound = np.abs(np.asarray(traj.u)) >= 0.01 * (1 - 1e-9)  # [T, N, nu]
    streak = np.zeros(at_bound.shape[1:], int)
    for sample in at_bound:
        streak = np.where(sample, streak + 1, 0)
    err = np.linalg.norm(np.asarray(traj.ref - traj.s), axis=-1)
    stuck = np.any(streak >= tail, axis=-1) & (err[-1] >= err[-tail])
    assert stuck.tolist() == [False, True]  # the case: one agent stuck, the other is not
    first = int(np.argmax(stuck))
    assert m["status"].tolist() == [D, D]
    assert m["failure"].tolist() == [CODE["saturation"]] * 2
    assert m["failed_agent"].tolist() == [first] * 2
    np.testing.assert_allclose(m["failed_at"], (n_steps + 1 - streak[first].max()) * TS)
    assert m["saturated"][first]


def test_saturated_game_failure_reports_its_agent_saturated():
    # gamma 6.8 from the thesis start: the master's control saturates in the first samples and
    # the unbounded player's solve fails there
    params = scenario(1, w=jaxugv.thesis_disturbance(42), inv_gamma=1 / 6.8, master_ref=ROBUST_REF)
    m, traj = _recorded(jaxugv.Problem(n_agents=1, n_steps=5), params)
    failed = np.asarray(traj.failed)
    k = int(np.argmax(np.any(failed != 0, axis=1)))
    assert failed[k, 0] == CODE["saturated_game"]  # the case the loop produced
    assert m["failure"].tolist() == [CODE["saturated_game"]]
    np.testing.assert_allclose(m["failed_at"], k * TS)
    assert m["saturated"].tolist() == [True]
    assert m["status"].tolist() == [D]


# ------------------------------------------------------------------ what run.py logs
def _batch(**cfg):
    return study_batch(validate(base_config(**cfg)))


def _lanes(batch, **metrics_overrides) -> store.StudyResults:
    """Hand-made lane results of ``batch``: converged, 2 m apart at best, unless overridden."""
    L, N = len(batch.first), batch.study.n_agents
    m = {
        "status": np.zeros((L, N), int),
        "failure": np.zeros((L, N), int),
        "failed_agent": np.full((L, N), -1),
        "failed_at": np.full((L, N), -1.0),
        "neighbor_overflow": np.zeros((L, N), int),
        "newton_iters_max": np.full((L, N), 3),
        "min_distance": np.full((L, N), 2.0),
    }
    for k, v in metrics_overrides.items():
        m[k] = np.broadcast_to(np.asarray(v), (L, N)).copy()
    return store.StudyResults({}, m)


def _warnings(batch, lanes) -> list[str]:
    return [line for level, line in lane_diagnoses(lanes, batch) if level == logging.WARNING]


def test_nothing_is_warned_for_converged_lanes_apart():
    batch = _batch(n_agents=3, t_stop=0.1)
    lines = lane_diagnoses(_lanes(batch), batch)
    assert not [line for level, line in lines if level >= logging.WARNING]


def test_overflow_is_counted_with_the_cell_capacity_key():
    batch = _batch(topology_cell_capacity=1, topology_max_neighbors=2, t_stop=1.0)
    lines = _warnings(batch, _lanes(batch, status=NC, neighbor_overflow=101))
    assert lines[0].startswith("1 of 1 lanes not converged (0 diverged, 1 not_converged)")
    (line,) = [x for x in lines if x.startswith("neighbour overflow")]
    assert "1 lanes" in line and "101 of 101 samples" in line
    assert "topology_cell_capacity = 1" in line
    assert not [x for x in lines if x.startswith("Newton cap")]  # 3 iterations, not the cap


def test_saturation_names_u_max():
    batch = _batch(u_max=0.01, t_stop=2.0)
    lanes = _lanes(batch, status=D, failure=CODE["saturation"], failed_agent=4, failed_at=0.0)
    (line,) = [x for x in _warnings(batch, lanes) if x.startswith("diverged by saturation")]
    assert "1 lanes (failed at 0 s)" in line and "u_max (now 0.01)" in line


def test_saturated_game_names_w_bound_and_the_gammas_below_critical():
    gammas = [2.0, 6.8]
    batch = _batch(scenario="robust", gamma=gammas, t_stop=0.5)
    model = batch.problem.model
    critical = max(model_critical_gammas(model, model.Q, model.R, model.P, 0.1, np.pi / 6).values())
    assert gammas[0] < critical < gammas[1]  # the case: one gamma on each side
    lanes = _lanes(batch, status=D, failure=CODE["saturated_game"], failed_agent=0, failed_at=0.2)
    (line,) = [x for x in _warnings(batch, lanes) if x.startswith("diverged by saturated_game")]
    assert "2 lanes" in line and "w_bound" in line
    assert "1 robust lanes have gamma (now 2)" in line and f"({critical:.3g}," in line


def test_costate_escape_at_a_long_horizon_names_the_segments():
    batch = _batch(Tp=[0.1, 1.0], horizon_steps=20, t_stop=0.5)
    lanes = _lanes(batch, status=D, failure=CODE["costate_escape"], failed_at=0.1)
    (line,) = [x for x in _warnings(batch, lanes) if x.startswith("diverged by costate_escape")]
    assert "2 lanes" in line and "1 with Tp >= 0.5 (Tp 1)" in line and "solver.segments" in line


def test_newton_cap_names_the_solver_keys():
    batch = _batch(t_stop=0.5)
    lanes = _lanes(batch, status=NC, newton_iters_max=batch.problem.solver.max_iter)
    (line,) = [x for x in _warnings(batch, lanes) if x.startswith("Newton cap")]
    assert "1 lanes" in line and "solver.max_iter = 20" in line and "solver.tol" in line


def test_near_collisions_are_warned_even_when_converged():
    batch = _batch(apf={"intensity": 1e4, "radius": 1.0, "placement": "prediction"}, t_stop=0.5)
    (line,) = _warnings(batch, _lanes(batch, min_distance=0.008))
    assert line.startswith("near collisions: 1 lanes (1 converged)")
    assert "closest 0.008" in line and "apf.intensity 10000" in line and "apf.radius 1" in line
    # the thesis start is 0.1 m apart: a run that never comes closer is not a near collision
    lines = lane_diagnoses(_lanes(batch, min_distance=0.1), batch)
    assert [level for level, _ in lines] == [logging.INFO]


def test_run_logs_and_flags_an_overflowing_study(tmp_path, caplog):
    cfg = base_config(
        topology_cell_capacity=1, topology_max_neighbors=2, n_agents=4, t_stop=0.03, plots=False
    )
    with caplog.at_level(logging.WARNING, logger="jaxugv.studies.run"):
        result = run(cfg, tmp_path)
    assert {row["status"] for row in result["rows"]} == {"not_converged"}
    assert any(float(row["neighbor_overflow"]) > 0 for row in result["rows"])
    assert "topology_cell_capacity" in caplog.text
