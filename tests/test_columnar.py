"""The columnar study layer (issue 25, item 4) equals the point-by-point definitions it replaced:
the cross product against ``normalise`` of every point, the distinct lanes against a dict of
keys, the lane parameters against their formulas (the thesis draw from its own RandomState), the
chunked ``metrics.csv`` against the row dicts, the batched bootstrap against one draw."""

import csv
import itertools
import math

import numpy as np
import pytest
from tests_support import base_config

from jaxugv.analysis.montecarlo import bootstrap_mean_ci
from jaxugv.formation.shapes import start_states
from jaxugv.models.model import get_model
from jaxugv.results import axes as ax
from jaxugv.results import store
from jaxugv.studies import run as run_study
from jaxugv.studies.build import (
    PointTable,
    StudyPoint,
    lane_params,
    point_params,
    study_batch,
    study_points,
    unique_points,
)
from jaxugv.studies.config import validate


def _study(kind="piecewise", topology="radius", **overrides):
    """Every axis swept (two or three values), every scenario, the APF on and off."""
    cfg = base_config(
        scenario=["ideal", "nominal", "robust"],
        gamma=[5.0, 25.0],
        seed=[3, 1, 3],  # a repeated seed: one draw, two points
        n_agents=3,
        Tp=[0.1, 0.2],
        formation_radius=[2.0, 3.0],
        topology="radius" if topology == "radius" else "star",
        topology_radius=[4.0, 6.0],
        w_scale=[0.5, 1.0],
        start="slots",
    )
    cfg["apf"] = {**cfg["apf"], "radius": [1.0, 2.0], "intensity": [None, 0.5]}
    cfg["disturbance"] = {**cfg["disturbance"], "kind": kind, "period": [0.5, 1.0]}
    cfg["disturbance"]["tau"] = [0.2, 1.0]
    cfg.update(overrides)
    return validate(cfg)


@pytest.mark.parametrize("kind", ["piecewise", "gauss_markov", "constant"])
@pytest.mark.parametrize("topology", ["radius", "star"])
def test_the_cross_product_is_normalise_of_every_point(kind, topology):
    study = _study(kind, topology)
    keys = [axis.key for axis in ax.AXES]
    product = itertools.product(*(study.values(k) for k in keys))
    expected = [ax.normalise(dict(zip(keys, v)), study.settings) for v in product]
    table = study_points(study)
    assert len(table) == len(expected) == math.prod(len(study.values(k)) for k in keys)
    for i in (0, 1, 7, len(table) // 3, len(table) - 1, *range(0, len(table), 97)):
        point = table[i]
        assert point.index == i and point.coords == expected[i]
        assert all(type(point.coords[k]) is type(expected[i][k]) for k in keys)  # noqa: E721


def test_every_axis_declares_what_its_applicability_reads():
    """An axis' ``applies`` gives the same answer whatever the point keys it does not declare."""
    study = _study()
    rng = np.random.default_rng(0)
    keys = [axis.key for axis in ax.AXES]
    points = list(itertools.product(*(study.values(k) for k in keys)))
    for axis in ax.AXES:
        for values in (points[j] for j in rng.integers(0, len(points), 40)):
            point = dict(zip(keys, values))
            other = dict(zip(keys, points[rng.integers(len(points))]))
            other.update({k: point[k] for k in axis.reads})  # only the declared keys kept
            assert axis.applies(point, study.settings) == axis.applies(other, study.settings)


def test_distinct_lanes_equal_a_dict_of_point_keys():
    study = _study()
    table = study_points(study)
    lane_of, first, inverse = {}, [], []
    for i in range(len(table)):
        key = tuple(table[i].coords[a.key] for a in ax.AXES)
        if key not in lane_of:
            lane_of[key] = len(first)
            first.append(i)
        inverse.append(lane_of[key])
    got_first, got_inverse = unique_points(table)
    assert got_first.tolist() == first and got_inverse.tolist() == inverse
    assert len(first) < len(table)  # the sweep has duplicates to collapse
    listed = [table[i] for i in range(len(table))]  # a plain list of points: the same
    assert [a.tolist() for a in unique_points(listed)] == [first, inverse]
    assert PointTable.of(listed).arrays.keys() == table.arrays.keys()


@pytest.mark.parametrize("kind", ["constant", "per_agent"])
def test_lane_params_are_each_points_formulas(kind):
    study = _study(kind)
    table = study_points(study)
    model = get_model(study.model)
    batch = lane_params(study, table)
    assert batch.s0.shape == (len(table), 3, model.nx)
    for i in range(0, len(table), 41):
        p = table[i]
        one = point_params(study, p)
        for name, value in batch._asdict().items():  # the batch row is the point alone
            assert np.array_equal(value[i], getattr(one, name)), name
        scale = 1.0 if p.w_scale is None else p.w_scale
        w_bar = np.asarray(study.w_bar) * scale
        if p.seed is None:
            assert not batch.w[i].any() and not batch.w_bar[i].any()
        elif kind == "constant":  # SPEC §4: MATLAB's rng(seed); -1 + 2 rand, twice
            rng = np.random.RandomState(p.seed)
            val = np.array([-1 + 2 * rng.random_sample(), -1 + 2 * rng.random_sample()])
            assert np.array_equal(batch.w[i], np.tile(w_bar * val, (3, 1)))
        else:
            rows = [np.random.default_rng([p.seed, a]).uniform(-1, 1, 2) for a in range(3)]
            assert np.array_equal(batch.w[i], w_bar * np.stack(rows))
        robust = p.scenario == "robust"
        assert batch.inv_gamma[i] == (1.0 / p.gamma if robust else 0.0)
        assert batch.apf_intensity[i] == (p.apf_intensity or 0.0)
        assert batch.tp[i] == p.Tp and batch.dist_seed[i] == (p.seed or 0)
        radius = p.formation_radius
        s0 = start_states(model, 3, "slots", radius, study.formation.shape, study.start.spacing)
        assert np.array_equal(batch.s0[i], s0)


def test_a_point_without_a_seed_or_radius_is_named():
    study = _study()
    point = study_points(study)[0]
    with pytest.raises(ValueError, match=r"point 5: scenario 'nominal' needs a seed"):
        point_params(study, StudyPoint(5, {**point.coords, "scenario": "nominal"}))
    bad = {**point.coords, "apf.intensity": 1.0, "apf.radius": None}
    with pytest.raises(ValueError, match=r"point 6: apf_intensity set without apf_radius"):
        point_params(study, StudyPoint(6, bad))


def _results(n_points=7, n_agents=3, seed=0):
    """A small results table with padding (fewer agents on some points), named metrics and
    missing coordinates: what ``metrics.csv`` must write."""
    rng = np.random.default_rng(seed)
    coords = {
        "scenario": np.array(["ideal", "nominal", "robust"] * 3)[:n_points],
        "gamma": np.where(np.arange(n_points) % 3 == 2, 10.0, np.inf),
        "apf_radius": np.where(np.arange(n_points) % 2, 1.5, np.nan),
        "apf_intensity": np.where(np.arange(n_points) % 2, 0.5, np.nan),
        "seed": np.where(np.arange(n_points) % 3 == 0, -1, np.arange(n_points)),
        "study": np.array(["a", "b"] * 4)[:n_points],
        "point": np.arange(n_points),
        "run": np.arange(n_points) // 4,
        "n_agents": np.array([3, 2, 3, 1, 3, 3, 2])[:n_points],
    }
    names = ("err_x", "consumption", "min_distance", "discrepancy")
    metrics = {m: rng.normal(size=(n_points, n_agents)) for m in names}
    metrics["consumption"][0, 0] = np.inf
    metrics["consumption"][1, 1] = 1e-17
    metrics["close_samples"] = rng.integers(0, 9, (n_points, n_agents))  # counts: 3.0 in csv
    metrics["saturated"] = rng.random((n_points, n_agents)) > 0.5  # flags: 0.0 / 1.0
    metrics["status"] = rng.integers(0, 3, (n_points, n_agents))
    metrics["failure"] = rng.integers(0, 3, (n_points, n_agents))
    return store.StudyResults(coords, metrics)


@pytest.mark.parametrize("block", [1, 2, 3, 8192])
def test_metrics_csv_from_the_arrays_equals_the_rows(tmp_path, block):
    results = _results()
    rows = results.to_rows()
    assert len(rows) == 3 + 2 + 3 + 1 + 3 + 3 + 2  # the padding agents are not rows
    store.write_csv(tmp_path / "rows.csv", rows, results.columns)
    reference = [  # the rows as metrics.csv always wrote them: every metric a float or a name
        {**row, **{k: float(row[k]) for k in results.metrics if k not in store.NAMED_METRICS}}
        for row in rows
    ]
    assert rows == reference and all(type(r["saturated"]) is float for r in rows)
    store.write_metrics_csv(tmp_path / "arrays.csv", results, block=block)
    assert (tmp_path / "arrays.csv").read_bytes() == (tmp_path / "rows.csv").read_bytes()
    with open(tmp_path / "arrays.csv", newline="") as fh:
        first = next(csv.DictReader(fh))
    assert first["seed"] == first["apf_radius"] == "" and first["consumption"] == "inf"
    lazy = results.rows(block=block)
    assert len(lazy) == len(rows) and lazy == rows and list(lazy) == rows
    assert [lazy[i] for i in (0, 5, -1, len(rows) - 4)] == [rows[i] for i in (0, 5, -1, -4)]
    assert lazy[3:9] == rows[3:9] and lazy[::-2] == rows[::-2] and lazy[:] == rows
    lazy[0]["agent"] = 99  # a row handed out is a copy: the lazy rows stay the results'
    assert lazy[0] == rows[0]
    with pytest.raises(IndexError):
        lazy[len(rows)]


@pytest.mark.parametrize("shape", [(3, 1), (50, 4), (17, 6)])
def test_the_bootstrap_in_batches_is_one_draw(shape):
    """Batches of resamples draw the same stream: any batch size gives the same interval, and
    that interval is the percentile of resample means computed one resample at a time."""
    rng = np.random.default_rng(5)
    values = rng.normal(size=shape)
    valid = rng.random(shape) > 0.2
    valid[:, 0] = True
    kw = {"n_boot": 301, "confidence": 0.9}
    whole = bootstrap_mean_ci(values, valid, rng=np.random.default_rng(1), max_draws=10**9, **kw)
    for draws in (1, shape[0], 7 * shape[0] + 3):
        batched = bootstrap_mean_ci(
            values, valid, rng=np.random.default_rng(1), max_draws=draws, **kw
        )
        np.testing.assert_allclose(batched, whole, rtol=1e-13, atol=1e-15)
    u = np.random.default_rng(1).random((301, shape[0]))
    for c in range(shape[1]):
        ok = values[valid[:, c], c]
        k = len(ok)
        if k == 0:
            assert np.isnan(whole[0][c])
            continue
        means = ok[np.minimum((u[:, :k] * k).astype(int), k - 1)].mean(axis=1)
        expected = np.quantile(means, [0.05, 0.95])
        np.testing.assert_allclose([whole[0][c], whole[1][c]], expected, rtol=1e-12)


def test_a_big_study_records_a_digest_of_its_points(monkeypatch):
    study = _study()
    batch = study_batch(study)
    options = run_study.MetricOptions(safety_radius=1.0)
    listed = run_study._manifest(batch, options, 8)["points"]
    assert len(listed) == len(batch.points) and listed[0]["point"] == 0
    monkeypatch.setattr(run_study, "MANIFEST_POINTS", len(batch.points) - 1)
    digest = run_study._manifest(batch, options, 8)["points"]
    assert digest["n"] == len(batch.points) and len(digest["sha256"]) == 64
    inverse = batch.inverse.copy()
    inverse[[0, -1]] = inverse[[-1, 0]]
    other = run_study._manifest(batch.__class__(**{**batch.__dict__, "inverse": inverse}),
                                options, 8)["points"]  # fmt: skip
    assert other == digest  # the lanes are those of first: inverse is derived
    moved = batch.__class__(**{**batch.__dict__, "first": batch.first[::-1].copy()})
    assert run_study._manifest(moved, options, 8)["points"] != digest


def test_metrics_parquet_holds_the_csv_rows_typed(tmp_path, monkeypatch):
    pq = pytest.importorskip("pyarrow.parquet")
    results = _results()
    store.write_metrics_parquet(tmp_path / "m.parquet", results, block=2)
    table = pq.read_table(tmp_path / "m.parquet")
    assert table.column_names == list(results.columns)
    assert str(table.schema.field("seed").type) == "int64"
    assert str(table.schema.field("status").type) == "string"
    expected = [{k: None if v == "" else v for k, v in row.items()} for row in results.to_rows()]
    assert table.to_pylist() == expected
    import importlib.util

    from jaxugv.studies.config import ConfigError, validate_options

    monkeypatch.setattr(importlib.util, "find_spec", lambda name: None)
    with pytest.raises(ConfigError, match=r"config key 'parquet' = True: needs pyarrow"):
        validate_options(base_config(parquet=True))
