"""Falsification (jaxugv.analysis.falsify, experiments/falsify.py): the black box against a
closed loop simulated by hand, the ledger's counting, every method within the bounds and the
budget, the gradient falsifier finding what random search finds on an easy requirement, seeds
that reproduce, and the pipeline's files, resume and refusals."""

import csv
import dataclasses
import re
import threading
from pathlib import Path

import numpy as np
import pytest
from contracts import Finished, ResumeContract
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf
from scenarios import ROBUST_REF, scenario

import jaxugv
from jaxugv.analysis import falsify as fz
from jaxugv.analysis.requirements import Requirement, robustness
from jaxugv.analysis.worstcase import sequence_problem
from jaxugv.models.dynamics import THESIS
from jaxugv.options import ConfigError
from jaxugv.studies import falsify as study

TS = 0.01
PROBLEM = jaxugv.Problem(n_agents=2, n_steps=40)
PARAMS = scenario(2, master_ref=ROBUST_REF)._replace(w_bar=np.array([0.2, 0.2]))
SEARCH = fz.Search(intervals=4, shared=True, restarts=2, random_batch=8, eval_batch=16)
HEADING = Requirement("heading", 1.0, settle_time=0.2)  # theta_max: set per test
NEVER = Requirement("settling", 100.0, settle_time=0.2)  # no disturbance moves them 100 m


def box(req: Requirement, search: fz.Search = SEARCH) -> fz.BlackBox:
    return fz.BlackBox(PROBLEM, PARAMS, req, TS, search)


def simulated_rho(req: Requirement, z: np.ndarray, agents: int = 1) -> float:
    """``rho`` of the recorded closed loop under ``w = w_bar z`` over the intervals (``z``'s
    layout: interval, agent (one if shared), component)."""
    w = np.asarray(PARAMS.w_bar) * z.reshape(SEARCH.intervals, agents, 2)
    traj = jaxugv.simulate(sequence_problem(PROBLEM), PARAMS._replace(w_sequence=w))
    return float(robustness(req, traj, THESIS, TS))


@pytest.fixture(scope="module")
def easy():
    """The settling requirement at a threshold that about a third of uniform random profiles
    violate (from 32 of them): easy for every method. (NEVER's name and settle time: the
    threshold is an argument of the compiled programs, so the tests share them.)"""
    Z = np.random.default_rng(1).uniform(-1, 1, (32, 8))
    errors = NEVER.threshold - box(NEVER).evaluate(Z)  # max position error of each
    return dataclasses.replace(NEVER, threshold=float(np.quantile(errors, 0.67)))


@pytest.mark.slow
@pytest.mark.parametrize("shared", [True, False], ids=["shared", "per-agent"])
def test_the_black_box_is_the_closed_loop_under_the_profile(shared):
    agents = 1 if shared else 2
    Z = np.random.default_rng(0).uniform(-1, 1, (3, 8 * agents))
    Z[0] = 0.0  # undisturbed
    for req in (HEADING, NEVER, Requirement("safety", 0.05)):
        rho = box(req, SEARCH._replace(shared=shared)).evaluate(Z)
        expected = [simulated_rho(req, z, agents) for z in Z]
        np.testing.assert_allclose(rho, expected, rtol=1e-10, atol=1e-12)
        if req.name != "safety":  # two agents are closest at the start, whatever w does
            assert len(set(np.round(rho, 12))) == 3  # the disturbance changes the value


def test_the_ledger_counts_in_order_and_stops_at_the_first_violation():
    account = fz._Account(budget=10)
    assert not account.record(np.array([0.5, 0.2, 0.3]), cost=1.0)
    assert account.affordable(8, cost=2.5) == 2  # 7 simulations left
    assert account.record(np.array([0.1, -0.4, -1.0]), cost=2.5)  # falsified by the second
    assert account.at == 3 + 2 * 2.5 and account.used == account.at
    assert account.best == -0.4  # the later row is not counted
    curve = account.curve()
    np.testing.assert_array_equal(curve[:3], [0.5, 0.2, 0.2])
    # the second batch's values arrive at 5.5 and 8 simulations
    np.testing.assert_array_equal(curve[3:7], [0.2, 0.2, 0.1, 0.1])
    np.testing.assert_array_equal(curve[7:], [-0.4, -0.4, -0.4])


@pytest.mark.parametrize("patience", [0, 3])
def test_a_stuck_gradient_restart_starts_afresh_after_its_patience(patience):
    """Restart 0 finds a new best every step, restart 1 never after its first: with patience 3,
    restart 1's fifth request (after its first value and 3 without a new best) is the trial
    generator's next uniform profile and restart 0 goes
    on descending; with patience 0 both descend to the box's face and stay."""
    dim, replica = 6, np.random.default_rng(5)
    start = replica.uniform(-1, 1, (2, dim))
    gen = fz.projected_gradient(np.random.default_rng(5), dim, fz.Search(restarts=2,
                                patience=patience), budget=1000)  # fmt: skip
    z = next(gen).z
    np.testing.assert_array_equal(z, start)
    grad = np.ones((2, dim))  # descent lowers every coordinate
    for step in range(1, 8):
        new = np.asarray(gen.send((np.array([10.0 - step, 5.0]), grad)).z)
        assert np.all(new[0] <= z[0]) and np.all(new[0] < z[0] + 1e-12)
        if patience and step == patience + 1:
            np.testing.assert_array_equal(new[1], replica.uniform(-1, 1, dim))  # afresh
        else:
            assert np.all(new[1] <= z[1])  # a projected Adam step on the same gradient
        z = new
    if not patience:
        np.testing.assert_array_equal(z, -1.0)  # both on the face, never restarted


@pytest.mark.slow
@pytest.mark.parametrize("method", fz.METHODS)
def test_every_method_stays_in_the_box_and_the_budget(method):
    for package in fz.NEEDS.get(method, "").split():
        pytest.importorskip(package)  # the [falsify] extra (CI installs it)
    budget, cost = 40, 3.0
    before = threading.active_count()
    trials = fz.run_trials(box(NEVER), method, trials=2, budget=budget, seed=0, gradient_cost=cost)
    assert threading.active_count() == before  # the annealing thread ended with its trial
    assert not trials.falsified.any() and np.isnan(trials.simulations_to_falsify).all()
    step = cost * SEARCH.restarts if method == "gradient" else SEARCH.random_batch
    step = step if method in ("gradient", "random") else 1  # cma and annealing: cut at budget
    assert np.all(trials.simulations <= budget)
    assert np.all(trials.simulations > budget - step)  # it spent the budget
    assert np.all(trials.max_abs_z <= 1.0) and np.all(trials.max_abs_z > 0.5)
    curve = trials.best_so_far
    assert np.all(curve[:, 1:] <= curve[:, :-1])  # best so far never rises (inf: none yet)
    np.testing.assert_array_equal(trials.best_so_far[:, -1], trials.best)
    if method == "gradient":  # it descends: well below its first iterate's value
        assert np.all(trials.best < curve[:, int(cost) - 1] - 1e-3), (trials.best, curve[:, 2])
    # the best profile found is the best value, re-simulated
    for z, best in zip(trials.z_best, trials.best):
        assert np.max(np.abs(z)) <= 1.0
        assert simulated_rho(NEVER, z) == pytest.approx(best, rel=1e-10)


@pytest.mark.parametrize("method", ["gradient", "random"])
def test_an_easy_requirement_is_falsified_and_the_violation_is_real(easy, method):
    trials = fz.run_trials(box(easy), method, trials=2, budget=60, seed=0, gradient_cost=2.0)
    if method == "gradient":
        assert trials.falsified.all(), trials.best
    else:
        assert trials.falsified.any(), trials.best
    for t in np.flatnonzero(trials.falsified):
        assert trials.best[t] < 0 and trials.simulations[t] == trials.simulations_to_falsify[t]
        # the differentiable loop's values are the plain loop's to the solver's tolerance
        assert simulated_rho(easy, trials.z_best[t]) == pytest.approx(trials.best[t], abs=1e-9)


def test_a_trial_reproduces_from_its_seed():
    run = lambda seed: fz.run_trials(box(NEVER), "random", trials=2, budget=16, seed=seed)
    a, b, c = run(3), run(3), run(4)
    for name in fz.Trials._fields:
        if name != "wall_s":  # the one field that is a clock's
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert not np.array_equal(a.best, c.best)
    assert not np.array_equal(a.best[0], a.best[1])  # the trials draw apart


# --------------------------------------------------------------------- the pipeline
def composed(*overrides: str) -> dict:
    with initialize_config_dir(config_dir=str(Path(__file__).parents[1] / "conf"),
                               version_base="1.3"):  # fmt: skip
        cfg = compose("falsify", overrides=list(overrides))
    return OmegaConf.to_container(cfg, resolve=True)


SMALL = ("n_agents=2", "t_stop=0.4", "scenario=nominal", "falsify.trials=2", "falsify.budget=6",
         "falsify.methods=[random,annealing]", "falsify.requirements=[heading]",
         "falsify.thresholds.heading=[0.01,5]", "falsify.settle_time=0.2",
         "falsify.intervals=4", "falsify.random_batch=4", "falsify.eval_batch=8",
         "plots=false")  # fmt: skip


@pytest.fixture(scope="module")
def small_study(tmp_path_factory):
    """The SMALL study: heading 0.01 and 5 rad x random and annealing x 2 trials."""
    out = tmp_path_factory.mktemp("falsify")
    return out, study.run(composed(*SMALL), out)


@pytest.mark.slow
def test_the_study_writes_a_row_per_trial(small_study):
    out, _ = small_study
    text = (out / study.TABLE).read_text()
    rows = list(csv.DictReader(text.splitlines()))
    assert len(rows) == 2 * 2 * 2  # thresholds x methods x trials
    assert [r["threshold"] for r in rows] == ["0.01"] * 4 + ["5.0"] * 4
    assert {r["method"] for r in rows} == {"random", "annealing"}
    for r in rows:
        assert float(r["simulations"]) <= 6
        assert (r["falsified"] == "True") == (float(r["best_robustness"]) < 0)
        assert (r["simulations_to_falsify"] == "") == (r["falsified"] == "False")
    assert all(r["falsified"] == "False" for r in rows if r["threshold"] == "5.0")  # 5 rad: never
    table = (out / study.REPORT).read_text()
    assert table.count("| heading 0.01 after 0.2 s | nominal") == 2


@pytest.fixture
def finished_study(small_study):
    """Its table holds the trials' wall times: a resumed cell's are read back (the report's
    total wall time is the rerun's own, so it is not compared)."""
    out, _ = small_study
    return Finished(
        out, (study.TABLE,), lambda d: study.run(composed(*SMALL), d), (fz, "run_trials")
    )


@pytest.mark.slow
class TestResume(ResumeContract):
    pass


@pytest.mark.parametrize(
    "override, names",
    [
        ("falsify.methods=[random,hill]", "falsify.methods"),
        ("falsify.thresholds.heading=-1", "falsify.thresholds.heading"),
        ("falsify.settle_time=9", "falsify.settle_time"),
        ("falsify.budget=0", "falsify.budget"),
        ("+falsify.budjet=5", "falsify.budjet"),
        ("+falsify.tau.speed=0.1", "falsify.tau"),
        ("falsify.tau.safety=-1", "falsify.tau.safety"),
    ],
)
def test_bad_options_are_refused_by_name_before_compiling(tmp_path, no_compile, override, names):
    with pytest.raises(ConfigError, match=names.replace(".", r"\.")):
        study.run(composed(*SMALL, override), tmp_path)


def test_the_yaml_defaults_are_the_fields_defaults():
    cfg = composed()["falsify"]
    for f in dataclasses.fields(study.FalsifyOptions):
        want = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        got = cfg[f.name]
        assert (tuple(got) if isinstance(got, list) else got) == want, f.name


@pytest.mark.parametrize("name", [f.name for f in dataclasses.fields(study.FalsifyOptions)])
def test_every_option_is_checked_and_named_by_its_key(name):
    cfg = composed()
    cfg["falsify"][name] = "nonsense"
    with pytest.raises(ConfigError, match=re.escape(f"config key 'falsify.{name}' = 'nonsense'")):
        study.FalsifyOptions.from_config(cfg)


def test_a_method_without_its_package_is_refused(tmp_path, no_compile, monkeypatch):
    monkeypatch.setattr(study, "_installed", lambda package: package != "cma")
    with pytest.raises(ConfigError, match=r"jaxugv\[falsify\]"):
        study.run(composed(*SMALL, "falsify.methods=[cma]"), tmp_path)


@pytest.mark.parametrize("override", ["worstcase.restarts=2", "chunk_size=4", "shard=1",
                                      "parquet=true", "falsify.budgt=5"])  # fmt: skip
def test_keys_it_does_not_read_are_refused(override):
    from jaxugv.studies import overrides

    key = override.split("=")[0]
    with pytest.raises(ConfigError, match=re.escape(f"'{key}'")):
        overrides.check([override], composed(), study.KEYS, groups=("model",))
