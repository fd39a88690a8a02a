"""Where the min-max game pays (jaxugv.studies.minmax, experiments/minmax.py): the regimes'
configs, the critical gamma against its closed form, every row against the definitions of the
worst-case study, the game's w* against a re-simulation of the attack's worst run, the report,
resume and refusals."""

import csv
import dataclasses
import json
import re
from pathlib import Path

import numpy as np
import pytest
from contracts import Finished, ResumeContract
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

import jaxugv
from jaxugv.analysis.worstcase import sequence_problem
from jaxugv.options import ConfigError
from jaxugv.studies import minmax as study
from jaxugv.studies import worstcase
from jaxugv.studies.build import study_batch
from jaxugv.studies.config import validate
from jaxugv.studies.falsify import lane_params


def composed(*overrides: str) -> dict:
    with initialize_config_dir(config_dir=str(Path(__file__).parents[1] / "conf"),
                               version_base="1.3"):  # fmt: skip
        cfg = compose("minmax", overrides=list(overrides))
    return OmegaConf.to_container(cfg, resolve=True)


SMALL = ("t_stop=0.5", "minmax.gamma_factors=[1.5,4]", "minmax.damages=[tracking]",
         "minmax.w_scales=[2]", "worstcase.restarts=2", "worstcase.iterations=3",
         "worstcase.mc_samples=4", "worstcase.intervals=4", "plots=false")  # fmt: skip
TUNED = {"Q": [20000.0, 500.0, 200.0], "R": [10.0, 15.0], "P": [30.0, 50.0, 50.0], "gamma": "inf"}
CONTROLLERS = ["plain", "game", "game", "tuned"]


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """The study over 4 regimes (tracking and regulation, unbounded and bounded player) of one
    UGV, plain NMPC, the game at 1.5 and 4 gamma_c, and hand-made tuned weights."""
    out = tmp_path_factory.mktemp("minmax")
    tuned = out / "tuning.json"
    tuned.write_text(json.dumps({"weights_final": TUNED}))
    cfg = composed(*SMALL, f"minmax.tuned={tuned}")
    return cfg, out, study.run(cfg, out)


@pytest.mark.slow
def test_one_row_per_regime_and_controller(small):
    cfg, out, res = small
    rows = res["rows"]
    names = [r.name for r in study.MinmaxOptions.from_config(cfg).regimes()]
    assert len(names) == 4 and [row["regime"] for row in rows] == [
        n for n in names for _ in range(4)
    ]
    assert [row["controller"] for row in rows] == CONTROLLERS * 4
    for row in rows:
        if row["controller"] == "game":  # gamma = f gamma_c, the regime's critical gamma
            assert row["gamma"] == pytest.approx(row["gamma_factor"] * row["gamma_c"], rel=1e-12)
            assert row["gamma_factor"] in (pytest.approx(1.5), pytest.approx(4.0))
        else:
            assert row["gamma"] == np.inf  # the tuned weights' gamma went to infinity
    with open(out / study.TABLE, newline="") as fh:
        table = list(csv.DictReader(fh))
    assert tuple(table[0]) == study.COLUMNS and len(table) == len(rows)


@pytest.mark.slow
def test_every_row_keeps_the_worst_case_studys_definitions(small):
    rows = small[2]["rows"]
    for row in rows:
        assert row["status"] == "converged"  # 1.5 gamma_c over 0.5 s: no lane diverges
        for other in ("attack", "mc_worst", "game_wstar", "undisturbed"):
            assert row["worst"] >= row[other]  # the worst known is the largest of the sources
        assert row["added"] == row["worst"] - row["undisturbed"]
    for name in dict.fromkeys(row["regime"] for row in rows):
        mine = [row for row in rows if row["regime"] == name]
        plain = mine[0]
        assert plain["worst_vs_plain"] == 0.0
        for row in mine:
            assert row["worst_vs_plain"] == pytest.approx(row["worst"] / plain["worst"] - 1, 1e-12)
            assert row["added_vs_plain"] == pytest.approx(row["added"] / plain["added"] - 1, 1e-12)


@pytest.mark.slow
def test_regulation_has_no_undisturbed_damage_and_tracking_has(small):
    """From the reference, at rest, the undisturbed closed loop never leaves it (zero error, zero
    costate, zero control): its damage is exactly 0, for every controller."""
    for row in small[2]["rows"]:
        if row["start"] == "regulation":
            assert row["undisturbed"] == 0.0 and row["worst"] > 0.0
        else:
            assert row["undisturbed"] > 1e3  # the 5 m transient to the reference


@pytest.mark.slow
def test_the_regimes_configs(small):
    cfg = small[0]
    opts = study.MinmaxOptions.from_config(cfg)
    for regime in opts.regimes():
        sub = study.regime_config(cfg, regime)
        assert sub["worstcase"]["damage"] == regime.damage and sub["Tp"] == regime.Tp
        w_bar = np.asarray(cfg["w_bar"]) * regime.w_scale
        if regime.player == "bounded":
            np.testing.assert_array_equal(sub["w_bound"], w_bar)  # the plant's own box
        else:
            assert sub["w_bound"] is None
        if regime.start == "regulation":
            assert sub["start"] == "slots" and sub["master_ref"] == [5.0, 0.0, 0.0]  # the start
        else:
            assert sub["master_ref"] == cfg["master_ref"] and sub["start"] == cfg["start"]


@pytest.mark.parametrize(
    "heading, limit", [(np.pi / 6, 15.0 / np.cos(np.pi / 6) ** 2), (0.0, 15.0)]
)
def test_the_critical_gamma_tends_to_its_closed_form(heading, limit):
    """As Tp grows the game's Riccati equations have a solution only for gamma > R22 (theta) and
    gamma > R11 / cos^2(theta_ref) (x-v, SPEC §11): 20 at pi/6, 15 (both) at 0."""
    s = validate(composed("n_agents=1", f"master_ref=[10,0,{heading}]"))
    long = dataclasses.replace(s, axes={**s.axes, "Tp": (40.0,)})
    assert study.critical_gamma(long) == pytest.approx(limit, rel=2e-3)
    assert study.critical_gamma(s) < 0.5 * limit  # short horizons need far less


@pytest.mark.slow
def test_the_game_predicts_its_w_star_on_the_attacks_worst_run(small):
    """``wstar_on_attack`` is the game's w* of a fresh simulation of the attack's best profile
    (worst_disturbance.npz), and the row's cosine and rms ratio are computed from them."""
    cfg, out, res = small
    plan = res["plans"][0]  # tracking, unbounded
    batch = study_batch(validate(plan.controllers))
    npz = np.load(out / "regimes" / plan.regime.name / worstcase.PROFILES)
    rows = [row for row in res["rows"] if row["regime"] == plan.regime.name]
    for lane, point in enumerate(batch.first):
        params = lane_params(batch, lane)
        problem = sequence_problem(batch.problem)
        traj = jaxugv.simulate(problem, params._replace(w_sequence=npz["attack"][point]))
        np.testing.assert_allclose(npz["wstar_on_attack"][point], traj.w_star, atol=1e-12)
        if rows[lane]["controller"] == "plain":
            assert np.all(traj.w_star == 0) and np.isnan(rows[lane]["wstar_cosine"])
            continue
        T = traj.w_star.shape[0]
        attack = np.asarray(npz["attack"][point])[np.arange(T) * 4 // T]  # K = 4 intervals
        a, b = np.linalg.norm(traj.w_star), np.linalg.norm(attack)
        cosine = np.sum(np.asarray(traj.w_star) * attack) / (a * b)
        assert rows[lane]["wstar_cosine"] == pytest.approx(cosine, rel=1e-9)
        assert rows[lane]["wstar_rms_ratio"] == pytest.approx(a / b, rel=1e-9)


@pytest.mark.slow
def test_the_bounded_player_predicts_within_the_plants_box(small):
    for row in small[2]["rows"]:
        if row["controller"] == "game" and row["player"] == "bounded":
            assert row["wstar_clipped"] == 0.0


@pytest.mark.slow
def test_the_report_names_where_the_game_pays(small):
    cfg, out, res = small
    text = (out / study.REPORT).read_text()
    found = res["findings"]
    assert len(found) == 4
    for f in found:
        mine = [row for row in res["rows"] if row["regime"] == f["regime"]]
        games = [row["worst"] for row in mine if row["controller"] == "game"]
        change = min(games) / mine[0]["worst"] - 1
        want = "pays" if change <= -0.01 else "costs" if change >= 0.01 else "even"
        assert f["best_game"] == min(games) and f["verdict"] == want
        assert text.count(f"| {f['regime']} |") == 1
    pays = [f["regime"] for f in found if f["verdict"] == "pays"]
    assert f"below plain NMPC's) in {len(pays)} of 4 regimes" in text
    assert [study.verdict(c) for c in (-0.02, -0.005, 0.005, 0.02, np.inf)] == [
        "pays", "even", "even", "costs", "diverges"]  # fmt: skip
    fig = study.figure(res["rows"])
    assert sum(ax.get_visible() for ax in fig.axes) == 4


@pytest.fixture
def finished_study(small):
    """Every regime's worst-case study is resumed: no attack is computed again."""
    cfg, out, _ = small
    return Finished(out, (study.TABLE,), lambda d: study.run(cfg, d), (worstcase, "attack_chunk"))


@pytest.mark.slow
class TestResume(ResumeContract):
    pass


@pytest.mark.parametrize(
    "override, key",
    [
        ("minmax.gamma_factors=[0.9,2]", "minmax.gamma_factors"),
        ("minmax.starts=[hover]", "minmax.starts"),
        ("minmax.players=[bounded,bounded]", "minmax.players"),
        ("minmax.Tp=[-1]", "minmax.Tp"),
        ("minmax.tuned=/nonexistent/tuning.json", "minmax.tuned"),
        ("+minmax.gama=2", "minmax.gama"),
        ("minmax.damages=[min_distance]", "worstcase.damage"),  # one UGV has no pairs
    ],
)
def test_bad_options_are_refused_by_name_before_compiling(tmp_path, no_compile, override, key):
    with pytest.raises(ConfigError, match=re.escape(key)):
        study.run(composed(*SMALL, override), tmp_path)


@pytest.mark.parametrize("override", ["gamma=5", "scenario=robust", "Tp=0.2", "w_scale=2",
                                      "w_bound=[1,1]", "worstcase.damage=final_error",
                                      "shard=1", "parquet=true"])  # fmt: skip
def test_keys_it_does_not_read_are_refused(override):
    from jaxugv.studies import overrides

    key = override.split("=")[0]
    with pytest.raises(ConfigError, match=re.escape(f"'{key}'")):
        overrides.check([override], composed(), study.KEYS, groups=("model",))


def test_the_yaml_defaults_are_the_fields_defaults():
    cfg = composed()["minmax"]
    for f in dataclasses.fields(study.MinmaxOptions):
        got = cfg[f.name]
        assert (tuple(got) if isinstance(got, list) else got) == f.default, f.name
