"""End to end: experiments/run.py writes metrics.csv (SPEC §9 columns) and the figures."""

import subprocess
import sys

import numpy as np
import pytest
from conftest import ROOT
from tests_support import base_config

from experiments.config import ConfigError
from experiments.results import COLUMNS, read_csv
from experiments.run import run

SPEC_COLUMNS = (
    "scenario,gamma,apf_radius,apf_intensity,seed,agent,err_x,err_v,err_theta,consumption,"
    "min_distance,status"
).split(",")


def test_list_axes_are_one_batch_with_one_row_per_point_and_agent(tmp_path):
    cfg = base_config(
        scenario=["ideal", "nominal", "robust"],
        gamma=[10.0, 25.0],
        seed=[1, 2],
        n_agents=2,
        t_stop=0.5,
        plots=False,
    )
    result = run(cfg, tmp_path)
    rows = read_csv(tmp_path / "metrics.csv")
    assert list(rows[0].keys())[: len(SPEC_COLUMNS)] == SPEC_COLUMNS
    assert set(COLUMNS) == set(rows[0].keys())
    assert len(rows) == 3 * 2 * 2 * 2  # scenario x gamma x seed x agents
    for row in rows:
        if row["scenario"] == "robust":
            assert float(row["gamma"]) in (10.0, 25.0)
        else:
            assert row["gamma"] == "inf"
        assert (row["seed"] == "") == (row["scenario"] == "ideal")
        assert row["status"] in ("converged", "not_converged", "diverged")
    # the same point solved alone gives the same numbers (batching changes nothing)
    solo = run(
        base_config(scenario="robust", gamma=25.0, seed=2, n_agents=2, t_stop=0.5, plots=False),
        tmp_path / "solo",
    )
    point = next(
        p for p in result["points"] if p.scenario == "robust" and p.gamma == 25.0 and p.seed == 2
    )
    batch_rows = [r for r in result["rows"] if r["point"] == point.index]
    for a, b in zip(batch_rows, solo["rows"]):
        for key in ("err_x", "err_v", "err_theta", "consumption"):
            assert abs(a[key] - b[key]) <= 1e-12 * max(1.0, abs(b[key])), key


def test_apf_axes_and_keys(tmp_path):
    cfg = base_config(
        scenario="robust",
        gamma=10.0,
        seed=42,
        n_agents=3,
        t_stop=0.3,
        plots=False,
        apf={"radius": [1.0, 3.5], "intensity": [None, 25.0], "placement": "cost"},
        topology="radius",
    )
    result = run(cfg, tmp_path)
    rows = read_csv(tmp_path / "metrics.csv")
    assert len(rows) == 2 * 2 * 3
    coords = {(r["apf_radius"], r["apf_intensity"]) for r in rows}
    # APF off is one coordinate per radius value (empty cells), APF on carries r and m
    assert coords == {("", ""), ("1.0", "25.0"), ("3.5", "25.0")}
    for row in rows:
        assert float(row["min_distance"]) >= 0.0 and int(float(row["close_samples"])) >= 0
    assert result["points"][0].apf_intensity is None


def test_config_errors_before_compiling(tmp_path):
    with pytest.raises(ConfigError, match="'horizon_steps'"):
        run(base_config(horizon_steps=0), tmp_path)
    assert not (tmp_path / "metrics.csv").exists()


@pytest.mark.slow
def test_cli_single_ugv_reaches_reference(tmp_path):
    cmd = [
        sys.executable,
        str(ROOT / "experiments" / "run.py"),
        "scenario=ideal",
        "n_agents=1",
        "master_ref=[20,0,0.5235987755982988]",
        f"hydra.run.dir={tmp_path}",
    ]
    subprocess.run(cmd, check=True, cwd=tmp_path, capture_output=True, timeout=600)
    rows = read_csv(tmp_path / "metrics.csv")
    assert len(rows) == 1 and rows[0]["status"] == "converged"
    err = np.array([float(rows[0][k]) for k in ("err_x", "err_v", "err_theta")])
    assert np.all(np.abs(err) < 1e-6)
    pngs = sorted(p.name for p in tmp_path.glob("*.png"))
    assert any(n.startswith("trajectory_") for n in pngs)
    assert any(n.startswith("controls_") for n in pngs)


def test_cli_reports_bad_value(tmp_path):
    cmd = [
        sys.executable,
        str(ROOT / "experiments" / "run.py"),
        "Tp=-1",
        f"hydra.run.dir={tmp_path}",
    ]
    proc = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0
    assert "'Tp' = -1" in proc.stderr + proc.stdout
