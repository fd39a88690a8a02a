"""Tuning experiment (experiments/tune.py): config errors before any compile; a few Adam steps
lower the training objective; the hydra entry point writes a complete tuning.json.

One compiled shape only (the subprocess run of the module fixture: 2 agents, 0.3 s, 2 training
seeds, 1 held-out seed): each shape of the closed-loop gradient takes about a minute to compile
on a 2-core CPU.
"""

import json
import math
import subprocess
import sys

import pytest
from conftest import ROOT
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from experiments import tune
from experiments.config import ConfigError
from experiments.tune_config import HELDOUT_START, validate_tune

REQUIRED = (
    "objective_initial",
    "objective_final",
    "heldout_initial",
    "heldout_final",
    "weights_initial",
    "weights_final",
    "grad_check_rel_err",
    "history",
    "excluded_train",
    "timings",
)


def composed(*overrides: str) -> dict:
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose(config_name="tune", overrides=list(overrides))
    return OmegaConf.to_container(cfg, resolve=True)


def test_default_tune_config():
    study, opts = validate_tune(composed())
    assert opts.iterations == 30 and opts.learning_rate == 0.05
    assert opts.train_seeds == tuple(range(8))
    assert opts.heldout_seeds == tuple(range(HELDOUT_START, HELDOUT_START + 8))
    assert not set(opts.train_seeds) & set(opts.heldout_seeds)
    assert opts.mask == (True, True, True, False, False)  # Q, R, P tuned; gamma, m fixed
    assert study.scenario == ("robust",) and study.gamma == (10.0,)
    assert study.n_agents == 6 and study.t_stop == 10.0  # n_agents from config.yaml
    assert study.seed == opts.train_seeds + opts.heldout_seeds


@pytest.mark.parametrize(
    "override, key, shown",
    [
        ("learning_rate=-0.1", "learning_rate", "-0.1"),
        ("learning_rate=0", "learning_rate", "0"),
        ("train_seeds=0", "train_seeds", "0"),
        ("heldout_seeds=0", "heldout_seeds", "0"),
        ("train_seeds=1001", "train_seeds", "1001"),
        ("iterations=0", "iterations", "0"),
        ("tune=[Q,W]", "tune", "W"),
        ("tune=[]", "tune", "[]"),
        ("tune=[Q,Q]", "tune", "['Q', 'Q']"),
        ("scenario=ideal", "scenario", "ideal"),
        ("scenario=[nominal,robust]", "scenario", "['nominal', 'robust']"),
        ("scenario=nominal", "tune", "gamma"),  # with tune=[Q,gamma] below
        ("tune=[apf_intensity]", "tune", "apf_intensity"),
        ("objective.safety_weight=-1", "objective.safety_weight", "-1"),
        ("grad_check_t_stop=0.005", "grad_check_t_stop", "0.005"),
        ("backtrack=maybe", "backtrack", "maybe"),
        ("t_stop=-1", "t_stop", "-1"),  # a base key, through experiments.config.validate
    ],
)
def test_bad_keys_fail_before_compiling(monkeypatch, tmp_path, override, key, shown):
    def boom(*args, **kwargs):
        raise AssertionError("compiled / built before the config was validated")

    monkeypatch.setattr(tune.jax, "jit", boom)
    monkeypatch.setattr(tune, "study_batch", boom)
    overrides = [override] + (["tune=[Q,gamma]"] if override == "scenario=nominal" else [])
    with pytest.raises(ConfigError) as info:
        tune.run(composed(*overrides), tmp_path)
    message = str(info.value)
    assert f"'{key}'" in message and shown in message, message
    assert not (tmp_path / "tuning.json").exists()


@pytest.fixture(scope="module")
def tuned(tmp_path_factory):
    """``experiments/tune.py`` through hydra, 3 Adam iterations on a small problem."""
    out = tmp_path_factory.mktemp("tune")
    cmd = [
        sys.executable,
        str(ROOT / "experiments" / "tune.py"),
        "iterations=3",
        "train_seeds=2",
        "heldout_seeds=1",
        "t_stop=0.3",
        "n_agents=2",
        "grad_check=false",
        f"hydra.run.dir={out}",
    ]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out, json.loads((out / "tuning.json").read_text())


def test_tune_writes_complete_results(tuned):
    out, result = tuned
    for key in REQUIRED:
        assert key in result, key
    for key in ("objective_initial", "objective_final", "heldout_initial", "heldout_final"):
        assert math.isfinite(result[key]), (key, result[key])
    for key in ("weights_initial", "weights_final", "weights_best"):
        w = result[key]
        assert len(w["Q"]) == 3 and len(w["R"]) == 2 and len(w["P"]) == 3
        assert all(math.isfinite(v) and v > 0 for v in w["Q"] + w["R"] + w["P"])
    assert result["weights_initial"]["Q"] == pytest.approx([10000.0, 500.0, 200.0])
    # gamma is not tuned: unchanged; Q, R, P moved
    assert result["weights_final"]["gamma"] == pytest.approx(10.0)
    assert result["weights_final"]["Q"] != pytest.approx(result["weights_initial"]["Q"])
    assert [h["iteration"] for h in result["history"]["train"]] == [0, 1, 2, 3]
    assert [h["iteration"] for h in result["history"]["heldout"]] == [0, 3]
    assert result["excluded_train"] == [0, 0, 0, 0]
    assert result["rejected_iterations"] == [] and result["final_iteration"] == 3
    assert result["heldout_excluded_final"] == 0
    lrs = [h["learning_rate"] for h in result["history"]["train"]]
    assert lrs == pytest.approx([0.05] * 4)
    assert all(math.isfinite(h["grad_norm"]) for h in result["history"]["train"])
    assert (out / "objective_history.png").stat().st_size > 0
    assert (out / "closed_loop.png").stat().st_size > 0
    assert not list(out.glob(".tuning.json.*"))  # the temporary file was replaced


def test_adam_iterations_decrease_training_objective(tuned):
    _, result = tuned
    values = [h["value"] for h in result["history"]["train"]]  # J(w_0), ..., J(w_3)
    assert all(b < a for a, b in zip(values, values[1:])), values
    assert result["objective_final"] < result["objective_initial"]
    assert result["objective_final"] == values[-1]
