"""The horizon study (experiments/horizon.py) on a tiny configuration: its pieces and its report.

One compiled shape for the whole module: the formation part at Tp = 0.1 and 0.2 in one shared
Problem (``share_problem``), 0.5 s of closed loop, two gammas per player; the single-UGV and
unicycle parts are off (each would be another compiled shape; the default study runs them).
Expected values come from scipy (the Riccati offset), SPEC §11's table (linearised gammas) and
the raw rows of ``horizon.csv`` (the bracket), never from the study's own summary.
"""

from __future__ import annotations

import math

import jax
import numpy as np
import pytest
import tests_support
from conftest import ROOT
from contracts import TAKE_LANES, Finished, ResumeContract
from helpers import riccati_S0
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

import jaxugv
from jaxugv.results.store import read_csv
from jaxugv.studies.config import ConfigError
from jaxugv.studies.horizon import PLAYERS, discretise, grids, run_horizon, theta_offset

TPS = (0.1, 0.2)
GAMMAS = (6.0, 10.0)  # at Tp = 0.1 the unbounded game diverges at 6 and survives at 10


def tiny_config() -> dict:
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = OmegaConf.to_container(compose(config_name="horizon"), resolve=True)
    cfg.pop("hydra", None)
    hz = cfg["horizon"]
    hz["Tp"] = list(TPS)
    hz["formation"].update(t_stop=0.5, gammas=list(GAMMAS), chunk_size=4, share_problem=True)
    hz["single"]["Tp"] = []
    hz["unicycle"]["Tp"] = []
    cfg["compilation_cache"] = tests_support.STUDY_CACHE
    return cfg


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    out = tmp_path_factory.mktemp("horizon")
    cfg = tiny_config()
    return cfg, out, run_horizon(cfg, out)


def test_discretisation_keeps_5ms_steps_and_segments_of_at_most_0p1s():
    expected = {0.1: (20, 1), 0.2: (40, 2), 0.3: (60, 3), 0.5: (100, 5), 1.0: (200, 10)}
    for tp, want in expected.items():
        assert discretise(tp, 0.005, 0.1) == want
    assert discretise(2.0, 0.005, 0.1) == (400, 20)
    assert discretise(0.25, 0.005, 0.1) == (50, 5)  # 3 segments would not divide 50 steps
    per_tp = grids([0.1, 0.2, 1.0], 0.005, 0.1)
    assert [(g.horizon_steps, g.segments, g.tps) for g in per_tp] == [
        (20, 1, (0.1,)),
        (40, 2, (0.2,)),
        (200, 10, (1.0,)),
    ]
    (shared,) = grids([0.1, 0.2, 1.0], 0.005, 0.1, share=True)  # the longest Tp's steps
    assert (shared.horizon_steps, shared.segments, shared.tps) == (200, 10, (0.1, 0.2, 1.0))
    with pytest.raises(ConfigError, match="horizon.Tp"):
        discretise(0.1234, 0.005, 0.1)


def test_analytic_theta_offset_is_an_independent_riccati_integration():
    # SPEC §8, §11: err_theta = -R22 w2 / S(0), -Sdot = Q33 - S^2 / R22, S(Tp) = P33; scipy's
    # DOP853 at 1e-12 against jaxugv.ocp.robust's RK4 flow (2000 steps): agreement to ~1e-10
    Q, R, P = (10000.0, 500.0, 200.0), (15.0, 15.0), (30.0, 50.0, 50.0)
    w2 = float(jaxugv.thesis_disturbance(42)[1])
    for tp in (0.1, 0.5, 1.0, 2.0):
        S, offset = theta_offset(Q, R, P, w2, tp)
        S_ref = float(riccati_S0([[0.0]], [[1.0]], [Q[2]], [R[1]], [P[2]], tp)[0, 0])
        assert S == pytest.approx(S_ref, rel=1e-9)
        assert offset == pytest.approx(-R[1] * w2 / S_ref, rel=1e-9)
    assert theta_offset(Q, R, P, w2, 0.1)[0] == pytest.approx(52.4, abs=0.05)  # SPEC §11
    assert theta_offset(Q, R, P, w2, 2.0)[0] == pytest.approx(math.sqrt(200 * 15), rel=1e-3)


@pytest.mark.slow
def test_report_tables_figures_and_csv_are_written(study):
    cfg, out, res = study
    report = (out / "horizon_report.md").read_text()
    for title in ("## 1. Critical gamma", "## 2. What the bounded", "## 3. Nominal", "## 4. The"):
        assert title in report, title
    for name in ("critical_gamma", "bounded_offsets", "bounded_survivors", "nominal_offsets"):
        png = out / f"horizon_{name}.png"
        assert png.stat().st_size > 1000 and f"![{png.name}]" in report, name
    rows = read_csv(out / "horizon.csv")
    n_lanes = sum(call.results.n_points for call in res["calls"])
    assert len(rows) == 6 * n_lanes
    assert {r["player"] for r in rows} == {"nominal", *PLAYERS}
    assert {float(r["Tp"]) for r in rows} == set(TPS)
    assert {r["status"] for r in rows} <= set(jaxugv.STATUS_NAMES)
    # the nominal rows of the csv are the offsets table's numbers
    for tp in TPS:
        theta = [
            float(r["err_theta"]) for r in rows if r["player"] == "nominal" and float(r["Tp"]) == tp
        ]
        assert len(theta) == 6
        assert f"{np.mean(theta):.5f}" in report


@pytest.mark.slow
def test_analytic_offset_column_and_linearised_gammas(study):
    cfg, _, res = study
    w2 = float(jaxugv.thesis_disturbance(42)[1])
    for tp in TPS:
        nominal = res["summary"]["nominal"][tp]
        S_ref = float(riccati_S0([[0.0]], [[1.0]], [200.0], [15.0], [50.0], tp)[0, 0])
        assert nominal["w2"] == pytest.approx(w2, abs=1e-15)
        assert nominal["analytic"] == pytest.approx(-15.0 * w2 / S_ref, rel=1e-9)
    # linearised critical gammas at the formation's headings, against the independent reference
    # of tests/test_critical_gamma.py (game Riccati escape, certified to 1e-10 relative; x-v:
    # 1/gamma = cos^2 / R11 + kappa(Tp), so at most 1e-10 / cos^2 = 2e-10 at these headings)
    from helpers import (
        THESIS_P,
        THESIS_Q,
        THESIS_R,
        spec_formation_headings,
        theta_critical_gamma_closed_form,
        xv_critical_gammas,
    )

    (Q, R, P), lin = (THESIS_Q, THESIS_R, THESIS_P), res["linear"]
    fm = cfg["horizon"]["formation"]
    heads = spec_formation_headings(fm["master_ref"], cfg["n_agents"], cfg["formation_radius"])
    np.testing.assert_allclose(lin["headings"], heads, rtol=0, atol=1e-12)  # SPEC §5
    for tp in TPS:
        theta = theta_critical_gamma_closed_form(Q[2], R[1], P[2], tp)
        assert lin["theta"][tp] == pytest.approx(theta, rel=1e-10), tp
        xv = xv_critical_gammas(Q[0], Q[1], R[0], P[0], P[1], tp, heads, tol=1e-10)
        np.testing.assert_allclose(lin["xv"][tp], xv, rtol=3e-10, err_msg=f"Tp={tp}")
    assert lin["theta_inf"] == R[1]  # the Tp -> inf limits (SPEC §11)
    np.testing.assert_allclose(lin["xv_inf"], R[0] / np.cos(heads) ** 2, rtol=1e-14)
    assert lin["theta"][0.2] > lin["theta"][0.1]  # the critical gamma grows with Tp


@pytest.mark.slow
def test_critical_bracket_is_consistent_with_the_diverged_lanes(study):
    _, out, res = study
    rows = read_csv(out / "horizon.csv")
    brackets = res["summary"]["brackets"]
    finite = 0
    for tp in TPS:
        for player in PLAYERS:
            lanes: dict[float, bool] = {}  # gamma -> any agent diverged, from the raw rows
            for r in rows:
                if r["player"] == player and float(r["Tp"]) == tp:
                    g = float(r["gamma"])
                    lanes[g] = lanes.get(g, False) or r["status"] == "diverged"
            survived = [g for g, d in lanes.items() if not d]
            hi = min(survived) if survived else math.nan
            below = [g for g, d in lanes.items() if d and not g > hi]
            lo = max(below) if below else math.nan
            got_lo, got_hi, above = brackets[(player, tp)]
            np.testing.assert_equal((got_lo, got_hi), (lo, hi))
            assert above == sorted(g for g, d in lanes.items() if d and g > hi)
            if np.isfinite(lo) and np.isfinite(hi):  # refined: gammas strictly inside
                finite += 1
                first = [float(g) for g in GAMMAS]
                refined = sorted(set(lanes) - set(first))
                assert refined, (player, tp)
                lo0 = max(g for g in first if lanes[g] and g < hi)
                assert all(lo0 < g < min(g for g in first if not lanes[g]) for g in refined)
    assert finite >= 1  # the tiny grid does bracket at least one (player, Tp)
    # the unbounded player at Tp = 0.1 diverges at 6 and survives at 10 (SPEC §3: ~7 to 8)
    assert 6.0 <= brackets[("unbounded", 0.1)][0] < brackets[("unbounded", 0.1)][1] <= 10.0


@pytest.fixture
def finished_study(study):
    """Every call (the grid and the critical-gamma refinements) is read back from its store."""
    cfg, out, _ = study

    def check(again):
        assert "## 3. Nominal" in (again / "horizon_report.md").read_text()

    rerun = lambda d: run_horizon(cfg, d)
    return Finished(out, ("horizon.csv",), rerun, TAKE_LANES, ("horizon_report.md",), check)


@pytest.mark.slow
class TestResume(ResumeContract):
    pass


@pytest.mark.parametrize(
    "part, key, value, named",
    [
        (None, "Tp", [0.1, 0.1234], "horizon.Tp"),  # 0.1234 s is no whole number of 5 ms steps
        ("formation", "w_bound", [0.2], "horizon.formation.w_bound"),  # one bound, two channels
    ],
)
def test_bad_horizon_keys_are_refused_before_compiling(
    no_compile, tmp_path, part, key, value, named
):
    cfg = tiny_config()
    (cfg["horizon"] if part is None else cfg["horizon"][part])[key] = value
    jax.clear_caches()  # no executable cached by an earlier test: every compile is seen
    with pytest.raises(ConfigError, match=named):  # no_compile: a compile raises instead
        run_horizon(cfg, tmp_path / "out")
    assert not any(tmp_path.iterdir()), "a refused config wrote results"
