"""Monte-Carlo statistics on a known case (checked against statistics / scipy), end to end runs."""

import statistics

import numpy as np
import pytest
import scipy.stats
from contracts import (
    PHYSICS,
    TAKE_LANES,
    Finished,
    InterruptContract,
    SweepPoint,
    SweepPointContract,
)
from tests_support import base_config

import jaxugv
from jaxugv.analysis.montecarlo import STAT_METRICS, group_points, statistics_table
from jaxugv.models.dynamics import THESIS
from jaxugv.results.store import StudyResults, read_csv
from jaxugv.studies import montecarlo

# what statistics_table summarises of thesis-model results: the errors, then the others
SUMMARISED = (*THESIS.error_names, *STAT_METRICS)

S = 8  # seeds per group


def _known_case():
    """Groups robust gamma 2 (all diverged), 10 (three diverged entries), 25, plus one ideal
    point repeated once per seed (as the expanded study holds it); 2 agents."""
    rng = np.random.default_rng(11)
    gammas = [2.0] * S + [10.0] * S + [25.0] * S
    n = 3 * S + S
    coords = {
        "scenario": np.array(["robust"] * 3 * S + ["ideal"] * S),
        "gamma": np.array(gammas + [np.inf] * S),
        "seed": np.array(list(range(S)) * 3 + [-1] * S),
        "apf_radius": np.full(n, np.nan),
        "apf_intensity": np.full(n, np.nan),
        "study": np.array([""] * n),
        "point": np.arange(n),
    }
    metrics = {m: rng.normal(loc=3.0, scale=2.0, size=(n, 2)) for m in SUMMARISED}
    metrics["err_x"][3 * S :] = metrics["err_x"][3 * S]  # the ideal copies are equal
    status = np.zeros((n, 2), np.int32)
    status[:S] = jaxugv.DIVERGED
    status[S + 3, 1] = jaxugv.DIVERGED
    status[S + 5, :] = jaxugv.DIVERGED
    status[S + 6, 0] = jaxugv.NOT_CONVERGED  # recovered: used
    metrics["status"] = status
    metrics["err_v"][S + 5, 0] = np.nan  # a diverged lane's values are never looked at
    return StudyResults(coords, metrics)


def test_groups_collapse_seeds_and_repeated_points():
    groups = group_points(_known_case().coords)
    assert [g.tolist() for g in groups] == [
        list(range(0, S)),
        list(range(S, 2 * S)),
        list(range(2 * S, 3 * S)),
        [3 * S],  # the ideal point once, not once per seed
    ]


def test_statistics_equal_an_independent_computation():
    results = _known_case()
    table = statistics_table(results, n_boot=20000, boot_seed=3)
    assert len(table) == 4 * len(SUMMARISED) * 2
    by = {(r["gamma"], r["agent"], r["metric"]): r for r in table}
    for (gamma, agent, metric), row in by.items():
        points = [
            i
            for i in range(results.n_points)
            if results.coords["gamma"][i] == gamma
            and (gamma != np.inf or i == 3 * S)  # one ideal sample
        ]
        status = results.metrics["status"][points]
        ok = [i for i, st in zip(points, status[:, agent]) if st != jaxugv.DIVERGED]
        vals = [float(results.metrics[metric][i, agent]) for i in ok]
        assert row["n_total"] == len(points)
        assert row["n_diverged"] == len(points) - len(ok)
        assert row["n_used"] == len(ok)
        assert row["failure_rate"] == pytest.approx((len(points) - len(ok)) / len(points))
        any_div = sum(bool((s == jaxugv.DIVERGED).any()) for s in status)
        assert row["point_failure_rate"] == pytest.approx(any_div / len(points))
        if not vals:  # gamma 2: all diverged, excluded and counted
            assert gamma == 2.0 and row["n_diverged"] == S and row["failure_rate"] == 1.0
            for k in ("mean", "std", "q05", "q50", "q95", "ci_low", "ci_high"):
                assert np.isnan(row[k]), k
            continue
        assert row["mean"] == pytest.approx(statistics.fmean(vals), rel=1e-12)
        if len(vals) == 1:
            assert np.isnan(row["std"])
            assert row["q05"] == row["q95"] == row["ci_low"] == row["ci_high"] == vals[0]
            continue
        assert row["std"] == pytest.approx(statistics.stdev(vals), rel=1e-12)
        cuts = statistics.quantiles(vals, n=20, method="inclusive")  # 5 %, 10 %, ..., 95 %
        assert (row["q05"], row["q50"], row["q95"]) == pytest.approx(
            (cuts[0], cuts[9], cuts[18]), rel=1e-12
        )
        ci = scipy.stats.bootstrap(
            (np.asarray(vals),),
            np.mean,
            n_resamples=20000,
            method="percentile",
            confidence_level=0.95,
            rng=np.random.default_rng(0),
        ).confidence_interval
        # two Monte-Carlo estimates of the same percentiles: their error is ~2 % of the standard
        # error of the mean at 20000 resamples; 10 % leaves room without accepting a wrong CI
        se = statistics.stdev(vals) / np.sqrt(len(vals))
        assert row["ci_low"] == pytest.approx(ci.low, abs=0.1 * se)
        assert row["ci_high"] == pytest.approx(ci.high, abs=0.1 * se)
    assert by[(10.0, 0, "err_x")]["n_diverged"] == 1  # seed 5
    assert by[(10.0, 1, "err_x")]["n_diverged"] == 2  # seeds 3 and 5
    assert by[(10.0, 0, "err_x")]["point_failure_rate"] == pytest.approx(2 / S)
    assert not np.isnan(by[(10.0, 0, "err_v")]["mean"])  # the nan sits in a diverged lane


def test_bootstrap_is_reproducible_from_its_seed():
    results = _known_case()
    a = statistics_table(results, n_boot=500, boot_seed=1)
    b = statistics_table(results, n_boot=500, boot_seed=1)
    c = statistics_table(results, n_boot=500, boot_seed=2)
    assert _same(a, b)
    assert any(x["ci_low"] != y["ci_low"] for x, y in zip(a, c) if np.isfinite(x["ci_low"]))
    # only the resampling changes: the other columns do not depend on the bootstrap seed
    assert _same(a, c, skip=("ci_low", "ci_high"))


def _same(a, b, skip=()):
    for x, y in zip(a, b, strict=True):
        for k in x:
            if k in skip:
                continue
            same = x[k] == y[k] or (isinstance(x[k], float) and np.isnan(x[k]) and np.isnan(y[k]))
            if not same:
                return False
    return True


# ------------------------------------------------------------------ end to end (tiny, 20 steps)
def _cfg(**kw):
    cfg = base_config(
        scenario=["nominal", "robust"],
        gamma=[0.001, 10.0],  # gamma 0.001: every solve fails, so the lanes diverge at patience
        # (0.01 is on the edge: it diverged or converged with the stopping rule and the jax build)
        n_agents=1,
        t_stop=0.2,
        chunk_size=2,
        seeds=3,
        seed_list=None,
        n_boot=200,
        boot_seed=0,
        mc_plots=True,
    )
    cfg.update(kw)
    return cfg


@pytest.fixture(scope="module")
def mc_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("mc")
    return out, montecarlo.run(_cfg(), out)


def test_montecarlo_run_counts_and_excludes_diverged_runs(mc_run):
    out, result = mc_run
    rows = read_csv(out / "montecarlo.csv")
    metrics = read_csv(out / "metrics.csv")
    assert len(metrics) == 2 * 2 * 3  # scenario x gamma x seed, 1 agent
    diverged = [r for r in rows if r["gamma"] == "0.001"]
    assert diverged and all(
        (r["n_total"], r["n_diverged"], r["n_used"], r["mean"]) == ("3", "3", "0", "nan")
        for r in diverged
    )
    for metric in SUMMARISED:
        row = next(r for r in rows if r["gamma"] == "10.0" and r["metric"] == metric)
        vals = [float(m[metric]) for m in metrics if m["gamma"] == "10.0"]
        assert [m["status"] for m in metrics if m["gamma"] == "10.0"] == ["converged"] * 3
        assert (row["n_total"], row["n_diverged"]) == ("3", "0")
        if np.isfinite(vals).all():
            assert float(row["mean"]) == pytest.approx(np.mean(vals), rel=1e-12)
            assert float(row["ci_low"]) <= float(row["mean"]) <= float(row["ci_high"])
    # nominal is one group over the seeds (its gamma is inf on both gamma values)
    assert {r["n_total"] for r in rows if r["scenario"] == "nominal"} == {"3"}
    for name in ("mc_err_x_vs_gamma.png", "mc_consumption_vs_gamma.png", "mc_failure_rate.png"):
        assert (out / name).stat().st_size > 1000


def _seed_rows(rows, seed=1) -> dict[str, np.ndarray]:
    """The physical metrics and statuses of ``seed``'s rows, in (scenario, gamma, agent) order."""
    mine = sorted(
        (r for r in rows if r["seed"] == seed),
        key=lambda r: (r["scenario"], r["gamma"], r["agent"]),
    )
    return {k: np.array([r[k] for r in mine]) for k in (*PHYSICS, "status")}


@pytest.fixture
def sweep_point(mc_run):
    """Seed 1's points of the three-seed Monte Carlo, alone (``seed_list=[1]``): a seed's draw
    does not depend on the batch, and neither does its lane."""
    _, result = mc_run

    def solo(out_dir):
        alone = montecarlo.run(_cfg(seed_list=[1], mc_plots=False), out_dir)
        assert {p.seed for p in alone["points"]} == {1}
        return _seed_rows(alone["rows"])

    return SweepPoint(_seed_rows(result["rows"]), solo)


class TestSweepPoint(SweepPointContract):
    pass


def test_the_seed_draw_is_the_first_two_mt19937_doubles():
    np.testing.assert_allclose(
        jaxugv.thesis_disturbance(1, (0.2, 0.3)),
        [0.2, 0.3] * (2 * np.random.RandomState(1).random_sample(2) - 1),
        rtol=0,
        atol=1e-16,
    )


@pytest.fixture
def finished_study(mc_run):
    out, _ = mc_run
    files = ("montecarlo.csv", "metrics.csv")
    return Finished(out, files, lambda d: montecarlo.run(_cfg(), d), TAKE_LANES)


class TestResume(InterruptContract):
    pass
