"""Study axes as data: every axis of the registry is a vectorised axis of one compiled call, a
point inside a sweep equals its solo run, new values never recompile, columns follow the sweep."""

import numpy as np
import pytest
from contracts import SweepPoint, SweepPointContract, point_metrics
from tests_support import base_config

from jaxugv.results import axes as ax
from jaxugv.results.store import read_csv
from jaxugv.runtime import chunks as study_module
from jaxugv.studies.build import study_batch
from jaxugv.studies.config import ConfigError, validate
from jaxugv.studies.run import run

SWEEP = {  # every axis but the SPEC §9 ones and disturbance.tau, two values each
    "Tp": [0.08, 0.12],
    "u_max": [15.0, 20.0],
    "formation_radius": [2.0, 3.0],
    "topology_radius": [2.0, 10.0],
    "w_scale": [0.5, 2.0],
    "disturbance.period": [0.05, 0.1],
}


def _cfg(**overrides):
    cfg = base_config(
        scenario="nominal",
        seed=7,
        n_agents=3,
        t_stop=0.3,
        plots=False,
        progress=False,
        topology="radius",
        master_ref=[10.0, 0.0, 0.5],
        chunk_size=1,  # solo runs (one lane) share the sweep's compiled shape
    )
    cfg["apf"] = {"radius": 3.5, "intensity": 10.0, "placement": "prediction"}
    cfg["disturbance"] = {"kind": "piecewise", "period": 0.1, "tau": 1.0, "shared": False}
    for key, value in overrides.items():
        *parents, leaf = key.split(".")
        node = cfg
        for p in parents:
            node = node[p]
        node[leaf] = value
    return cfg


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep")
    misses = study_module.compiled_batch.cache_info().misses
    result = run(_cfg(**SWEEP), out)
    assert study_module.compiled_batch.cache_info().misses == misses + 1  # one compiled call
    return out, result


def test_every_swept_axis_is_a_column_after_the_spec_columns(sweep):
    out, result = sweep
    rows = read_csv(out / "metrics.csv")
    assert len(rows) == 2**6 * 3 and result["computed_chunks"] == 64
    header = list(rows[0])
    spec = header.index("status")
    swept = [ax.BY_KEY[k].column for k in SWEEP]
    assert header[spec + 1 : spec + 1 + len(swept)] == swept  # SPEC §14: after §9's columns
    assert {float(r["Tp"]) for r in rows} == {0.08, 0.12}
    assert {float(r["disturbance_period"]) for r in rows} == {0.05, 0.1}
    loaded = result["results"]
    assert set(swept) <= set(loaded.coords)
    assert loaded.select(Tp=0.12, formation_radius=2.0).n_points == 2**4


GAUSS_MARKOV = {"disturbance.kind": "gauss_markov"}
SOLVER_TOL = 1e-10  # solver.tol: two solvers' roots of the same residual agree to it


@pytest.fixture(scope="module")
def tau_sweep(tmp_path_factory):
    """The Gauss-Markov correlation time, the one axis SWEEP leaves out (another plant)."""
    return run(
        _cfg(**GAUSS_MARKOV, **{"disturbance.tau": [0.05, 0.5]}), tmp_path_factory.mktemp("tau")
    )


@pytest.fixture(
    params=[("registry", 0), ("registry", 37), ("registry", 63), ("tau", 1)],
    ids=lambda p: f"{p[0]}-{p[1]}",
)
def sweep_point(request, sweep, tau_sweep):
    """Points of the registry sweep and of the tau sweep, alone (chunk width 1 in both). The tau
    point is solved as in its sweep: bit for bit. A registry point at Tp = 0.08 is not:
    ``solver.segments: auto`` takes the segments from the study's longest horizon (0.12 s: 2
    segments), so alone it is single shooting, the same roots to the solver's ``tol`` (1e-10;
    point 0's states differ by 3e-12). Points 37 and 63 (Tp = 0.12) are bit for bit."""
    axes, index = request.param
    result, fixed, keys, rtol = {
        "registry": (sweep[1], {}, SWEEP, SOLVER_TOL),
        "tau": (tau_sweep, GAUSS_MARKOV, ["disturbance.tau"], 0.0),
    }[axes]
    coords = {k: result["points"][index].coords[k] for k in keys}
    if axes == "registry" and coords["Tp"] == max(SWEEP["Tp"]):
        rtol = 0.0  # the sweep's segments
    solo = lambda d: point_metrics(run(_cfg(**fixed, **coords), d), 0)
    return SweepPoint(point_metrics(result, index), solo, rtol)


class TestSweepPoint(SweepPointContract):
    pass


def test_new_values_of_every_axis_never_recompile(sweep, tmp_path):
    shifted = {k: [v * 1.1 for v in values] for k, values in SWEEP.items()}
    misses = study_module.compiled_batch.cache_info().misses
    run(_cfg(**shifted), tmp_path)
    assert study_module.compiled_batch.cache_info().misses == misses


def test_the_tau_axis_is_a_coordinate_and_changes_the_plant(tau_sweep):
    assert [p.coords["disturbance.tau"] for p in tau_sweep["points"]] == [0.05, 0.5]
    theta = tau_sweep["results"].metrics["err_theta"]
    assert not np.allclose(theta[0], theta[1])  # tau changes the plant disturbance: the run


def test_axes_that_do_not_apply_collapse_to_one_lane():
    # ideal has no disturbance: w_scale and disturbance.period repeat it; plain NMPC ignores gamma
    study = validate(
        _cfg(
            scenario=["ideal", "nominal"],
            gamma=[4.0, 10.0],
            w_scale=[0.5, 1.0],
            **{"disturbance.period": [0.1, 0.2]},
        )  # fmt: skip
    )
    batch = study_batch(study)
    assert len(batch.points) == 16 and len(batch.first) == 1 + 4
    ideal = [p for p in batch.points if p.scenario == "ideal"]
    assert {p.w_scale for p in ideal} == {None} and {p.disturbance_period for p in ideal} == {None}


def test_link_radius_applies_only_to_the_radius_topology_and_points_are_checked():
    star = validate(_cfg(topology="star", topology_radius=[2.0, 5.0, 10.0]))
    assert len(study_batch(star).first) == 1  # star links: the radius changes nothing
    radius = validate(_cfg(topology_radius=[2.0, 5.0, 10.0]))
    assert len(study_batch(radius).first) == 3
    from jaxugv.studies.build import make_point, point_params

    single = validate(_cfg(topology="star"))  # make_point fills the study's single values
    with pytest.raises(ConfigError, match="'gamma' = -2"):
        make_point(0, single, scenario="robust", gamma=-2.0, seed=1)
    with pytest.raises(ValueError, match="needs a seed"):
        point_params(single, make_point(0, single, scenario="nominal", seed=None))
