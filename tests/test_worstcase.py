"""Worst-case disturbance search (jaxugv.worstcase, experiments/worstcase.py, SPEC §13).

One small study (2 agents, 0.5 s, K = 4 intervals, 3 restarts x 6 steps, 8 Monte-Carlo draws)
over ``scenario x w_scale``: ``w_scale = 1e9`` makes every disturbance blow the plant up (the lane
that diverges under attack), in the same batch as the ordinary lanes. Every run shares the two
compiled shapes (chunk_size 1: one point per chunk), so the solo run and the reruns only compute
(``--dist loadfile`` keeps a file's tests, hence its module fixtures, on one xdist worker).
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tests_support import base_config

from experiments import worstcase
from experiments.build import study_batch
from experiments.config import ConfigError, validate, validate_worstcase
from jaxugv import worstcase as wc
from jaxugv.study import take_lanes

ATTACK = dict(
    intervals=4, restarts=3, iterations=6, learning_rate=0.5, mc_samples=8, init_from_mc=False,
    eval_batch=16,
)  # fmt: skip
HUGE = 1e9  # w_scale of the lane every disturbance makes diverge


def config(**overrides):
    cfg = base_config(
        scenario=["nominal", "robust"],
        gamma=10.0,
        w_scale=[1.0, HUGE],
        n_agents=2,
        t_stop=0.5,
        chunk_size=1,
        plots=False,
        progress=False,
        worstcase=dict(ATTACK),
    )
    cfg.update(overrides)
    return cfg


@pytest.fixture(scope="module")
def grid(tmp_path_factory):
    out = tmp_path_factory.mktemp("grid")
    return worstcase.run(config(), out), out


def lane_of(result, scenario, w_scale):
    batch = result["batch"]
    for i in batch.first:
        p = batch.points[i]
        if p.scenario == scenario and p.w_scale == w_scale:
            return int(batch.inverse[i])
    raise KeyError((scenario, w_scale))


def test_gradient_matches_central_differences():
    """d damage / d z by the implicit costate and the checkpointed scan vs central differences."""
    batch = study_batch(validate(config(scenario="robust", w_scale=1.0)))
    problem = batch.problem
    params = jax.tree.map(lambda a: jnp.asarray(a)[0], batch.params)
    attack = wc.Attack(**{k: ATTACK[k] for k in ("intervals", "iterations", "learning_rate")})
    f = lambda z: wc.damage(problem, params, wc.disturbance_of(params, z), attack,
                            differentiable=True)[1]  # fmt: skip
    value_and_grad = jax.jit(jax.value_and_grad(f))
    z = wc.random_starts(3, 1, wc.profile_shape(attack, problem))[0] * 0.8
    _, g = value_and_grad(z)
    eps = 1e-5
    for k in range(2):
        v = jax.random.normal(jax.random.PRNGKey(k), z.shape)
        v = v / jnp.linalg.norm(v)
        fd = (value_and_grad(z + eps * v)[0] - value_and_grad(z - eps * v)[0]) / (2 * eps)
        assert abs(float(jnp.vdot(g, v)) - float(fd)) <= 1e-5 * abs(float(fd)), (k, fd)


def test_attack_beats_the_best_of_64_random_sequences(grid):
    result, _ = grid
    batch, table = result["batch"], result["table"]
    opts = validate_worstcase(config(), batch.study)
    problem, attack = batch.problem, opts.attack
    T = problem.n_steps + 1
    for scenario in ("nominal", "robust"):
        lane = lane_of(result, scenario, 1.0)
        params = take_lanes(batch.params, np.array([lane]))
        z = np.asarray(wc.random_starts(12345, 64, wc.profile_shape(attack, problem)))
        w = np.asarray(params.w_bar)[0] * z  # [64, K, 1, nw]
        seqs = np.broadcast_to(wc.expand(w, T, axis=1), (64, T, problem.n_agents, 2))
        evaluate = worstcase.evaluator(problem, attack, 1)
        _, random_damage, diverged, _ = worstcase.pairs(
            evaluate, batch.params, np.full(64, lane), lambda idx: seqs[idx], opts.eval_batch, 1
        )
        assert not diverged.any()
        found = table["point_damage_worst"][lane]
        assert found >= random_damage.max(), (scenario, found, random_damage.max())
        assert found >= table["point_damage_mc_worst"][lane]
        assert found > table["point_damage_undisturbed"][lane]


def test_bounds_hold_at_every_iterate(grid):
    raw = grid[0]["raw"]
    path, profiles = raw["ascent_path"], raw["profiles"]
    assert np.all(np.abs(path) <= 1.0) and np.all(np.abs(profiles) <= 1.0)
    # lr 0.5 from uniform starts: unprojected Adam steps would leave the box; the projection
    # puts components exactly on its faces
    assert np.mean(np.abs(path[:, :, -1]) == 1.0) > 0.25


def test_replayed_profile_equals_the_ascent_value(grid):
    raw = grid[0]["raw"]
    finite = np.isfinite(raw["ascent_damage"])
    assert finite.sum() >= 6
    np.testing.assert_allclose(
        raw["point_restart"][finite], raw["ascent_damage"][finite], rtol=1e-10
    )


def test_seed_reproduces_and_a_grid_point_equals_its_solo_attack(grid, tmp_path):
    result, _ = grid
    again = worstcase.run(config(), tmp_path / "again")["raw"]
    for key, value in result["raw"].items():
        np.testing.assert_array_equal(again[key], value, err_msg=key)
    solo = worstcase.run(config(scenario="robust", w_scale=1.0), tmp_path / "solo")["raw"]
    lane = lane_of(result, "robust", 1.0)
    for key, value in solo.items():
        np.testing.assert_allclose(result["raw"][key][lane], value[0], rtol=1e-12, err_msg=key)


def test_a_lane_that_diverges_under_attack_is_counted_not_nan(grid):
    result, _ = grid
    table, raw = result["table"], result["raw"]
    R, M = ATTACK["restarts"], ATTACK["mc_samples"]
    for scenario in ("nominal", "robust"):
        huge, ok = lane_of(result, scenario, HUGE), lane_of(result, scenario, 1.0)
        assert table["point_damage_worst"][huge] == math.inf
        assert table["restarts_diverged"][huge] == R and table["mc_diverged"][huge] == M
        assert np.all(raw["ascent_iterations"][huge] == 1)  # the first iterate diverged
        assert np.all(np.isinf(raw["ascent_history"][huge][:, 0]))
        # the undisturbed run of the lane is untouched, and equals the ordinary lane's
        assert np.isfinite(table["point_damage_undisturbed"][huge])
        assert table["point_damage_undisturbed"][huge] == table["point_damage_undisturbed"][ok]
        assert table["restarts_diverged"][ok] == 0 and np.isfinite(table["point_damage_worst"][ok])
    rows = result["rows"]
    assert {r["status"] for r in rows if r["w_scale"] == HUGE} == {"diverged"}
    assert {r["status"] for r in rows if r["w_scale"] == 1.0} == {"converged"}
    assert not any(isinstance(v, float) and math.isnan(v) for r in rows for v in r.values())


def test_game_wstar_replay(grid):
    """Plain NMPC predicts w* = 0 (its replay is the undisturbed run); the game does not."""
    table = grid[0]["table"]
    nominal, robust = lane_of(grid[0], "nominal", 1.0), lane_of(grid[0], "robust", 1.0)
    assert table["point_damage_game_wstar"][nominal] == table["point_damage_undisturbed"][nominal]
    assert table["point_damage_game_wstar"][robust] != table["point_damage_undisturbed"][robust]


def test_outputs_and_resume(grid):
    result, out = grid
    batch = result["batch"]
    header = (out / "worstcase.csv").read_text().splitlines()[0].split(",")
    assert header == list(worstcase.csv_columns(batch.columns))
    assert header[: len(batch.columns)] == list(batch.columns)
    assert len(result["rows"]) == len(batch.points) * batch.study.n_agents
    with np.load(out / "worst_disturbance.npz") as data:
        assert data["worst"].shape == (len(batch.points), ATTACK["intervals"], 1, 2)
        ok = np.isfinite(data["point_damage_worst"])
        assert np.all(np.abs(data["worst"][ok]) <= 0.2 + 1e-12)
    resumed = worstcase.run(config(), out)
    assert resumed["wall_s"] < 5.0
    np.testing.assert_array_equal(resumed["table"]["point_damage_worst"],
                                  result["table"]["point_damage_worst"])  # fmt: skip


@pytest.mark.parametrize(
    "override, key",
    [
        (dict(worstcase=dict(ATTACK, dammage="tracking")), "worstcase.dammage"),
        (dict(worstcase=dict(ATTACK, damage="energy")), "worstcase.damage"),
        (dict(worstcase=dict(ATTACK, damage="min_distance"), n_agents=1), "worstcase.damage"),
        (dict(worstcase=dict(ATTACK, restarts=0)), "worstcase.restarts"),
        (dict(worstcase=dict(ATTACK, intervals=1000)), "worstcase.intervals"),
        (dict(disturbance=dict(kind="piecewise", period=0.1, tau=1.0)), "disturbance.kind"),
        (dict(worstcase=None), "worstcase"),
    ],
)
def test_config_errors_name_the_key(override, key, tmp_path):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        worstcase.run(config(**override), tmp_path)


def test_worst_case_tuning_writes_both_players(grid, tmp_path):
    """(After the grid: its attack shares the grid's compiled ascent, same problem and attack.)
    ``tune.py worst_case=true``: alternating attack and Adam; the defended value of an
    iteration is the max over the attack's own best profiles (Danskin), held-out attacks are
    scored before and after, untuned weights stay."""
    from test_tune import composed

    from experiments import tune

    cfg = composed(
        "worst_case=true", "iterations=2", "n_agents=2", "t_stop=0.5", "tune=[Q,R,P]",
        "plots=false", "grad_check=false", "solver.line_search=0",
        *(f"worstcase.{k}={v}" for k, v in ATTACK.items()),
    )  # fmt: skip
    result = tune.run(cfg, tmp_path)
    wc_result = result["worst_case"]
    for key in ("heldout_initial", "heldout_final", "train_initial", "train_final"):
        assert math.isfinite(wc_result[key]), key
    history = wc_result["history"]
    assert [h["iteration"] for h in history] == [0, 1, 2]
    for h in history:
        assert h["defended_damage"] == pytest.approx(h["attack_damage"], rel=1e-10)
    assert result["weights_final"]["gamma"] == pytest.approx(10.0)
    assert result["weights_final"]["Q"] != pytest.approx(result["weights_initial"]["Q"])
    assert (tmp_path / "tuning.json").exists()
