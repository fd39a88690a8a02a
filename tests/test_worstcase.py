"""Worst-case disturbance search (jaxugv.analysis.worstcase, experiments/worstcase.py, SPEC §13).

One small study (2 agents, 0.5 s, K = 4 intervals, 3 restarts x 6 steps, 8 Monte-Carlo draws)
over ``scenario x w_scale``: ``w_scale = 1e9`` makes every disturbance blow the plant up (the lane
that diverges under attack), in the same batch as the ordinary lanes. Every run shares the two
compiled shapes (chunk_size 1: one point per chunk), so the solo run and the reruns only compute
(``--dist loadfile`` keeps a file's tests, hence its module fixtures, on one xdist worker); the
w* replay's independent check compiles one more, the library's plain ``simulate_batch``.
"""

import csv
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from contracts import Finished, ResumeContract, SweepPoint, SweepPointContract
from tests_support import EXACT, base_config

import jaxugv
from jaxugv.analysis import worstcase as wc
from jaxugv.results import store
from jaxugv.results.store import read_csv as read_csv_rows
from jaxugv.runtime.chunks import take_lanes
from jaxugv.studies import merge as merge_cli
from jaxugv.studies import worstcase
from jaxugv.studies.build import study_batch
from jaxugv.studies.config import ConfigError, validate, validate_worstcase

pytestmark = pytest.mark.slow  # thesis-scale: attacks, restarts and Monte-Carlo draws per point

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
    cfg["solver"] = {**cfg["solver"], **EXACT}  # replays and differences to the rounding floor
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
        found = table["point_damage_attack"][lane]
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


def _check_best_iterate(history, damage, iterations, path, profiles):
    """Each restart's result is the best iterate it evaluated; returns its last one's damage."""
    last = np.take_along_axis(history, iterations[..., None] - 1, axis=-1)[..., 0]
    assert np.all(damage >= history[..., 0]) and np.all(damage >= last)
    np.testing.assert_array_equal(damage, np.nanmax(history, axis=-1))
    at = np.nanargmax(history, axis=-1)[..., None, None, None, None]
    best_path = np.take_along_axis(path, at, axis=-4)[..., 0, :, :, :]
    np.testing.assert_array_equal(profiles, best_path)
    return last


def test_ascent_keeps_its_best_iterate(grid):
    """A restart's damage is the max of its history (>= its start and its last iterate) and its
    profile the iterate that scored it: on the grid's restarts, and (the grid's compiled ascent,
    new inputs) at bounds 30 x the grid's, where Adam steps of half the bound overshoot."""
    result, _ = grid
    batch, raw, R = result["batch"], result["raw"], ATTACK["restarts"]
    keys = ("ascent_history", "ascent_damage", "ascent_iterations", "ascent_path", "profiles")
    _check_best_iterate(*(raw[k] for k in keys))
    np.testing.assert_array_equal(
        result["table"]["point_damage_attack"], raw["point_restart"].max(axis=1)
    )
    attack = validate_worstcase(config(), batch.study).attack
    lanes = np.repeat([lane_of(result, s, 1.0) for s in ("nominal", "robust")], R)
    z0 = np.tile(wc.random_starts(7, R, wc.profile_shape(attack, batch.problem)), (2, 1, 1, 1))
    wide = batch.params._replace(w_bar=np.asarray(batch.params.w_bar) * 30.0)
    ascender = worstcase.ascender(batch.problem, attack, 1)
    out = worstcase.pairs(ascender, wide, lanes, lambda idx: np.asarray(z0)[idx], R, 1)
    assert np.all(np.isfinite(out.damage))
    np.testing.assert_array_equal(out.path[:, 0], z0)
    last = _check_best_iterate(out.history, out.damage, out.iterations, out.path, out.z)
    assert np.any(last < out.damage), out.history  # the best is not the last: tracked


def test_worst_is_the_max_of_every_column_and_names_its_source(grid):
    result, out = grid
    rows = result["rows"]
    with open(out / "worstcase.csv") as fh:
        assert [r["worst_source"] for r in csv.DictReader(fh)] == [r["worst_source"] for r in rows]
    others = [c for c in worstcase.DAMAGE_COLUMNS if c != "worst"]
    for row in rows:
        worst = row["point_damage_worst"]
        assert all(worst >= row[f"point_damage_{c}"] for c in others), row
        source = row["worst_source"]
        assert source in worstcase.SOURCES
        assert row[f"point_damage_{source}"] == worst
        assert row[f"damage_{source}"] == row["damage_worst"]
        # the first of SOURCES at the max: none before it reaches it
        before = worstcase.SOURCES[: worstcase.SOURCES.index(source)]
        assert all(row[f"point_damage_{c}"] < worst for c in before), row


def test_every_source_and_the_stored_worst_replay_to_their_damage(grid):
    """The disturbance of every source (the game's w* as clipped and replayed), and the stored
    worst profile of worst_disturbance.npz (at sample resolution and over the intervals),
    scored by the library's evaluate, give their damage columns: a float64 sum of T N terms
    agrees to ~T eps (1e-13); rtol 1e-9."""
    result, out = grid
    batch, table, raw = result["batch"], result["table"], result["raw"]
    opts = validate_worstcase(config(), batch.study)
    T, L, S = batch.problem.n_steps + 1, len(batch.first), len(worstcase.SOURCES)
    w_bar = worstcase.lane_bounds(batch)
    seqs = np.stack(
        [worstcase.source_sequences(raw, table, w_bar, np.full(L, s)) for s in range(S)], 1
    )  # [L, S, T, N, nw]
    with np.load(out / "worst_disturbance.npz") as data:
        stored = {k: data[k] for k in ("worst", "worst_sequence", "worst_source")}
        stored_damage = data["point_damage_worst"]
    np.testing.assert_array_equal(stored_damage, table["point_damage_worst"][batch.inverse])
    ok = ~np.isnan(stored["worst"]).any(axis=(1, 2, 3))  # over the intervals unless w*
    np.testing.assert_array_equal(~ok, stored["worst_source"] == "game_wstar")
    from_intervals = np.asarray(wc.expand(stored["worst"][ok], T, axis=1))
    lanes = np.concatenate([np.repeat(np.arange(L), S), batch.inverse, batch.inverse[ok]])
    seq = np.concatenate([seqs.reshape(L * S, *seqs.shape[2:]), stored["worst_sequence"],
                          from_intervals])  # fmt: skip
    per_source = np.stack([table[f"point_damage_{s}"] for s in worstcase.SOURCES], 1)
    expected = np.concatenate([per_source.ravel(), stored_damage, stored_damage[ok]])
    _, damage, _, _ = worstcase.pairs(
        worstcase.evaluator(batch.problem, opts.attack, 1), batch.params, lanes,
        lambda idx: seq[idx], opts.eval_batch, 1,
    )  # fmt: skip
    np.testing.assert_allclose(damage, expected, rtol=1e-9)
    robust = lane_of(result, "robust", 1.0)  # its w* replay is a disturbance of its own
    assert np.abs(seqs[robust, worstcase.SOURCES.index("game_wstar")]).max() > 0


def _fake_out(points: dict) -> dict:
    """A chunk output of ``L`` lanes for :func:`worstcase.point_table`: ``points[source]`` the
    point damages ``[L]`` (``[L, M]`` draws for ``mc``, ``[L, R]`` restarts for ``restart``),
    every agent's damage a distinct share of its point's (2 agents)."""
    share = lambda a, k: np.stack([a * (0.25 + k), a * (0.75 - k)], axis=-1)
    out = {f"point_{k}": np.asarray(v, float) for k, v in points.items()}
    for i, k in enumerate(points):
        out[f"per_{k}"] = share(out[f"point_{k}"], 0.01 * i)
    L, R = out["point_restart"].shape
    out.update(ascent_iterations=np.ones((L, R), int), ascent_diverged=np.zeros((L, R), bool),
               mc_diverged=np.isinf(out["point_mc"]))  # fmt: skip
    return out


def test_worst_source_ties_divergence_and_negated_distances():
    """The rule on hand-made damages: the max over the sources, ties to the first of SOURCES,
    inf beats everything, nan never wins, negative (min_distance) damages work alike."""
    inf, nan = math.inf, math.nan
    out = _fake_out(dict(
        undisturbed=[1, 5, 1, 1, -0.5, 1],
        thesis_seed=[2, 2, 2, inf, -0.9, 2],
        mc=[[3, 2.5], [3, 1], [3, 6], [inf, inf], [-0.8, -0.7], [inf, 3]],
        game_wstar=[2, 5, 2, 2, -0.4, 2],
        restart=[[4, 5], [4, 4.5], [6, nan], [inf, inf], [-0.45, -0.6], [4, 5]],
    ))  # fmt: skip
    table = worstcase.point_table(out)
    names = [worstcase.SOURCES[i] for i in table["worst_source"]]
    assert names == ["attack", "undisturbed", "mc_worst", "thesis_seed", "game_wstar", "mc_worst"]
    np.testing.assert_array_equal(table["point_damage_worst"], [5, 5, 6, inf, -0.4, inf])
    np.testing.assert_array_equal(table["point_damage_attack"], [5, 4.5, 6, inf, -0.45, 5])
    np.testing.assert_array_equal(table["attack_restart"], [1, 1, 0, 0, 0, 1])
    for lane, name in enumerate(names):
        np.testing.assert_array_equal(table["damage_worst"][lane], table[f"damage_{name}"][lane])
    np.testing.assert_array_equal(table["damage_worst"][1], out["per_undisturbed"][1])


def test_the_seed_reproduces_the_study_bit_for_bit(grid, tmp_path):
    result, _ = grid
    again = worstcase.run(config(), tmp_path / "again")["raw"]
    for key, value in result["raw"].items():
        np.testing.assert_array_equal(again[key], value, err_msg=key)


@pytest.fixture
def sweep_point(grid):
    """The robust w_scale 1 point of the grid, attacked alone (the same chunk width, 1)."""
    result, _ = grid
    lane = lane_of(result, "robust", 1.0)
    inside = {key: value[lane] for key, value in result["raw"].items()}
    solo = lambda d: {
        k: v[0] for k, v in worstcase.run(config(scenario="robust", w_scale=1.0), d)["raw"].items()
    }
    return SweepPoint(inside, solo)


class TestSweepPoint(SweepPointContract):
    pass


def test_a_lane_that_diverges_under_attack_is_counted_not_nan(grid):
    result, _ = grid
    table, raw = result["table"], result["raw"]
    R, M = ATTACK["restarts"], ATTACK["mc_samples"]
    for scenario in ("nominal", "robust"):
        huge, ok = lane_of(result, scenario, HUGE), lane_of(result, scenario, 1.0)
        assert table["point_damage_worst"][huge] == math.inf
        assert table["point_damage_attack"][huge] == math.inf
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


def _tracking_damage(traj, W, ts) -> np.ndarray:
    """Per lane and agent ``[B, N]``: ``Ts sum_k (r_k - s_k)' W (r_k - s_k)`` (SPEC §13), numpy."""
    e = np.asarray(traj.ref) - np.asarray(traj.s)
    return ts * np.sum(np.asarray(W) * e**2, axis=(1, 3))


def test_game_wstar_replay(grid):
    """The game's w* replay, recomputed: the seed's run (its draw held over the run, as the
    study scores it) by the library's plain closed loop gives the costates, SPEC §3's
    ``w* = (lam2, lam3) / (2 gamma)`` of them clipped to the bounds is the replayed profile (plain
    NMPC, 1/gamma = 0: exactly zero), and the damage of that profile, in numpy from the replay's
    own trajectory, is the damage column. Same closed loop as the study's evaluate, another
    batch (rounding; T N = 102 terms): rtol 1e-9."""
    result = grid[0]
    batch, table, raw = result["batch"], result["table"], result["raw"]
    problem = wc.sequence_problem(batch.problem)
    T, N, nw = problem.n_steps + 1, problem.n_agents, problem.model.nw
    lanes = np.array([lane_of(result, s, 1.0) for s in ("nominal", "robust")])
    params = take_lanes(batch.params, lanes)
    seed_w = np.broadcast_to(np.asarray(params.w).reshape(2, 1, -1, nw), (2, T, N, nw))
    seeded = jaxugv.simulate_batch(problem, params._replace(w_sequence=seed_w))
    assert np.all(np.asarray(seeded.status) == jaxugv.CONVERGED)
    W, ts = problem.model.Q, float(batch.study.Ts)
    np.testing.assert_allclose(
        _tracking_damage(seeded, W, ts), table["damage_thesis_seed"][lanes], rtol=1e-9
    )
    inv_gamma = np.asarray(params.inv_gamma).reshape(2, 1, 1, 1)
    np.testing.assert_array_equal(inv_gamma.ravel(), [0.0, 1 / 10.0])
    box = worstcase.lane_bounds(batch)[lanes].reshape(2, 1, 1, nw)
    w_star = np.clip(inv_gamma * np.asarray(seeded.lam)[..., 1:3] / 2, -box, box)  # [2, T, N, nw]
    np.testing.assert_array_equal(raw["w_game_wstar"][lanes[0]], 0.0)  # plain NMPC
    np.testing.assert_allclose(raw["w_game_wstar"][lanes], w_star, rtol=1e-9, atol=1e-15)
    assert np.abs(w_star[1]).max() > 0.5 * box.max()  # non-vacuous: the game's w* reaches the box
    replayed = jaxugv.simulate_batch(problem, params._replace(w_sequence=w_star))
    damage = _tracking_damage(replayed, W, ts)
    np.testing.assert_allclose(damage, table["damage_game_wstar"][lanes], rtol=1e-9)
    np.testing.assert_allclose(
        damage.sum(axis=1), table["point_damage_game_wstar"][lanes], rtol=1e-9
    )
    # plain NMPC predicts w* = 0: its replay is the undisturbed run, exactly
    assert table["point_damage_game_wstar"][lanes[0]] == table["point_damage_undisturbed"][lanes[0]]


def test_the_outputs_hold_every_point_and_the_bounds(grid):
    result, out = grid
    batch = result["batch"]
    header = (out / "worstcase.csv").read_text().splitlines()[0].split(",")
    assert header == list(worstcase.csv_columns(batch.columns))
    assert header[: len(batch.columns)] == list(batch.columns)
    assert len(result["rows"]) == len(batch.points) * batch.study.n_agents
    P, N, T = len(batch.points), batch.study.n_agents, batch.problem.n_steps + 1
    with np.load(out / "worst_disturbance.npz") as data:
        assert data["worst"].shape == (P, ATTACK["intervals"], N, 2)
        assert data["worst_sequence"].shape == (P, T, N, 2)
        assert data["attack"].shape == (P, ATTACK["intervals"], 1, 2)
        assert set(data["worst_source"]) <= set(worstcase.SOURCES)
        ok = np.isfinite(data["point_damage_worst"])
        assert np.all(np.abs(data["worst_sequence"][ok]) <= 0.2 + 1e-12)
        assert np.all(np.abs(data["attack"][ok]) <= 0.2 + 1e-12)


@pytest.fixture
def finished_study(grid):
    _, out = grid
    files = ("worstcase.csv", "worst_disturbance.npz")
    return Finished(out, files, lambda d: worstcase.run(config(), d), (worstcase, "attack_chunk"))


class TestResume(ResumeContract):
    pass


def test_shards_merge_into_the_single_jobs_tables(grid, tmp_path):
    """``shard=k num_shards=2`` (2 of the 4 distinct points each), merged by ``jaxugv-merge``:
    ``worstcase.csv`` byte for byte, every array of ``worst_disturbance.npz`` bit for bit."""
    _, out = grid
    dirs = [tmp_path / f"shard{k}" for k in range(2)]
    for k, d in enumerate(dirs):
        part = worstcase.run(config(shard=k, num_shards=2), d)
        assert len(part["batch"].first) == 2
    merged = tmp_path / "merged"
    assert merge_cli.main([str(merged), str(tmp_path / "shard*")]) == 0
    table = worstcase.TABLE
    assert (merged / table).read_bytes() == (out / table).read_bytes()
    with np.load(out / worstcase.PROFILES) as single, np.load(merged / worstcase.PROFILES) as m:
        assert sorted(m.files) == sorted(single.files)
        for key in single.files:
            np.testing.assert_array_equal(m[key], single[key], err_msg=key)
    assert merge_cli.main([str(tmp_path / "half"), str(dirs[0])]) == 1  # shard 1 is missing


def test_a_worst_case_merge_puts_the_points_back_in_study_order(tmp_path):
    """Shards hold interleaved points (a duplicate point is in its lane's shard): the merge
    sorts rows by (point, agent) and the per-point arrays by point; ``t_start`` is shared."""
    points = {0: [0, 2, 3], 1: [1, 4]}
    for k, mine in points.items():
        d = tmp_path / f"s{k}"
        d.mkdir()
        manifest = {"config": {"kind": "worstcase", "shard": [k, 2], "study": {}, "params": k}}
        (d / "study.json").write_text(json.dumps(manifest))
        rows = [{"point": p, "agent": a, "damage": 10 * p + a} for p in mine for a in (1, 0)]
        store.write_csv(d / worstcase.TABLE, rows, ["point", "agent", "damage"])
        arrays = {"coord__point": np.asarray(mine), "worst": np.asarray(mine) * 1.5}
        np.savez(d / worstcase.PROFILES, **arrays, t_start=np.arange(3.0))
    out = tmp_path / "m"
    assert merge_cli.merge_worst_case(out, [tmp_path / "s1", tmp_path / "s0"]) == 5
    table = read_csv_rows(out / worstcase.TABLE)
    assert [(r["point"], r["agent"]) for r in table] == [(str(p), str(a)) for p in range(5)
                                                         for a in (0, 1)]  # fmt: skip
    assert [r["damage"] for r in table][:4] == ["0", "1", "10", "11"]
    with np.load(out / worstcase.PROFILES) as m:
        np.testing.assert_array_equal(m["coord__point"], np.arange(5))
        np.testing.assert_array_equal(m["worst"], np.arange(5) * 1.5)
        np.testing.assert_array_equal(m["t_start"], np.arange(3.0))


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

    from jaxugv.analysis.gradients import Weights, weights_of
    from jaxugv.studies import robust_tuning, tune
    from jaxugv.studies.tune_config import validate_tune

    cfg = composed(
        "worst_case=true", "iterations=2", "n_agents=2", "t_stop=0.5", "tune=[Q,R,P]",
        "plots=false", "grad_check=false", "solver.line_search=0",
        *(f"worstcase.{k}={v}" for k, v in ATTACK.items()),
    )  # fmt: skip
    result = tune.run(cfg, tmp_path)
    wc_result = result["worst_case"]
    history = wc_result["history"]
    assert [h["iteration"] for h in history] == [0, 1, 2] and wc_result["rejected_iterations"] == []
    for h in history:
        assert h["defended_damage"] == pytest.approx(h["attack_damage"], rel=1e-10)
    # untuned weights: masked gradient, no Adam update
    for key in ("gamma", "apf_intensity"):
        assert result["weights_final"][key] == result["weights_initial"][key], key
    assert json.loads((tmp_path / "tuning.json").read_text())["worst_case"] == wc_result

    # recomputed with the grid's compiled ascent: the training attack of iteration 0 from seed
    # worstcase.seed at the initial weights, the held-out attacks from seed + 1000 at the initial
    # and the final weights (from tuning.json's natural units: rtol 1e-9)
    study, opts = validate_tune(cfg)
    batch, R = study_batch(study), ATTACK["restarts"]
    lanes = worstcase.all_lanes(take_lanes(batch.params, np.zeros(R, int)), R)
    shape = wc.profile_shape(opts.worst_case.attack, batch.problem)
    ascend = worstcase.ascender(batch.problem, opts.worst_case.attack, 1)
    attack = lambda weights, z: ascend(robust_tuning.with_weights_batch(lanes, weights), z)
    w0 = weights_of(jax.tree.map(lambda a: jnp.asarray(a)[0], batch.params))
    w_final = Weights(*(jnp.log(jnp.asarray(result["weights_final"][k])) for k in "QRP"),
                      w0.inv_gamma, w0.apf_intensity)  # fmt: skip
    seed = opts.worst_case.seed
    train0 = attack(w0, wc.random_starts(seed, R, shape))
    assert wc_result["train_initial"] == float(np.max(train0.damage))
    heldout = lambda w: float(np.max(attack(w, wc.random_starts(seed + 1000, R, shape)).damage))
    assert wc_result["heldout_initial"] == heldout(w0)
    # (here both attacks end on the same profile: equal damages, so the value alone cannot tell
    # the held-out seed from the training one; the recomputation names the seed it used)
    assert wc_result["heldout_final"] == pytest.approx(heldout(w_final), rel=1e-9)
    # the defence: the final weights lower the damage of the profiles the attack found at the
    # initial ones (their own value: the ascent's first iterate, before any step)
    at_final = attack(w_final, train0.z).history[:, 0]
    assert np.max(at_final) < history[0]["defended_damage"], (at_final, history[0])
    assert wc_result["heldout_final"] < wc_result["heldout_initial"], wc_result


def test_the_pareto_front_is_the_non_dominated_rows(grid):
    """Against the definition by a double loop, on integer costs (ties) with a NaN row; then
    the figure's front line is the grid's non-dominated controllers, sorted by x."""
    rng = np.random.default_rng(5)
    costs = rng.integers(0, 6, (40, 2)).astype(float)
    costs[3, 1] = np.nan
    valid = ~np.isnan(costs).any(axis=1)
    expected = [
        valid[i] and not any(
            valid[j] and np.all(costs[j] <= costs[i]) and np.any(costs[j] < costs[i])
            for j in range(len(costs))
        )
        for i in range(len(costs))
    ]  # fmt: skip
    got = np.asarray(wc.non_dominated(costs))
    np.testing.assert_array_equal(got, expected)
    assert 0 < got.sum() < len(costs) - 1
    result, _ = grid
    table = result["table"]
    x, y = table["point_damage_undisturbed"], table["point_damage_worst"]
    fig = worstcase._pareto(result["batch"], table)
    (line,) = [ln for ln in fig.axes[0].lines if ln.get_label() == "Pareto front"]
    front = [i for i in range(len(x)) if np.isfinite(y[i]) and not any(
        np.isfinite(y[j]) and x[j] <= x[i] and y[j] <= y[i] and (x[j] < x[i] or y[j] < y[i])
        for j in range(len(x)))]  # fmt: skip
    order = sorted(front, key=lambda i: x[i])
    np.testing.assert_array_equal(line.get_xdata(), x[order])
    np.testing.assert_array_equal(line.get_ydata(), y[order])
    import matplotlib.pyplot as plt

    plt.close(fig)
