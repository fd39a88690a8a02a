"""Validation of the run and Monte-Carlo keys: a ConfigError naming key and value, no compile
(``no_compile``, conftest: XLA's compile entry point raises), nothing written."""

import dataclasses
import re

import jax
import pytest
from tests_support import base_config

import jaxugv
from jaxugv.formation.options import ApfOptions, FormationOptions
from jaxugv.ocp.options import SolverOptions
from jaxugv.options import lookup
from jaxugv.sim.options import DisturbanceOptions, FailureOptions
from jaxugv.sim.problem import OPTIONS as PROBLEM_OPTIONS
from jaxugv.studies import montecarlo
from jaxugv.studies.build import make_problem
from jaxugv.studies.config import ConfigError, validate, validate_montecarlo, validate_options
from jaxugv.studies.run import run


@pytest.mark.parametrize(
    "key, value, message",
    [
        ("progress", "yes", "'progress' = 'yes': must be true or false"),
        ("resume", 1, "'resume' = 1: must be true or false"),
        ("chunk_size", 0, "'chunk_size' = 0: must be >= 1"),
        ("chunk_size", 2.5, "'chunk_size' = 2.5: must be an integer"),
        ("plots", "no", "'plots' = 'no'"),
        ("animate", "maybe", "'animate' = 'maybe': must be true or false"),
        ("max_animations", 0, "'max_animations' = 0: must be >= 1"),
    ],
)
def test_run_options_are_checked(key, value, message):
    with pytest.raises(ConfigError, match=message):
        validate_options(base_config(**{key: value}))


def test_run_option_defaults():
    opts = validate_options(base_config())
    assert (opts.chunk_size, opts.progress, opts.resume) == (256, True, True)


@pytest.mark.parametrize(
    "overrides, message",
    [
        ({"seeds": 0}, "'seeds' = 0: must be >= 1"),
        ({"seeds": "many"}, "'seeds' = 'many': must be an integer"),
        ({"seeds": None}, "'seeds' = None"),
        ({"seed_list": []}, r"'seed_list' = \[\]: must be a non-empty list"),
        ({"seed_list": [1, 1]}, r"'seed_list' = \[1, 1\]: must not repeat a seed"),
        ({"seed_list": [3, -1]}, "'seed_list' = -1: must be >= 0"),
        ({"seed_list": [2**32]}, "'seed_list' = 4294967296: must be <= 4294967295"),
        ({"n_boot": 0}, "'n_boot' = 0: must be >= 1"),
        ({"boot_seed": -2}, "'boot_seed' = -2: must be >= 0"),
        ({"confidence": 1.0}, r"'confidence' = 1.0: must be in \(0, 1\)"),
        ({"confidence": 0}, "'confidence' = 0.0: must be > 0"),
        ({"mc_plots": "on"}, "'mc_plots' = 'on': must be true or false"),
    ],
)
def test_montecarlo_keys_are_checked(overrides, message):
    cfg = base_config(seeds=5, seed_list=None)
    cfg.update(overrides)
    with pytest.raises(ConfigError, match=message):
        validate_montecarlo(cfg)


def test_seed_count_and_list():
    assert validate_montecarlo(base_config(seeds=4)).seeds == (0, 1, 2, 3)
    assert validate_montecarlo(base_config(seeds=4, seed_list=[9, 2])).seeds == (9, 2)


@pytest.mark.parametrize("entry", ["run", "montecarlo"])
def test_bad_keys_stop_before_anything_runs(entry, no_compile, tmp_path):
    cfg = base_config(seeds=2, n_agents=1, t_stop=0.2, progress="loud")
    jax.clear_caches()  # no executable cached by an earlier test: every compile is seen
    with pytest.raises(ConfigError, match="'progress'"):  # no_compile: a compile raises instead
        (run if entry == "run" else montecarlo.run)(cfg, tmp_path)
    assert not any(tmp_path.iterdir()), "a refused config wrote results"  # no manifest, chunk


# ------------------------------------------------------------------ the options objects
OPTIONS = [SolverOptions, FormationOptions, ApfOptions, DisturbanceOptions, FailureOptions]
# where the yaml's default is not the field's, and why: a Problem's APF is off (placement None)
# unless a study turns it on, which it does at the yaml's placement; a Problem is shot singly
# (segments 1) unless told, a study chooses its segments from its Tp (auto)
NOT_THE_FIELD_DEFAULT = {("apf", "placement"): "prediction", ("solver", "segments"): "auto"}


@pytest.mark.parametrize("cls", OPTIONS, ids=lambda c: c.__name__)
def test_the_yaml_defaults_are_the_fields_defaults(cls):
    """One default per option: ``conf/config.yaml`` holds every field at its key, with the
    field's default value (the one exception named above)."""
    cfg = base_config()
    for f in dataclasses.fields(cls):
        key = cls.key(f.name)
        assert lookup(cfg, key, "absent") != "absent", f"{key} is not in conf/config.yaml"
        want = NOT_THE_FIELD_DEFAULT.get((cls.GROUP, f.name), f.default)
        assert lookup(cfg, key) == want, key


@pytest.mark.parametrize(
    "cls, name",
    [(cls, f.name) for cls in OPTIONS for f in dataclasses.fields(cls)],
    ids=lambda v: getattr(v, "__name__", v),
)
def test_every_option_is_checked_and_named_by_its_config_key(cls, name):
    """A value of the wrong kind, at any field, is refused at construction, and the message
    names the field's config key; the default config builds every options object."""
    key = cls.key(name)
    with pytest.raises(ConfigError, match=re.escape(f"config key '{key}' = 'nonsense'")):
        cls.from_config(_set(_config(), key, "nonsense"))
    cls.from_config(_config())  # the yaml's values pass


def _config() -> dict:
    """The default config with its segments given (``auto`` is the study's to resolve)."""
    return _set(base_config(), "solver.segments", 1)


def _set(cfg: dict, key: str, value) -> dict:
    *parents, last = key.split(".")
    node = cfg
    for part in parents:
        node = node[part]
    node[last] = value
    return cfg


def test_the_problem_is_built_from_the_config_without_copying_fields():
    """Every key of every options object reaches the Problem, for non-default values too."""
    changes = {
        "solver.method": "newton", "solver.max_iter": 7, "solver.tol": 1e-9, "solver.rtol": 1e-12,
        "solver.warm_start": "linear", "solver.line_search": 2, "solver.segments": 4,
        "solver.continuation": 3, "horizon_steps": 40, "formation.shape": "wedge",
        "topology": "radius", "topology_max_neighbors": 5, "topology_cell_capacity": 9,
        "safety_radius": 0.25, "apf.placement": "plant", "disturbance.kind": "piecewise",
        "disturbance.shared": False, "failure.lam_max": 1e7, "failure.state_max": 1e5,
        "failure.patience": 4,
    }  # fmt: skip
    cfg = base_config(apf={"radius": 1.0, "intensity": 2.0, "placement": "prediction"})
    for key, value in changes.items():
        _set(cfg, key, value)
    problem = make_problem(validate(cfg))
    got = {
        cls.key(name): value
        for group, cls in PROBLEM_OPTIONS.items()
        for name, value in getattr(problem, group).as_dict().items()
    }
    assert {k: got[k] for k in changes} == changes
    assert len(got) == sum(len(dataclasses.fields(cls)) for cls in OPTIONS)


def test_a_problem_takes_and_updates_options_as_mappings():
    problem = jaxugv.Problem(n_agents=2, n_steps=3, solver={"method": "newton", "max_iter": 5})
    assert problem.solver == SolverOptions(method="newton", max_iter=5)
    wider = problem.replace(n_agents=3, apf={"max_neighbors": 2})
    assert (wider.n_agents, wider.apf.max_neighbors, wider.solver) == (3, 2, problem.solver)
    same = jaxugv.Problem(2, 3, solver=SolverOptions(method="newton", max_iter=5.0))
    assert same == problem and hash(same) == hash(problem)  # normalised: 5.0 is the integer 5
    with pytest.raises(ConfigError, match="config key 'solver.segments' = 3: must divide"):
        problem.replace(solver={"segments": 3})  # 20 RK4 steps do not split into 3
    with pytest.raises(TypeError, match="Problem.failure"):
        jaxugv.Problem(n_agents=2, n_steps=3, failure=SolverOptions())
    with pytest.raises(ConfigError, match="config key 'solver.lanes_last' = True"):
        jaxugv.Problem(n_agents=1, n_steps=1, model=_not_lanes_last(), solver={"lanes_last": True})


def _not_lanes_last():
    return dataclasses.replace(jaxugv.THESIS, name="plain", lanes_last=False)
