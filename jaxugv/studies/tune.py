"""``python experiments/tune.py KEY=VALUE ...``: tune the NMPC weights by gradient (issue 5).

Adam (optax) on the log-weights ``log Q, log R, log P`` (shared by every agent; ``1/gamma`` and
the APF intensity linear, projected onto ``>= 0``), starting from the config's weights (the
thesis weights), minimising the mean closed-loop objective of :mod:`jaxugv.analysis.gradients`
over the training seeds ``0..train_seeds-1``. Weights not listed in ``tune`` get zero gradient,
hence zero Adam updates. The held-out objective (seeds ``1000..``) is evaluated at the start,
every ``heldout_every`` iterations and at the end. Optionally a finite-difference check of the
gradient runs first on a short problem (``grad_check_seeds`` seeds, ``grad_check_t_stop`` s).

Writes ``tuning.json`` (atomically) into the hydra run directory: initial / final / best
objectives (training and held-out), the weights in natural units, the gradient-check error, the
per-iteration history (each training evaluation's objective, weights, gradient norm, learning
rate) and timings; and, unless ``plots=false``, ``objective_history.png`` and
``closed_loop.png`` (state errors of the master and one follower for the first held-out seed,
thesis weights against the final weights).

**Diverged lanes.** :func:`jaxugv.analysis.gradients.batch_objective_and_grad` excludes
diverged lanes from the mean, so weights that make the hard seeds diverge can *lower* the
reported mean. With ``backtrack=true`` (default) a step whose weights exclude any training lane
is rejected: the weights go back to the last ones that kept every lane and the learning rate is
halved (:func:`jaxugv.studies.tuning_loop.descend`; the ``rejected`` flag and ``learning_rate``
of each iteration are in the history).

``weights_final`` are the weights of the last accepted evaluation (``objective_final`` is their
training objective, ``heldout_final`` their held-out one); since Adam may overshoot,
``weights_best`` / ``objective_best`` are also reported: among the evaluated, accepted weights,
those with the fewest excluded lanes, then the lowest training objective.

``worst_case=true`` tunes against the attack instead (:mod:`jaxugv.studies.robust_tuning`): this
module validates the config and dispatches (it imports that module, never the other way).
"""

from __future__ import annotations

import jaxugv.runtime.host  # noqa: F401  (first, before JAX: the process-level set-up)

# isort: split
import dataclasses
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import hydra
import jax
import jax.numpy as jnp
import numpy as np
import optax
from omegaconf import DictConfig

import jaxugv
from jaxugv.analysis.gradients import (
    Objective,
    Weights,
    batch_objective,
    batch_objective_and_grad,
    finite_difference_check,
    weights_of,
    with_weights,
)
from jaxugv.runtime.chunks import take_lanes
from jaxugv.runtime.host import run_job
from jaxugv.studies import robust_tuning
from jaxugv.studies.build import point_params, stack_params, study_batch
from jaxugv.studies.overrides import PARQUET_UNREAD, SHARDS_UNREAD, Keys
from jaxugv.studies.tune_config import TuneOptions, validate_tune
from jaxugv.studies.tuning_loop import (
    descend,
    finite,
    learning_rate,
    make_optimizer,
    masked,
    natural,
    project,
    write_json,
)

log = logging.getLogger(__name__)


def make_step(problem, objective: Objective, optimizer, mask: tuple[bool, ...]):
    """``jit``-ed ``step(weights, opt_state, params) -> (weights, opt_state, value, grad,
    excluded)``: value and gradient at ``weights`` (untuned fields' gradient zeroed), one
    optimizer update, ``1/gamma`` and the APF intensity projected onto ``>= 0``."""

    def step(weights, opt_state, params):
        res = batch_objective_and_grad(problem, weights, params, objective)
        grad = masked(res.grad, mask)
        updates, opt_state = optimizer.update(grad, opt_state, weights)
        new = project(optax.apply_updates(weights, updates))
        return new, opt_state, res.value, grad, res.excluded

    return jax.jit(step)


def build_batches(study, opts: TuneOptions):
    """``(problem, train_params, heldout_params, first)``: the seeds of ``study`` (training then
    held-out, in order) as one stacked batch split with ``take_lanes``; ``first``: the params of
    the first point (the config's weights)."""
    batch = study_batch(study)  # distinct seeds: one lane per point
    n_train = len(opts.train_seeds)
    train = take_lanes(batch.params, np.arange(n_train))
    heldout = take_lanes(batch.params, np.arange(n_train, len(batch.points)))
    return batch.problem, train, heldout, point_params(study, batch.points[0])


def grad_check(study, opts: TuneOptions, weights: Weights) -> dict:
    """:func:`jaxugv.analysis.gradients.finite_difference_check` on a short run of the same
    formation."""
    short = dataclasses.replace(study, t_stop=opts.grad_check_t_stop).with_axis(
        "seed", range(opts.grad_check_seeds)
    )
    batch = study_batch(short)
    return finite_difference_check(batch.problem, weights, batch.params, opts.objective)


class _Point(NamedTuple):
    """Evaluated weights that were accepted: their training objective and excluded lanes."""

    weights: Weights
    value: float
    excluded: int
    iteration: int


@dataclass(frozen=True)
class _Evaluated:
    """One evaluation of the training objective (a trial of :func:`descend`)."""

    kept: bool  # no training lane excluded, a finite value
    value: float
    excluded: int
    row: dict  # its row of the training history, but for ``rejected``
    step: tuple  # (weights, optimiser state) after the update from these weights


@dataclass
class _HeldOut:
    """The objective on the held-out seeds; ``__call__`` records it in :attr:`history`."""

    problem: object
    params: object
    objective: Objective
    history: list = field(default_factory=list)

    def __post_init__(self):
        problem, objective = self.problem, self.objective
        self._evaluate = jax.jit(lambda w, p: batch_objective(problem, w, p, objective))

    def value(self, weights) -> float:
        """The held-out objective of ``weights`` (not recorded)."""
        return float(self._evaluate(weights, self.params)[0])

    def __call__(self, weights, k: int) -> tuple[float, float]:
        """``(objective, seconds)`` of ``weights`` at iteration ``k``, recorded."""
        t0 = time.perf_counter()
        value, excluded = self._evaluate(weights, self.params)
        value = float(value)
        dt = time.perf_counter() - t0
        n_excl = int(np.sum(excluded))
        self.history.append({"iteration": k, "value": finite(value), "excluded": n_excl})
        log.info("iteration %3d: held-out objective %.6g (%d excluded, %.2f s)", k, value,
                 n_excl, dt)  # fmt: skip
        return value, dt


@dataclass
class _SeedTuner:
    """The callables of :func:`descend` on the training seeds, and what they record."""

    step: Callable  # make_step's
    train: object  # the training lanes
    opts: TuneOptions
    heldout: _HeldOut
    history: list = field(default_factory=list)  # the training rows, one per evaluation
    step_times: list = field(default_factory=list)
    best: _Point | None = None  # fewest excluded lanes first, then the lowest objective

    def evaluate(self, k: int, weights, opt_state) -> _Evaluated:
        t0 = time.perf_counter()
        new, new_state, value, grad, excluded = self.step(weights, opt_state, self.train)
        value = float(value)
        self.step_times.append(time.perf_counter() - t0)
        n_excl = int(np.sum(excluded))
        row = {"iteration": k, "value": finite(value), "excluded": n_excl,
               "grad_norm": float(optax.tree.norm(grad)),
               "learning_rate": learning_rate(opt_state),
               "weights": natural(weights)}  # fmt: skip
        kept = n_excl == 0 and math.isfinite(value)
        return _Evaluated(kept, value, n_excl, row, (new, new_state))

    def accept(self, k: int, weights, trial: _Evaluated):
        self._record(k, trial, rejected=False)
        best = self.best
        if math.isfinite(trial.value) and (
            best is None or (trial.excluded, trial.value) < (best.excluded, best.value)
        ):
            self.best = _Point(weights, trial.value, trial.excluded, k)
        nxt = k + 1  # the held-out objective of the next weights, every heldout_every
        if nxt % self.opts.heldout_every == 0 and nxt < self.opts.iterations:
            self.heldout(trial.step[0], nxt)
        return trial.step

    def reject(self, k: int, trial: _Evaluated) -> None:
        self._record(k, trial, rejected=True)

    def _record(self, k: int, trial: _Evaluated, rejected: bool) -> None:
        row = dict(trial.row, rejected=rejected)
        self.history.append(row)
        log.info(
            "iteration %3d: training objective %.6g, %d of %d lanes excluded, |grad| %.3e,"
            " learning rate %.3g (%.2f s%s)%s",
            k,
            trial.value,
            trial.excluded,
            len(self.opts.train_seeds),
            row["grad_norm"],
            row["learning_rate"],
            self.step_times[-1],
            ", compile included" if k == 0 else "",
            ": step rejected, back to the last weights that kept every lane, learning rate halved"
            if rejected
            else "",
        )


def run(cfg: dict, out_dir: Path) -> dict:
    """Validate ``cfg`` (before anything is compiled), tune, write ``tuning.json`` and figures:
    on the training seeds, or against the attack (``worst_case=true``)."""
    study, opts = validate_tune(cfg)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if opts.worst_case is not None:
        return robust_tuning.run(study, opts, out_dir)
    return tune_seeds(study, opts, out_dir)


def tune_seeds(study, opts: TuneOptions, out_dir: Path) -> dict:
    """Adam on the mean objective of the training seeds, the held-out seeds scored; write
    ``tuning.json`` and the figures (the module docstring)."""
    t_start = time.perf_counter()
    problem, train, heldout, first = build_batches(study, opts)
    w0 = weights_of(first)  # the config's (thesis) weights, shared by every agent
    _log_start(study, opts)
    timings: dict[str, float] = {}
    check = _checked_gradient(study, opts, w0, timings)
    optimizer = make_optimizer(opts.learning_rate)
    scorer = _HeldOut(problem, heldout, opts.objective)
    heldout_initial, timings["heldout_first_s"] = scorer(w0, 0)
    step = make_step(problem, opts.objective, optimizer, opts.mask)
    tuner = _SeedTuner(step, train, opts, scorer)
    descent = descend(tuner.evaluate, tuner.accept, tuner.reject, w0, optimizer.init(w0),
                      iterations=opts.iterations, backtrack=opts.backtrack)  # fmt: skip
    final = _Point(descent.weights, descent.trial.value, descent.trial.excluded, descent.iteration)
    heldout_final, _ = scorer(final.weights, opts.iterations)
    best = tuner.best or final
    if best.iteration == final.iteration:
        heldout_best = heldout_final
    elif best.iteration == 0:
        heldout_best = heldout_initial
    else:
        heldout_best = scorer.value(best.weights)
    times = tuner.step_times
    timings["step_first_s"] = times[0]  # compile included
    timings["step_mean_s"] = float(np.mean(times[1:])) if len(times) > 1 else None
    timings["total_s"] = time.perf_counter() - t_start
    history = {"train": tuner.history, "heldout": scorer.history}
    result = _result(study, opts, w0, final, best, (heldout_initial, heldout_final, heldout_best),
                     descent.rejected, check, history, timings)  # fmt: skip
    write_json(out_dir / "tuning.json", result)
    log.info(
        "training objective %.6g -> %.6g (best %.6g at iteration %d), held-out %.6g -> %.6g;"
        " %.1f s in all; tuning.json in %s",
        result["objective_initial"],
        final.value,
        best.value,
        best.iteration,
        heldout_initial,
        heldout_final,
        timings["total_s"],
        out_dir,
    )
    log.info("weights: %s -> %s", natural(w0), natural(final.weights))
    if opts.plots:
        _write_figures(
            out_dir, problem, heldout, w0, final.weights, history, study, opts.heldout_seeds[0]
        )
    return result


def _log_start(study, opts: TuneOptions) -> None:
    log.info(
        "tuning %s of %d agents, %s, %.3g s (%d steps): %d training seeds, %d held-out seeds,"
        " %d Adam iterations, learning rate %g",
        "/".join(opts.tune),
        study.n_agents,
        study.scenario[0] + (f" gamma={study.gamma[0]:g}" if study.scenario[0] == "robust" else ""),
        study.t_stop,
        study.n_steps,
        len(opts.train_seeds),
        len(opts.heldout_seeds),
        opts.iterations,
        opts.learning_rate,
    )


def _checked_gradient(study, opts: TuneOptions, w0: Weights, timings: dict) -> dict | None:
    """:func:`grad_check` where ``grad_check=true`` (its time in ``timings``), else ``None``."""
    if not opts.grad_check:
        return None
    t0 = time.perf_counter()
    check = grad_check(study, opts, w0)
    timings["grad_check_s"] = time.perf_counter() - t0
    log.info(
        "gradient check (%d seeds, %.3g s): relative error %.3e over %d directions"
        " (%.1f s, compile included)",
        opts.grad_check_seeds,
        opts.grad_check_t_stop,
        check["rel_err"],
        len(check["pairs"]),
        timings["grad_check_s"],
    )
    return check


def _result(study, opts, w0, final: _Point, best: _Point, heldouts, rejected, check, history,
            timings) -> dict:  # fmt: skip
    """``tuning.json`` (``heldouts``: the held-out objectives of the initial, the final and the
    best weights)."""
    heldout_initial, heldout_final, heldout_best = heldouts
    return {
        "objective_initial": history["train"][0]["value"],
        "objective_final": finite(final.value),
        "heldout_initial": finite(heldout_initial),
        "heldout_final": finite(heldout_final),
        "objective_best": finite(best.value),
        "heldout_best": finite(heldout_best),
        "best_iteration": best.iteration,
        "final_iteration": final.iteration,
        "excluded_final": final.excluded,
        "heldout_excluded_initial": history["heldout"][0]["excluded"],
        "heldout_excluded_final": history["heldout"][-1]["excluded"],
        "rejected_iterations": rejected,
        "weights_initial": natural(w0),
        "weights_final": natural(final.weights),
        "weights_best": natural(best.weights),
        "grad_check_rel_err": None if check is None else check["rel_err"],
        "grad_check_pairs": None if check is None else check["pairs"],
        "tuned": list(opts.tune),
        "learning_rate": opts.learning_rate,
        "iterations": opts.iterations,
        "train_seeds": list(opts.train_seeds),
        "heldout_seeds": list(opts.heldout_seeds),
        "scenario": study.scenario[0],
        "gamma": study.gamma[0],
        "n_agents": study.n_agents,
        "t_stop": study.t_stop,
        "objective": opts.objective._asdict(),
        "history": history,
        "excluded_train": [h["excluded"] for h in history["train"]],
        "timings": timings,
    }


def _write_figures(out_dir, problem, heldout, w0, w1, history, study, seed: int) -> None:
    import matplotlib.pyplot as plt

    from jaxugv.viz import plotting

    fig, ax = plt.subplots(figsize=(6, 4))
    tr = [(h["iteration"], h["value"]) for h in history["train"] if h["value"] is not None]
    ho = [(h["iteration"], h["value"]) for h in history["heldout"] if h["value"] is not None]
    if tr:
        ax.plot(*zip(*tr), "o-", ms=3, label="training seeds")
    if ho:
        ax.plot(*zip(*ho), "s--", ms=4, label="held-out seeds")
    ax.set_xlabel("Adam iteration")
    ax.set_ylabel("closed-loop objective J")
    ax.set_title("objective over the tuning iterations")
    ax.grid(True, alpha=0.3)
    ax.legend()
    plotting.save(fig, out_dir / "objective_history.png")

    lane = jax.tree.map(lambda a: jnp.asarray(a)[0], heldout)  # the first held-out seed
    lanes = stack_params([with_weights(lane, w) for w in (w0, w1)])
    traj = jaxugv.simulate_batch(problem, lanes)
    err = np.asarray(traj.ref) - np.asarray(traj.s)  # [2, T, N, nx]
    t = study.Ts * np.arange(err.shape[1])
    agents = [0] if study.n_agents == 1 else [0, 1]
    states = problem.model.states  # the study's vehicle model names its state components
    fig, axes = plt.subplots(len(states), 1, figsize=(7, 7), sharex=True, squeeze=False)
    axes = axes[:, 0]
    for c, name in enumerate(states):
        for i in agents:
            who = "master" if i == 0 else f"follower {i}"
            for b, (label, style) in enumerate((("thesis weights", "--"), ("tuned", "-"))):
                axes[c].plot(t, err[b, :, i, c], style, lw=1, label=f"{who}, {label}")
        axes[c].set_ylabel(f"e_{name}")
        axes[c].grid(True, alpha=0.3)
    axes[0].legend(fontsize=7)
    axes[-1].set_xlabel("t (s)")
    axes[0].set_title(f"closed loop before / after tuning (held-out seed {seed})")
    plotting.save(fig, out_dir / "closed_loop.png")


KEYS = Keys(
    "tune.py",
    unread={
        "seed": "it trains on seeds 0..train_seeds-1 and holds out seeds from 1000",
        **SHARDS_UNREAD,
        **PARQUET_UNREAD,
    },
)


@hydra.main(config_path="../conf", config_name="tune", version_base="1.3")
def main(cfg: DictConfig) -> float:
    result = run_job(run, cfg, log, KEYS)
    final = result["worst_case"]["heldout_final"] if "worst_case" in result else None
    return float(result.get("objective_final") or final or math.nan)
