"""Tuning experiment (experiments/tune.py): config errors before any compile; a few Adam steps
lower the training objective; the reported objectives are those of the reported weights on the
reported seeds; a rejected step restores the last kept weights (the shared loop alone, and
through the pipeline); the hydra entry point writes a complete tuning.json.

One compiled gradient shape only (the subprocess run of the module fixture: 2 agents, 0.3 s, 2
training seeds, 1 held-out seed), since compiling the closed-loop gradient dominates the time
of this file. In this process: one forward closed loop (the recomputed objectives) and, for the
backtracking tests, stand-in steps with no closed loop.
"""

import json
import math
import subprocess
import sys
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from conftest import ROOT
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

import jaxugv
from jaxugv.analysis.gradients import Weights, with_weights
from jaxugv.studies import tune
from jaxugv.studies.build import stack_params, study_batch
from jaxugv.studies.config import ConfigError
from jaxugv.studies.tune_config import HELDOUT_START, validate_tune
from jaxugv.studies.tuning_loop import descend, learning_rate, make_optimizer

pytestmark = pytest.mark.slow  # thesis-scale: tune.py runs end to end (a subprocess and in-process)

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
        ("t_stop=-1", "t_stop", "-1"),  # a base key, through jaxugv.studies.config.validate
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


#: the tuning run of the module fixture (2 agents, 0.3 s, 2 training seeds, 1 held-out seed)
TUNED = ("iterations=3", "train_seeds=2", "heldout_seeds=1", "t_stop=0.3", "n_agents=2",
         "grad_check=false")  # fmt: skip


@pytest.fixture(scope="module")
def tuned(tmp_path_factory):
    """``experiments/tune.py`` through hydra, 3 Adam iterations on a small problem."""
    out = tmp_path_factory.mktemp("tune")
    cmd = [sys.executable, str(ROOT / "experiments" / "tune.py"), *TUNED, f"hydra.run.dir={out}"]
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
    # gamma and m are not tuned: their gradient is masked, so Adam leaves them exactly
    for key in ("gamma", "apf_intensity"):
        assert result["weights_final"][key] == result["weights_initial"][key], key
    assert result["weights_final"]["gamma"] == 10.0
    # every iteration was accepted and the objective fell at each: the best is the last
    assert result["best_iteration"] == result["final_iteration"] == 3
    assert result["weights_best"] == result["weights_final"]
    assert result["objective_best"] == result["objective_final"]
    assert result["heldout_best"] == result["heldout_final"]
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


def test_the_first_step_is_adams_and_the_history_holds_the_weights(tuned):
    """Adam's first step from a zero state is ``-lr m/(sqrt(v) + eps) = -lr g/(|g| + eps)``:
    every tuned log-weight moves by the learning rate 0.05, to ``eps/|g|`` relative (``eps =
    1e-8``: 1e-4 holds for any |g| >= 1e-4), and the untuned gamma and m do not move. The
    history's weights are those reported: iteration 0 the initial ones, the last accepted the
    final ones."""
    _, result = tuned
    train = result["history"]["train"]
    assert train[0]["weights"] == result["weights_initial"]
    assert train[-1]["weights"] == result["weights_final"]
    w0, w1 = train[0]["weights"], train[1]["weights"]
    for key in ("Q", "R", "P"):
        step = np.log(np.asarray(w1[key])) - np.log(np.asarray(w0[key]))
        np.testing.assert_allclose(np.abs(step), 0.05, rtol=1e-4, err_msg=key)
    assert (w1["gamma"], w1["apf_intensity"]) == (w0["gamma"], w0["apf_intensity"])
    # that step, -lr sign(g), lowers J by lr |g|_1 to first order, and |g|_2 <= |g|_1 <= sqrt(8)
    # |g|_2 over the 8 tuned log-weights: the logged grad_norm is |g|_2 of the gradient at w_0
    # (10 % for the second-order term of a 5 % step)
    drop, lr_g = train[0]["value"] - train[1]["value"], 0.05 * train[0]["grad_norm"]
    assert 0.9 * lr_g <= drop <= 1.1 * np.sqrt(8) * lr_g, (drop, lr_g)


def test_adam_iterations_decrease_training_objective(tuned):
    _, result = tuned
    values = [h["value"] for h in result["history"]["train"]]  # J(w_0), ..., J(w_3)
    assert all(b < a for a, b in zip(values, values[1:])), values
    assert result["objective_final"] < result["objective_initial"]
    assert result["objective_final"] == values[-1]


def _weights(natural_units: dict) -> Weights:
    """:class:`Weights` of the natural-unit weights of ``tuning.json``."""
    log = lambda k: jnp.log(jnp.asarray(natural_units[k], jnp.float64))
    return Weights(log("Q"), log("R"), log("P"), jnp.asarray(1.0 / natural_units["gamma"]),
                   jnp.asarray(float(natural_units["apf_intensity"])))  # fmt: skip


def _objective(traj, ts: float, objective) -> np.ndarray:
    """The tuning objective of every lane of ``traj`` from its logged samples, in numpy, from
    the formula of jaxugv.analysis.gradients' docstring: ``1/N sum_i [Ts sum_k e' W e + c Ts sum_k
    sqrt(u1^2 + eps^2) + b Ts sum_k sum_(j != i) relu(d_safe - d_ij)^2]``, thesis position
    ``(x, x tan(theta))``."""
    s, e, u = (np.asarray(a) for a in (traj.s, np.asarray(traj.ref) - np.asarray(traj.s), traj.u))
    tracking = np.sum(np.asarray(objective.state_weight) * e**2, axis=-1)  # [B, T, N]
    consumption = np.sqrt(u[..., 0] ** 2 + objective.smooth_abs**2)
    p = np.stack([s[..., 0], s[..., 0] * np.tan(s[..., 2])], axis=-1)  # [B, T, N, 2]
    d = np.linalg.norm(p[..., :, None, :] - p[..., None, :, :], axis=-1)  # [B, T, N, N]
    n = d.shape[-1]
    short = np.where(np.eye(n, dtype=bool), 0.0, np.maximum(objective.safety_radius - d, 0.0))
    rate = (tracking + objective.consumption_weight * consumption
            + objective.safety_weight * np.sum(short**2, axis=-1))  # fmt: skip
    return np.mean(ts * np.sum(rate, axis=1), axis=-1)  # [B]


@pytest.fixture(scope="module")
def recomputed(tuned):
    """The objective of the initial and the final weights of ``tuning.json`` on the training
    seeds (0, 1) and the held-out seed (1000), recomputed in this process from trajectories of
    the plain closed loop (one batch, one compile) by :func:`_objective`."""
    _, result = tuned
    study, opts = validate_tune(composed(*TUNED))
    assert opts.train_seeds == (0, 1) and opts.heldout_seeds == (HELDOUT_START,)
    batch = study_batch(study)
    assert [p.seed for p in batch.points] == [0, 1, HELDOUT_START]
    lanes = [jax.tree.map(lambda a: jnp.asarray(a)[i], batch.params) for i in range(3)]
    weights = [_weights(result["weights_initial"]), _weights(result["weights_final"])]
    params = stack_params([with_weights(lane, w) for w in weights for lane in lanes])
    traj = jaxugv.simulate_batch(batch.problem, params)
    assert np.all(np.asarray(traj.status) == jaxugv.CONVERGED)
    J = _objective(traj, study.Ts, opts.objective).reshape(2, 3)  # [initial/final, seed]
    return {"train": J[:, :2].mean(axis=1), "heldout": J[:, 2]}


def test_reported_objectives_are_those_of_the_reported_weights_and_seeds(tuned, recomputed):
    """Training objective = mean over seeds 0, 1 and held-out = seed 1000, at the initial and
    the final weights, as recomputed: the same closed loops (the tuner's differentiable loop
    and the plain one agree to rounding, ~1e-14 relative over 31 samples): rtol 1e-9."""
    _, result = tuned
    for i, when in enumerate(("initial", "final")):
        assert result[f"objective_{when}"] == pytest.approx(recomputed["train"][i], rel=1e-9)
        assert result[f"heldout_{when}"] == pytest.approx(recomputed["heldout"][i], rel=1e-9)
    # the training and held-out seeds are distinct runs: their objectives differ
    assert abs(recomputed["train"][0] - recomputed["heldout"][0]) > 1e-6 * recomputed["train"][0]
    # the tuned weights lower the training objective, by the independent evaluation
    assert recomputed["train"][1] < recomputed["train"][0]


def test_a_rejected_step_restores_the_last_kept_weights(monkeypatch, tmp_path):
    """``backtrack=true``: a step whose weights exclude a training lane is rejected; the next
    evaluation is at the last weights that kept every lane, from their Adam state with the
    learning rate halved; final and best weights are kept ones. A stand-in for the closed loop
    (nothing is simulated): ``J = -sum log Q`` (gradient -1: Adam moves every log Q by exactly
    ``lr`` per step), every lane excluded where ``log Q1`` rose by more than 0.13, and then a
    lower mean (an excluded lane can lower it, the reason for the rule)."""
    log_q0 = np.log(10000.0)
    calls, states = [], []

    def objective(weights):
        excluded = weights.log_Q[0] > log_q0 + 0.13
        value = -jnp.sum(weights.log_Q) - jnp.where(excluded, 100.0, 0.0)
        return value, jnp.full(2, excluded)

    def make_step(problem, obj, optimizer, mask):
        @jax.jit
        def adam(weights, opt_state):
            (value, excluded), grad = jax.value_and_grad(objective, has_aux=True)(weights)
            grad = jax.tree.map(lambda g, m: g if m else jnp.zeros_like(g), grad, Weights(*mask))
            updates, new_state = optimizer.update(grad, opt_state, weights)
            return optax.apply_updates(weights, updates), new_state, value, grad, excluded

        def step(weights, opt_state, params):
            calls.append(jax.tree.map(np.asarray, weights))
            states.append(jax.tree.map(np.asarray, opt_state.inner_state))  # Adam's moments
            return adam(weights, opt_state)

        return step

    monkeypatch.setattr(tune, "make_step", make_step)
    monkeypatch.setattr(tune, "batch_objective", lambda problem, w, p, obj: objective(w))
    cfg = composed("iterations=5", "train_seeds=2", "heldout_seeds=1", "t_stop=0.3",
                   "n_agents=2", "grad_check=false", "plots=false", "tune=[Q]")  # fmt: skip
    result = tune.run(cfg, tmp_path)
    rise = [float(c.log_Q[0] - log_q0) for c in calls]  # the weights each iteration evaluated
    lr = 0.05
    np.testing.assert_allclose(rise, [0, lr, 2 * lr, 3 * lr, 2 * lr, 2.5 * lr], atol=1e-8)
    assert result["rejected_iterations"] == [3]
    train = result["history"]["train"]
    assert [h["rejected"] for h in train] == [False, False, False, True, False, False]
    assert [h["learning_rate"] for h in train] == pytest.approx([lr] * 4 + [lr / 2] * 2)
    np.testing.assert_array_equal(calls[4].log_Q, calls[2].log_Q)  # restored exactly, and
    for a, b in zip(jax.tree.leaves(states[4]), jax.tree.leaves(states[2])):  # Adam's state
        np.testing.assert_array_equal(a, b)
    assert not all(map(np.array_equal, jax.tree.leaves(states[3]), jax.tree.leaves(states[2])))
    # the final (and best) weights: the last evaluated, kept ones, never the excluded
    assert result["final_iteration"] == result["best_iteration"] == 5
    np.testing.assert_allclose(np.log(result["weights_final"]["Q"]), calls[5].log_Q, rtol=1e-14)
    assert result["excluded_final"] == 0 and result["excluded_train"] == [0, 0, 0, 2, 0, 0]
    for key in ("R", "P"):  # not tuned
        assert result["weights_final"][key] == result["weights_initial"][key]


class _Trial(NamedTuple):
    """A stand-in evaluation for :func:`descend`: kept or not, and its optimiser state."""

    kept: bool
    opt_state: object


@pytest.mark.parametrize("backtrack", [True, False])
def test_descend_rejects_unkept_weights_and_halves_the_learning_rate(backtrack):
    """The shared loop alone (:func:`jaxugv.studies.tuning_loop.descend`), on a stand-in: the
    weights are a number ``w`` that every accepted step raises by ``1 + learning rate``; the
    evaluations at ``w in {2, 3}`` are not kept. Backtracking rejects them and goes back to the
    last kept weights, the learning rate halved; without it every evaluation is accepted.
    Exact arithmetic on small binary fractions: compared with ``==``."""
    optimizer = make_optimizer(0.5)
    seen, accepted, rejected = [], [], []

    def evaluate(k, weights, opt_state):
        seen.append((k, float(weights), learning_rate(opt_state)))
        return _Trial(float(weights) not in (2.0, 3.0), opt_state)

    def accept(k, weights, trial):
        accepted.append(k)
        return weights + 1.0 + learning_rate(trial.opt_state), trial.opt_state

    w0 = jnp.asarray(0.0)
    descent = descend(evaluate, accept, lambda k, trial: rejected.append(k), w0,
                      optimizer.init(w0), iterations=4, backtrack=backtrack)  # fmt: skip
    if backtrack:
        # w: 0 -> 1.5 -> 3 (rejected: back to 1.5, lr 0.25) -> 2.75 -> 4
        assert seen == [(0, 0.0, 0.5), (1, 1.5, 0.5), (2, 3.0, 0.5), (3, 1.5, 0.25),
                        (4, 2.75, 0.25)]  # fmt: skip
        assert rejected == descent.rejected == [2] and accepted == [0, 1, 3, 4]
        assert (float(descent.weights), descent.iteration) == (2.75, 4)
    else:
        assert [w for _, w, _ in seen] == [0.0, 1.5, 3.0, 4.5, 6.0]
        assert rejected == descent.rejected == [] and accepted == [0, 1, 2, 3, 4]
        assert (float(descent.weights), descent.iteration) == (6.0, 4)
    assert descent.trial.kept  # the trial of the last accepted evaluation (w = 2.75 or 6)


def test_descend_never_rejects_before_a_kept_evaluation():
    """Unkept weights with no kept evaluation before them are accepted (nothing to go back to);
    the first kept evaluation becomes the restore point."""
    optimizer = make_optimizer(1.0)
    kept = [False, False, True, False, True]  # by evaluation, in order
    seen = []

    def evaluate(k, weights, opt_state):
        seen.append((float(weights), learning_rate(opt_state)))
        return _Trial(kept[len(seen) - 1], opt_state)

    w0 = jnp.asarray(0.0)
    descent = descend(evaluate, lambda k, w, t: (w + 1.0, optimizer.init(w)), lambda k, t: None,
                      w0, optimizer.init(w0), iterations=4)  # fmt: skip
    # evaluations 0, 1 unkept, accepted; 2 kept (w = 2); 3 unkept: rejected, back to w = 2
    assert seen == [(0.0, 1.0), (1.0, 1.0), (2.0, 1.0), (3.0, 1.0), (2.0, 0.5)]
    assert descent.rejected == [3] and descent.iteration == 4 and float(descent.weights) == 2.0
