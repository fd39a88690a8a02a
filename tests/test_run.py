"""End to end: experiments/run.py writes metrics.csv (SPEC §9 columns) and the figures."""

import subprocess
import sys

import jax
import numpy as np
import pytest
from conftest import ROOT
from contracts import SweepPoint, SweepPointContract, point_metrics
from tests_support import base_config

import jaxugv
from jaxugv.models.dynamics import THESIS
from jaxugv.results.store import csv_columns, read_csv
from jaxugv.sim.metrics import metric_names
from jaxugv.studies.config import ConfigError
from jaxugv.studies.run import run

SPEC_COLUMNS = (
    "scenario,gamma,apf_radius,apf_intensity,seed,agent,err_x,err_v,err_theta,consumption,"
    "min_distance,status"
).split(",")


LIST_AXES = dict(n_agents=2, t_stop=0.5, plots=False)


@pytest.fixture(scope="module")
def list_axes(tmp_path_factory):
    """scenario x gamma x seed: 3 x 2 x 2 points, 2 agents, one batch."""
    out = tmp_path_factory.mktemp("list_axes")
    cfg = base_config(scenario=["ideal", "nominal", "robust"], gamma=[10.0, 25.0], seed=[1, 2])
    return out, run({**cfg, **LIST_AXES}, out)


@pytest.mark.slow
def test_list_axes_are_one_batch_with_one_row_per_point_and_agent(list_axes):
    out, result = list_axes
    rows = read_csv(out / "metrics.csv")
    assert list(rows[0].keys())[: len(SPEC_COLUMNS)] == SPEC_COLUMNS
    assert set(csv_columns(metric_names(THESIS))) == set(rows[0].keys())  # the thesis model's
    assert len(rows) == 3 * 2 * 2 * 2  # scenario x gamma x seed x agents
    for row in rows:
        if row["scenario"] == "robust":
            assert float(row["gamma"]) in (10.0, 25.0)
        else:
            assert row["gamma"] == "inf"
        assert (row["seed"] == "") == (row["scenario"] == "ideal")
        assert row["status"] in ("converged", "not_converged", "diverged")


@pytest.fixture
def sweep_point(list_axes):
    """robust, gamma 25, seed 2 of the SPEC §9 axes' sweep, alone: a batch of 1, not 12, whose
    lane takes the same values (gamma and the seed's draw are lane values): bit for bit."""
    _, result = list_axes
    point = next(
        p for p in result["points"] if p.scenario == "robust" and p.gamma == 25.0 and p.seed == 2
    )
    solo_cfg = {**base_config(scenario="robust", gamma=25.0, seed=2), **LIST_AXES}
    solo = lambda d: point_metrics(run(solo_cfg, d), 0)
    return SweepPoint(point_metrics(result, point.index), solo)


@pytest.mark.slow
class TestSweepPoint(SweepPointContract):
    pass


def _start_spacing(n_agents: int) -> float:
    """The closest pair at t = 0: the model's initial states, in the plane ``(x, x tan theta)``."""
    s0 = jaxugv.THESIS.initial_states(n_agents)
    p = np.stack([s0[:, 0], s0[:, 0] * np.tan(s0[:, 2])], axis=-1)
    d = np.linalg.norm(p[:, None] - p[None], axis=-1)
    return float(d[~np.eye(n_agents, dtype=bool)].min())


@pytest.mark.slow
def test_the_apf_keeps_the_formation_apart_and_its_axes_are_keys(tmp_path):
    """The APF (``plant`` placement: the force pushes the real vehicle) keeps the agents further
    apart than the same study without it (same seed, same everything else; one batch).

    Why, from the sign of the force: the thesis formation starts at rest on the x axis, 0.1 m
    apart (``(5, 0, 0), (5.1, 0, 0), ...``), every pair within the radius (topology ``radius``:
    all linked). On agent i the field adds ``F_x,i = m sum_j exp(-d_ij) sign(x_i - x_j)`` to
    ``xdot``: ``m (S(i) - S(N-1-i))`` with ``S(n) = sum_{k<=n} exp(-0.1 k)`` increasing, so every
    gap ``x_{i+1} - x_i`` opens at ``m (exp(-0.1 (i+1)) + exp(-0.1 (N-1-i))) >= 2 m exp(-0.3)``
    (~37 m/s at m = 25, a velocity acting at once), while from rest the bounded controls move a
    pair by at most ``|u1 cos(theta) + w1| Ts^2 ~ 2 mm`` in a sample. The planar distance is at
    least the x gap, so after one sample every pair is ~0.37 m further apart, and the field, the
    stronger the closer they are, keeps them so: with it no pair comes closer than at t = 0,
    and the pairs leave the safety radius (0.5 m) within a few samples. Without it nothing
    opens the gaps that fast: the references (slots around the moving master) first bring a
    pair closer than it started, and the agents stay within 0.5 m of another for tens of
    samples. (A sign error makes the field attract: closer than at the start.)
    """
    n_agents, m = 6, 25.0
    cfg = base_config(
        scenario="robust",
        gamma=10.0,
        seed=42,
        n_agents=n_agents,
        t_stop=1.0,
        plots=False,
        apf={"radius": [1.0, 3.5], "intensity": [None, m], "placement": "plant"},
        topology="radius",
    )
    result = run(cfg, tmp_path)
    rows = read_csv(tmp_path / "metrics.csv")
    assert len(rows) == 2 * 2 * n_agents
    # APF off is one coordinate per radius value (empty cells), APF on carries r and m
    coords = {(r["apf_radius"], r["apf_intensity"]) for r in rows}
    assert coords == {("", ""), ("1.0", str(m)), ("3.5", str(m))}
    assert result["points"][0].apf_intensity is None
    assert {r["status"] for r in rows} == {"converged"}  # the metrics are the model's answer

    closest: dict = {}  # (radius, intensity) -> per agent [min_distance, close_samples]
    for r in rows:
        per_agent = closest.setdefault((r["apf_radius"], r["apf_intensity"]), {})
        value = (float(r["min_distance"]), int(float(r["close_samples"])))
        assert per_agent.setdefault(int(r["agent"]), value) == value  # off: one lane twice
    start = _start_spacing(n_agents)
    off = np.array([closest[("", "")][a] for a in range(n_agents)])
    # without the field the formation's closest approach is after t = 0: closer than it started
    assert off[:, 0].min() < start - 1e-3, off[:, 0]
    for radius in ("1.0", "3.5"):
        on = np.array([closest[(radius, str(m))][a] for a in range(n_agents)])
        # the field on: never closer than at t = 0 (the minimum is the first sample) ...
        np.testing.assert_allclose(on[:, 0], start, rtol=1e-12)
        assert on[:, 0].min() > off[:, 0].min() and np.all(on[:, 0] >= off[:, 0])
        # ... and every agent is near another for fewer samples (t = 0 counts for both)
        assert np.all(on[:, 1] >= 1) and np.all(on[:, 1] < off[:, 1]), (on[:, 1], off[:, 1])


def test_config_errors_before_compiling(no_compile, tmp_path):
    jax.clear_caches()  # no executable cached by an earlier test: every compile is seen
    with pytest.raises(ConfigError, match="'horizon_steps'"):
        run(base_config(horizon_steps=0), tmp_path)
    assert not any(tmp_path.iterdir()), "a refused config wrote results"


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
