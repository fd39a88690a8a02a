"""Results store: resume after an interruption, fingerprint guard, reload, merge, de-duplication.

Tiny problems (1-2 agents, 20 steps); every run here uses chunks of 2 lanes so that the compiled
shapes are shared between tests (a lane's result does not depend on its chunk's other lanes).
"""

import numpy as np
import pytest
from tests_support import base_config

import jaxugv
from experiments.build import (
    make_problem,
    point_params,
    stack_params,
    study_points,
    unique_points,
)
from experiments.config import validate
from experiments.results import COLUMNS, read_csv
from experiments.run import run
from jaxugv import store, study
from jaxugv.metrics import MetricOptions
from jaxugv.study import run_chunked

PHYSICS = ("err_x", "err_v", "err_theta", "consumption", "min_distance", "discrepancy")


def _cfg(**kw):
    defaults = dict(scenario="robust", n_agents=1, t_stop=0.2, plots=False, chunk_size=2)
    return base_config(**{**defaults, **kw})


@pytest.fixture
def count_calls(monkeypatch):
    """Widths of the chunks ``run_chunked`` computes (it gathers each one with ``take_lanes``
    right before its compiled call; a skipped chunk is never gathered)."""
    calls = []
    original = study.take_lanes

    def counted(params, lanes):
        calls.append(len(lanes))
        return original(params, lanes)

    monkeypatch.setattr(study, "take_lanes", counted)
    return calls


SIX_GAMMAS = [2.0, 4.0, 10.0, 25.0, 50.0, 100.0]  # 6 lanes = 3 chunks of 2


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted run of the six-gamma study."""
    out = tmp_path_factory.mktemp("reference")
    return out, run(_cfg(gamma=SIX_GAMMAS), out)


def test_resume_after_interruption_recomputes_nothing_finished(
    reference, tmp_path, monkeypatch, count_calls
):
    ref_dir, ref = reference
    save = store.RunStore.save

    def save_then_interrupt(self, index, lanes, metrics):
        save(self, index, lanes, metrics)
        if index == 1:
            raise KeyboardInterrupt  # Ctrl-C right after the second chunk reached the disk

    monkeypatch.setattr(store.RunStore, "save", save_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        run(_cfg(gamma=SIX_GAMMAS), tmp_path)
    assert count_calls == [2, 2]
    assert sorted(p.name for p in (tmp_path / "chunks").iterdir()) == [
        "chunk_00000.npz",
        "chunk_00001.npz",
    ]
    assert not (tmp_path / "metrics.csv").exists()
    stamps = {p.name: p.stat().st_mtime_ns for p in (tmp_path / "chunks").iterdir()}

    monkeypatch.setattr(store.RunStore, "save", save)
    count_calls.clear()
    resumed = run(_cfg(gamma=SIX_GAMMAS), tmp_path)
    assert count_calls == [2]  # only the unfinished third chunk ran
    assert (resumed["computed_chunks"], resumed["resumed_chunks"]) == (1, 2)
    for name, stamp in stamps.items():  # finished chunks were read, not rewritten
        assert (tmp_path / "chunks" / name).stat().st_mtime_ns == stamp
    # same lanes, same chunk shape: the resumed study equals the uninterrupted one exactly
    assert read_csv(tmp_path / "metrics.csv") == read_csv(ref_dir / "metrics.csv")
    assert resumed["rows"] == ref["rows"]


def test_another_study_in_the_run_dir_is_refused_unless_resume_false(
    reference, tmp_path, count_calls
):
    ref_dir, _ = reference
    cfg = _cfg(gamma=SIX_GAMMAS)
    run(cfg, tmp_path)
    other = [*SIX_GAMMAS[:-1], 200.0]
    with pytest.raises(store.StoreError, match=r"study\.axes\.gamma"):
        run(_cfg(gamma=other), tmp_path)
    count_calls.clear()
    fresh = run(_cfg(gamma=other, resume=False), tmp_path)
    assert count_calls == [2, 2, 2]  # discarded the old chunks, computed everything
    assert fresh["resumed_chunks"] == 0
    assert {r["gamma"] for r in read_csv(tmp_path / "metrics.csv")} == {f"{g!r}" for g in other}
    # the five shared gammas give the same numbers as before
    old = {r["gamma"]: r for r in read_csv(ref_dir / "metrics.csv")}
    for row in read_csv(tmp_path / "metrics.csv"):
        if row["gamma"] in old:
            assert row == {**old[row["gamma"]], "point": row["point"]}


def test_reload_round_trips(reference):
    ref_dir, ref = reference
    loaded = jaxugv.load(ref_dir)
    assert loaded.n_points == 6 and loaded.n_agents == 1
    assert loaded.axes["gamma"] == SIX_GAMMAS
    assert [{k: r[k] for k in COLUMNS} for r in loaded.to_rows()] == [
        {k: r[k] for k in COLUMNS} for r in ref["rows"]
    ]
    for k, v in ref["results"].metrics.items():
        np.testing.assert_array_equal(loaded.metrics[k], v, err_msg=k)
        assert loaded.metrics[k].dtype == v.dtype
    robust10 = loaded.select(scenario="robust", gamma=10.0)
    assert robust10.n_points == 1 and robust10.points[0]["seed"] == 42
    assert robust10.points[0]["apf_radius"] is None
    assert loaded.select(gamma=3.0).n_points == 0
    with pytest.raises(KeyError, match="colour"):
        loaded.select(colour="red")
    # per-point health in the file equals the worst agent of the csv rows
    with np.load(ref_dir / store.RESULTS) as data:
        for p in range(6):
            rows = [r for r in read_csv(ref_dir / "metrics.csv") if int(r["point"]) == p]
            worst = max(float(r["residual_max"]) for r in rows)
            assert data["health__residual_max"][p] == worst
            assert data["health__newton_iters_max"][p] == max(
                float(r["newton_iters_max"]) for r in rows
            )


def test_merge_joins_runs(reference, tmp_path):
    ref_dir, _ = reference
    run(_cfg(gamma=[3.0, 7.0]), tmp_path / "b")
    merged = store.merge([ref_dir, tmp_path / "b"])
    assert merged.n_points == 8
    assert merged.coords["run"].tolist() == [0] * 6 + [1] * 2
    assert merged.coords["point"].tolist() == list(range(8))
    assert merged.coords["gamma"].tolist() == [*SIX_GAMMAS, 3.0, 7.0]
    assert merged.axes["gamma"] == [*SIX_GAMMAS, 3.0, 7.0]
    # the command line writes the merged table
    assert store.main(["merge", str(tmp_path / "m"), str(ref_dir), str(tmp_path / "b")]) == 0
    rows = read_csv(tmp_path / "m" / "metrics.csv")
    b_rows = read_csv(tmp_path / "b" / "metrics.csv")
    expected = [{**r, "point": str(6 + i), "run": "1"} for i, r in enumerate(b_rows)]
    assert len(rows) == 8 and rows[6:] == expected  # `run` tells the merged runs apart
    assert jaxugv.load(tmp_path / "m").n_points == 8


def test_merge_pads_runs_with_fewer_agents(reference, tmp_path):
    ref_dir, ref = reference  # one agent
    two = run(_cfg(gamma=[10.0, 25.0], n_agents=2), tmp_path / "two")
    merged = store.merge([ref_dir, tmp_path / "two"])
    n_ref = ref["results"].n_points
    assert (ref["results"].n_agents, merged.n_agents) == (1, 2)
    assert merged.agent_counts.tolist() == [1] * n_ref + [2] * two["results"].n_points
    assert np.all(np.isnan(merged.metrics["err_x"][:n_ref, 1]))  # padding, never a row
    rows = merged.to_rows()
    assert len(rows) == len(ref["rows"]) + len(two["rows"])
    assert [r["err_x"] for r in rows] == [r["err_x"] for r in ref["rows"] + two["rows"]]


def test_unique_points_of_the_thesis_grid():
    cfg = base_config(
        scenario=["ideal", "nominal", "robust"],
        gamma=[2.0, 4.0, 10.0, 25.0],
        apf={"radius": [1.0, 2.0, 3.5], "intensity": [5.0, 10.0, 17.5, 25.0], "placement": "cost"},
    )
    points = study_points(validate(cfg))
    first, inverse = unique_points(points)
    assert len(points) == 144 and len(first) == 72  # 12 ideal + 12 nominal + 48 robust
    assert len(points) * 6 == 864
    assert list(first) == sorted(first)  # first occurrences, in order
    for i, p in enumerate(points):
        q = points[first[inverse[i]]]
        assert (p.scenario, p.gamma, p.seed, p.apf_radius, p.apf_intensity) == (
            q.scenario,
            q.gamma,
            q.seed,
            q.apf_radius,
            q.apf_intensity,
        )
    # a Monte-Carlo grid: the ideal points collapse across seeds too
    cfg["seed"] = [0, 1, 2]
    first, _ = unique_points(study_points(validate(cfg)))
    assert len(first) == 12 + 3 * (12 + 48)


def test_dedup_gives_the_rows_of_the_full_computation(tmp_path, count_calls):
    cfg = _cfg(scenario=["ideal", "nominal", "robust"], gamma=[10.0, 25.0], seed=[1, 2])
    cfg["n_agents"] = 2
    result = run(cfg, tmp_path)
    assert len(result["lanes"]) == 7  # 1 ideal + 2 nominal + 4 robust of 12 points
    assert sum(count_calls) == 8  # 7 lanes in chunks of 2 (the last one padded)
    # every point computed, without de-duplication, in chunks of the same width
    s = validate(cfg)
    points = study_points(s)
    params = stack_params([point_params(s, p) for p in points])
    options = MetricOptions(safety_radius=s.safety_radius)
    full, _ = run_chunked(make_problem(s), params, chunk_size=2, metric_options=options)
    assert len(result["rows"]) == 12 * 2
    for row in result["rows"]:
        b, a = row["point"], row["agent"]
        for k in PHYSICS:
            np.testing.assert_allclose(row[k], full[k][b, a], rtol=1e-10, atol=1e-10, err_msg=k)
        assert row["status"] == jaxugv.STATUS_NAMES[int(full["status"][b, a])]


def test_point_inside_a_sweep_equals_its_solo_run(reference, tmp_path):
    _, sweep = reference
    solo = run(_cfg(gamma=25.0), tmp_path)
    assert len(solo["rows"]) == 1
    inside = next(r for r in sweep["rows"] if r["gamma"] == 25.0)
    # another batch width: XLA may round differently (physics within 1e-10; iteration counts may
    # differ, see tests/test_online_and_chunks.py)
    for k in PHYSICS:
        np.testing.assert_allclose(solo["rows"][0][k], inside[k], rtol=1e-10, atol=1e-10)
    assert solo["rows"][0]["status"] == inside["status"]


def test_chunk_lanes_balances_the_padding():
    assert store.chunk_lanes(72, 64) == 36
    assert store.chunk_lanes(72, 256) == 72
    assert store.chunk_lanes(6012, 128) == 128
    assert store.chunk_lanes(7, None) == 7
    for n in range(1, 60):
        for c in range(1, 20):
            k = store.chunk_lanes(n, c)
            chunks = -(-n // k)
            assert k <= c and chunks == -(-n // c)  # no more chunks than asked for
            assert chunks * k - n < chunks  # padding below one lane per chunk


def test_merge_of_jobs_that_set_an_axis_differently_records_it(tmp_path):
    # hydra -m Tp=0.1,0.12: each job has one Tp (no column of its own); the merged results tell
    # the points apart by a Tp coordinate taken from each job's manifest axes, and by `run`
    for tp in (0.1, 0.12):
        run(_cfg(gamma=[10.0, 25.0], Tp=tp), tmp_path / f"tp{tp}")
    merged = store.merge([tmp_path / "tp0.1", tmp_path / "tp0.12"])
    assert merged.coords["Tp"].tolist() == [0.1, 0.1, 0.12, 0.12]
    assert merged.select(Tp=0.12, gamma=25.0).n_points == 1
    assert {"Tp", "run"} <= set(merged.columns)
    assert merged.select(gamma=None).n_points == 0  # None is gamma's missing value: inf
