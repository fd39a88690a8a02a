"""Config: every bad value gets one clear error naming key and value, before any compile."""

import math

import pytest
from conftest import ROOT
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf
from tests_support import base_config

from jaxugv.studies.config import ConfigError, validate


def composed(*overrides: str) -> dict:
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose(config_name="config", overrides=list(overrides))
    return OmegaConf.to_container(cfg, resolve=True)


def test_default_config_is_valid():
    study = validate(composed())
    assert study.n_steps == 4000 and study.n_agents == 6
    assert math.isclose(study.master_ref[2], math.pi / 6)


def test_list_values_become_axes():
    study = validate(composed("scenario=[ideal,robust]", "gamma=[4,10,25]", "seed=[1,2]"))
    assert study.scenario == ("ideal", "robust")
    assert study.gamma == (4.0, 10.0, 25.0) and study.seed == (1, 2)


@pytest.mark.parametrize(
    "override, key, shown",
    [
        ("Q=[10000,0,200]", "Q[1]", "0"),
        ("R=[15,-1]", "R[1]", "-1"),
        ("P=[30,50,-50]", "P[2]", "-50"),
        ("Tp=0", "Tp", "0"),
        ("Tp=-0.1", "Tp", "-0.1"),
        ("horizon_steps=0", "horizon_steps", "0"),
        ("horizon_steps=2.5", "horizon_steps", "2.5"),
        ("t_stop=40.005", "t_stop", "40.005"),
        ("t_stop=-1", "t_stop", "-1"),
        ("scenario=sideways", "scenario", "sideways"),
        ("scenario=[ideal,bogus]", "scenario", "bogus"),
        ("gamma=nan", "gamma", "nan"),
        ("gamma=-4", "gamma", "-4"),
        ("gamma=[4,0]", "gamma", "0"),
        ("seed=-3", "seed", "-3"),
        ("n_agents=0", "n_agents", "0"),
        ("master_ref=[20,0]", "master_ref", "[20, 0]"),
        ("master_ref=[20,0,nan]", "master_ref[2]", "nan"),
        ("u_max=0", "u_max", "0"),
        ("solver.method=gauss", "solver.method", "gauss"),
        ("solver.tol=0", "solver.tol", "0"),
        ("solver.max_iter=0", "solver.max_iter", "0"),
        ("solver.lanes_last=2", "solver.lanes_last", "2"),
        ("solver.rtol=-1e-12", "solver.rtol", "-1e-12"),
        ("solver.rtol=1", "solver.rtol", "1"),
        ("Ts=0", "Ts", "0"),
        ("apf.radius=0", "apf.radius", "0"),
        ("apf.radius=[1,-2]", "apf.radius", "-2"),
        ("apf.intensity=-5", "apf.intensity", "-5"),
        ("apf.placement=sideways", "apf.placement", "sideways"),
        ("topology=ring", "topology", "ring"),
        ("topology_radius=0", "topology_radius", "0"),
        # the keys of issue 9: models, shapes, disturbances, axes
        ("+model=bogus", "model", "bogus"),
        ("Q=[100,100,10]", "Q", "[100, 100, 10]"),  # with model=unicycle: 4 states
        ("formation.shape=ring", "formation.shape", "ring"),
        ("disturbance.kind=wind", "disturbance.kind", "wind"),
        ("disturbance.kind=sequence", "disturbance.kind", "sequence"),
        ("disturbance.period=0", "disturbance.period", "0"),
        ("disturbance.period=[1,-2]", "disturbance.period", "-2"),
        ("disturbance.tau=-1", "disturbance.tau", "-1"),
        ("disturbance.shared=3", "disturbance.shared", "3"),
        ("w_scale=-1", "w_scale", "-1"),
        ("Tp=[0.1,0]", "Tp", "0"),
        ("u_max=[20,nan]", "u_max", "nan"),
        ("formation_radius=[3,-1]", "formation_radius", "-1"),
        ("w_bar=[0.2]", "w_bar", "[0.2]"),
        # issue 10: multiple shooting
        ("solver.segments=3", "solver.segments", "3"),  # horizon_steps = 20
        ("solver.segments=0", "solver.segments", "0"),
        ("solver.continuation=0", "solver.continuation", "0"),
        # issue 12: neighbour-limited geometry
        ("topology_max_neighbors=0", "topology_max_neighbors", "0"),
        ("topology_cell_capacity=2.5", "topology_cell_capacity", "2.5"),
    ],
)
def test_bad_values_name_key_and_value(override, key, shown):
    if override.startswith("+model="):  # an unknown group option fails at compose time
        cfg = composed()
        cfg["model"] = override.split("=")[1]
    else:
        cfg = composed(*(["model=unicycle"] if override == "Q=[100,100,10]" else []), override)
    with pytest.raises(ConfigError) as info:
        validate(cfg)
    message = str(info.value)
    assert f"'{key}'" in message and shown in message, message


def test_apf_intensity_needs_a_radius():
    with pytest.raises(ConfigError, match="'apf.radius'"):
        validate(composed("apf.intensity=5"))
    study = validate(composed("apf.intensity=[null,5]", "apf.radius=[1,3.5]"))
    assert study.apf_intensity == (None, 5.0) and study.apf_radius == (1.0, 3.5)


def test_unknown_key_is_rejected_at_compose_time():
    from hydra.errors import ConfigCompositionException

    with pytest.raises(ConfigCompositionException):
        composed("gama=4")


def test_models_supply_their_defaults_and_lengths():
    thesis, unicycle = validate(composed()), validate(composed("model=unicycle"))
    assert thesis.Q == (10000.0, 500.0, 200.0) and len(thesis.master_ref) == 3
    assert unicycle.Q == (100.0, 100.0, 10.0, 10.0) and unicycle.R == (1.0, 1.0)
    assert unicycle.master_ref == (10.0, 5.0, 0.0, 0.0)  # SPEC §10
    assert validate(composed("model=unicycle", "Q=[1,2,3,4]")).Q == (1.0, 2.0, 3.0, 4.0)


def test_every_axis_of_the_registry_can_be_swept():
    from jaxugv.results.axes import AXES

    overrides = {
        "scenario": "[ideal,robust]",
        "gamma": "[4,10]",
        "seed": "[1,2]",
        "apf.radius": "[1,2]",
        "apf.intensity": "[5,10]",
        "disturbance.period": "[0.5,1]",
        "disturbance.tau": "[0.5,1]",
    }
    args = [f"{a.key}={overrides.get(a.key, '[0.5,2]')}" for a in AXES]
    study = validate(composed(*args))
    assert set(study.swept) == {a.key for a in AXES}
    assert all(len(study.values(a.key)) == 2 for a in AXES)


def test_the_shared_checks_name_key_and_value():
    # the helpers every study module checks its keys with (jaxugv.studies.config)
    from jaxugv.studies import config as c

    assert c.multiple_of("t_stop", 40.0, 0.01, "Ts") == 4000
    assert c.multiple_of("horizon.Tp", 0.25, 0.005, "horizon.rk4_step") == 50
    assert c.segments_of(20, 4) == 4 and c.segments_of(20, 20.0) == 20
    assert c.numbers("k", [3, 0.5], positive=True) == [3.0, 0.5]
    assert c.numbers("k", [0, -1]) == [0.0, -1.0]
    assert c.flag({}, "plots", True) is True
    c.one_value({"gamma": 4.0, "apf": {"radius": 1.0}}, ("gamma", "seed", "apf.radius"), "why")
    c.fixed_value({}, "formation.shape", "polygon", "why", default="polygon")
    c.fixed_value({"n_agents": 6}, "n_agents", 6, "why")
    refused = [
        (lambda: c.multiple_of("t_stop", 40.005, 0.01, "Ts"), "'t_stop' = 40.005", "Ts = 0.01"),
        (lambda: c.multiple_of("t", 1e-12, 0.01, "Ts"), "'t' = 1e-12", "multiple of Ts"),
        (lambda: c.segments_of(20, 3), "'solver.segments' = 3", "horizon_steps = 20"),
        (lambda: c.segments_of(20, 0, "horizon.M"), "'horizon.M' = 0", ">= 1"),
        (lambda: c.numbers("k", []), "'k' = []", "non-empty"),
        (lambda: c.numbers("k", [1, 2], length=3), "'k' = [1, 2]", "list of 3"),
        (lambda: c.numbers("k", [1, 0], positive=True), "'k' = [1, 0]", "numbers > 0"),
        (lambda: c.numbers("k", [1, -1], nonneg=True), "'k' = [1, -1]", "numbers >= 0"),
        (lambda: c.numbers("k", [1, True]), "'k' = [1, True]", "finite numbers"),
        (lambda: c.flag({"a": 1}, "a", False, "s.a"), "'s.a' = 1", "true or false"),
        (lambda: c.choice("k", "x", ("a", "b")), "'k' = 'x'", "one of a, b"),
        (lambda: c.one_value({"seed": [1]}, ("seed",), "why"), "'seed' = [1]", "why"),
        (lambda: c.one_value({"apf": {"radius": [1]}}, ["apf.radius"], "y"), "'apf.radius'", "y"),
        (lambda: c.fixed_value({"n_agents": 5}, "n_agents", 6, "six"), "'n_agents' = 5", "six"),
        (lambda: c.fixed_value({}, "n_agents", 6, "six"), "'n_agents' = None", "six"),
    ]
    for check, named, why in refused:
        with pytest.raises(ConfigError) as info:
            check()
        assert named in str(info.value) and why in str(info.value), str(info.value)


@pytest.mark.parametrize(
    "Tp, horizon_steps, want",
    [(0.1, 20, 1), (0.3, 60, 3), (0.5, 100, 20), (1.0, 200, 40), ([0.1, 1.0], 200, 40)],
)
def test_auto_segments_follow_the_longest_horizon(Tp, horizon_steps, want):
    """``solver.segments: auto``: single shooting at the thesis' Tp = 0.1, then segments of at
    most 0.1 s, and 0.025 s from Tp = 0.5 (a sweep: its longest Tp), dividing horizon_steps."""
    study = validate(base_config(Tp=Tp, horizon_steps=horizon_steps))
    assert study.solver.segments == want
    steps = study.solver.horizon_steps
    assert steps % want == 0 and max(study.axes["Tp"]) / want <= (0.1 if want < 10 else 0.025)


def test_segments_other_than_auto_or_an_integer_are_named():
    cfg = base_config()
    cfg["solver"]["segments"] = "many"
    with pytest.raises(ConfigError, match="'solver.segments' = 'many': expected auto or an"):
        validate(cfg)
