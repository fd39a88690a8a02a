"""Bad input, as a demanding user types it: every entry point refuses it before anything compiles,
with the key in a one-line message (issue 21).

Each case goes the way of a command line: hydra composes the entry point's config with the
overrides, :func:`jaxugv.studies.overrides.check` reads the overrides against the config composed
without them (what :func:`jaxugv.runtime.host.run_job` does), then the entry point's ``run``
validates the rest. XLA's compile entry point is patched to raise (``no_compile``, conftest), so
a case that reached a compile fails the test instead of passing it.
"""

from __future__ import annotations

import subprocess
import sys

import pytest
from conftest import ROOT
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from jaxugv.studies import horizon, montecarlo, overrides, run, thesis, tune, worstcase
from jaxugv.studies.config import ConfigError

ENTRIES = {  # script: (config name, module, its run function)
    "run.py": ("config", run, run.run),
    "montecarlo.py": ("montecarlo", montecarlo, montecarlo.run),
    "worstcase.py": ("worstcase", worstcase, worstcase.run),
    "tune.py": ("tune", tune, tune.run),
    "thesis.py": ("thesis", thesis, thesis.run_thesis),
    "horizon.py": ("horizon", horizon, horizon.run_horizon),
}

CASES = [  # (script, overrides, key named, text the message shows)
    # keys that would be ignored
    ("run.py", ["gamma=5", "gamma=12"], "gamma", "twice (gamma=5, gamma=12)"),
    ("run.py", ["+foo=1"], "foo", "+foo=1"),
    ("run.py", ["+solver.segmnts=2"], "solver.segmnts", "did you mean solver.segments"),
    ("run.py", ["++topology_max_neighbour=3"], "topology_max_neighbour", "topology_max_neighbors"),
    ("run.py", ["~gamma"], "gamma", "cannot be removed"),
    ("run.py", ["worstcase.iterations=2"], "worstcase.iterations", "not read by run.py"),
    ("run.py", ["+model_module=this"], "model_module", "+model_module=this"),
    ("montecarlo.py", ["seed=[1,2]", "seeds=2"], "seed", "seed_list"),
    ("montecarlo.py", ["seeds=2", "seed_list=[1,2]"], "seeds", "'seed_list'"),
    ("tune.py", ["+bogus=1"], "bogus", "not a key of tune.py"),
    ("tune.py", ["+objective.foo=1"], "objective.foo", "not a key of tune.py"),
    ("tune.py", ["seed=3"], "seed", "train_seeds"),
    ("horizon.py", ["+horizon.bogus=1"], "horizon.bogus", "not a key of horizon.py"),
    ("horizon.py", ["gamma=5"], "gamma", "horizon.Tp"),
    ("thesis.py", ["gamma=5"], "gamma", "thesis.gammas"),
    ("thesis.py", ["+thesis.gamas=[1]"], "thesis.gamas", "thesis.gammas"),
    ("worstcase.py", ["+worstcase.restart=2"], "worstcase.restart", "worstcase.restarts"),
    # values that cannot give the model's answer
    ("run.py", ["Ts=0.5", "t_stop=1"], "Ts", "Tp = 0.1"),
    ("run.py", ["Ts=0.05", "t_stop=1", "Tp=[0.1,0.02]"], "Ts", "Tp = 0.02"),
    ("run.py", ["solver.tol=1e-300", "solver.rtol=0"], "solver.tol", "float64"),
    ("worstcase.py", ["Ts=0.5", "t_stop=1"], "Ts", "0.5"),
    ("tune.py", ["solver.tol=1e-300", "solver.rtol=0"], "solver.tol", "1e-300"),
    ("montecarlo.py", ["seeds=0"], "seeds", "0"),
    ("montecarlo.py", ["seed_list=[1,1]"], "seed_list", "[1, 1]"),
]


def composed(config_name: str, extra: list[str]) -> dict:
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose(config_name=config_name, overrides=extra)
    cfg = OmegaConf.to_container(cfg, resolve=True)
    cfg["compilation_cache"] = None
    return cfg


@pytest.mark.parametrize("script, given, key, shown", CASES)
def test_bad_input_is_refused_before_compiling(no_compile, tmp_path, script, given, key, shown):
    config_name, module, run_fn = ENTRIES[script]
    groups = [o for o in given if o.startswith("model=")]
    with pytest.raises(ConfigError) as info:
        overrides.check(given, composed(config_name, groups), module.KEYS, groups=["model"])
        run_fn(composed(config_name, given), tmp_path)
    message = str(info.value)
    assert f"'{key}'" in message and shown in message, message
    assert "\n" not in message
    assert not any(tmp_path.iterdir()), "a refused config wrote results"


def test_good_overrides_pass_the_check():
    base = composed("config", [])
    given = ["gamma=[4,10]", "model=unicycle", "++seed=3", "hydra.run.dir=x", "solver.tol=1e-9"]
    overrides.check(given, base, run.KEYS, groups=["model"])  # no error


def test_the_base_config_is_composed_only_for_an_addition():
    # under hydra the base comes as a function: a change of a key the config lacks is hydra's
    # refusal, so only an addition (+, ++) needs the base's keys
    composes = []

    def base():
        composes.append(1)
        return composed("config", [])

    changes = ["gamma=[4,10]", "model=unicycle", "solver.tol=1e-9", "hydra.run.dir=x"]
    overrides.check(changes, base, run.KEYS, groups=["model"])
    assert composes == []
    with pytest.raises(ConfigError, match=r"'solver\.segmnts'"):
        overrides.check([*changes, "+solver.segmnts=2"], base, run.KEYS, groups=["model"])
    assert composes == [1]


@pytest.mark.parametrize(
    "given, message",
    [
        (["gamma=5", "gamma=12"], "config key 'gamma' is given twice"),
        (["+solver.segmnts=2"], "config key 'solver.segmnts' (+solver.segmnts=2) is not a key"),
    ],
)
def test_the_command_line_reports_one_line_and_no_traceback(tmp_path, given, message):
    cmd = [sys.executable, str(ROOT / "experiments" / "run.py"), *given]
    out = subprocess.run(
        [*cmd, f"hydra.run.dir={tmp_path}"], capture_output=True, text=True, timeout=120
    )
    assert out.returncode != 0
    assert "Traceback" not in out.stderr + out.stdout
    last = out.stderr.strip().splitlines()[-1]
    assert last.startswith(f"config error: {message}"), out.stderr
    assert not (tmp_path / "metrics.csv").exists()


def test_single_shooting_at_a_long_horizon_is_warned_before_compiling(no_compile, caplog):
    from jaxugv.studies.config import SINGLE_SHOOTING_MAX_TP, validate

    validate(composed("config", ["Tp=[0.1,0.4]", "t_stop=0.5"]))
    assert "solver.segments" not in caplog.text
    long = 1.25 * SINGLE_SHOOTING_MAX_TP
    study = validate(composed("config", [f"Tp={long}", "t_stop=0.5"]))
    assert study.solver.segments > 1 and "single shooting" not in caplog.text  # auto: multiple
    validate(composed("config", [f"Tp={long}", "t_stop=0.5", "solver.segments=1"]))
    assert f"Tp = {long} with single shooting" in caplog.text
    assert "solver.segments=auto (here 20," in caplog.text  # 0.625 s of 20 steps: 1 a segment
