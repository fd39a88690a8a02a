"""``python experiments/tune.py KEY=VALUE ...``: tune the NMPC weights by gradient (issue 5).

Adam (optax) on the log-weights ``log Q, log R, log P`` (shared by every agent; ``1/gamma`` and
the APF intensity linear, projected onto ``>= 0``), starting from the config's weights (the
thesis weights), minimising the mean closed-loop objective of :mod:`jaxugv.analysis.gradients` over
the
training seeds ``0..train_seeds-1``. Weights not listed in ``tune`` get zero gradient, hence zero
Adam updates. The held-out objective (seeds ``1000..``) is evaluated at the start, every
``heldout_every`` iterations and at the end. Optionally a finite-difference check of the gradient
runs first on a short problem (``grad_check_seeds`` seeds, ``grad_check_t_stop`` s).

Writes ``tuning.json`` (atomically) into the hydra run directory: initial / final / best
objectives (training and held-out), the weights in natural units, the gradient-check error, the
per-iteration history and timings; and, unless ``plots=false``, ``objective_history.png`` and
``closed_loop.png`` (state errors of the master and one follower for the first held-out seed,
thesis weights against the final weights).

**Diverged lanes.** :func:`jaxugv.analysis.gradients.batch_objective_and_grad` excludes diverged
lanes
from the mean, so weights that make the hard seeds diverge can *lower* the reported mean. With
``backtrack=true`` (default) a step whose weights exclude any training lane is rejected: the
weights go back to the last ones that kept every lane and the learning rate is halved (the
``rejected`` flag and ``learning_rate`` of each iteration are in the history).

``weights_final`` are the weights of the last accepted evaluation (``objective_final`` is their
training objective, ``heldout_final`` their held-out one); since Adam may overshoot,
``weights_best`` / ``objective_best`` are also reported: among the evaluated, accepted weights,
those with the fewest excluded lanes, then the lowest training objective.
"""

from __future__ import annotations

import jaxugv.runtime.host  # noqa: F401  (first, before JAX: the process-level set-up)

# isort: split
import dataclasses
import json
import logging
import math
import time
from pathlib import Path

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
from jaxugv.results import store
from jaxugv.runtime.chunks import take_lanes
from jaxugv.runtime.host import run_job
from jaxugv.studies.build import point_params, stack_params, study_batch
from jaxugv.studies.overrides import Keys
from jaxugv.studies.tune_config import TuneOptions, validate_tune

log = logging.getLogger(__name__)


def make_step(problem, objective: Objective, optimizer, mask: tuple[bool, ...]):
    """``jit``-ed ``step(weights, opt_state, params) -> (weights, opt_state, value, grad,
    excluded)``: value and gradient at ``weights`` (untuned fields' gradient zeroed), one
    optimizer update, ``1/gamma`` and the APF intensity projected onto ``>= 0``."""
    mask_tree = Weights(*mask)

    def step(weights, opt_state, params):
        res = batch_objective_and_grad(problem, weights, params, objective)
        grad = jax.tree.map(lambda g, m: g if m else jnp.zeros_like(g), res.grad, mask_tree)
        updates, opt_state = optimizer.update(grad, opt_state, weights)
        new = optax.apply_updates(weights, updates)
        new = new._replace(
            inv_gamma=jnp.maximum(new.inv_gamma, 0.0),
            apf_intensity=jnp.maximum(new.apf_intensity, 0.0),
        )
        return new, opt_state, res.value, grad, res.excluded

    return jax.jit(step)


def natural(weights: Weights) -> dict:
    """Weights in natural units (``exp`` of the log-diagonals, ``gamma = 1 / inv_gamma``)."""
    inv_gamma = float(weights.inv_gamma)
    return {
        "Q": np.exp(np.asarray(weights.log_Q)).tolist(),
        "R": np.exp(np.asarray(weights.log_R)).tolist(),
        "P": np.exp(np.asarray(weights.log_P)).tolist(),
        "gamma": 1.0 / inv_gamma if inv_gamma > 0 else math.inf,
        "apf_intensity": float(weights.apf_intensity),
    }


def _finite(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None  # JSON has no nan / inf


def _json_safe(obj):
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None if math.isnan(obj) else ("inf" if obj > 0 else "-inf")
    return obj


def write_json(path: Path, data: dict) -> None:
    """Write ``data`` as JSON with the store's atomic writer (temp file, then rename)."""

    def write(fh):
        json.dump(_json_safe(data), fh, indent=2)
        fh.write("\n")

    store.atomic_write(Path(path), write, binary=False)


def build_batches(study, opts: TuneOptions):
    """``(problem, train_params, heldout_params)``: the seeds of ``study`` (training then
    held-out, in order) as one stacked batch split with ``take_lanes``."""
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


def run(cfg: dict, out_dir: Path) -> dict:
    """Validate ``cfg`` (before anything is compiled), tune, write ``tuning.json`` and figures."""
    study, opts = validate_tune(cfg)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if opts.worst_case is not None:  # against the attack (experiments/robust_tuning.py)
        from jaxugv.studies import robust_tuning

        return robust_tuning.run(study, opts, out_dir)
    t_start = time.perf_counter()
    problem, train, heldout, first = build_batches(study, opts)
    w0 = weights_of(first)  # the config's (thesis) weights, shared by every agent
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
    timings: dict[str, float] = {}
    check = None
    if opts.grad_check:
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

    optimizer = optax.inject_hyperparams(optax.adam)(learning_rate=opts.learning_rate)
    step = make_step(problem, opts.objective, optimizer, opts.mask)
    heldout_eval = jax.jit(lambda w, p: batch_objective(problem, w, p, opts.objective))

    def evaluate_heldout(w, k):
        t0 = time.perf_counter()
        value, excluded = heldout_eval(w, heldout)
        value = float(value)
        dt = time.perf_counter() - t0
        history["heldout"].append(
            {"iteration": k, "value": _finite(value), "excluded": int(np.sum(excluded))}
        )
        log.info(
            "iteration %3d: held-out objective %.6g (%d excluded, %.2f s)",
            k,
            value,
            int(np.sum(excluded)),
            dt,
        )
        return value, dt

    history = {"train": [], "heldout": []}
    heldout_initial, timings["heldout_first_s"] = evaluate_heldout(w0, 0)
    weights, opt_state = w0, optimizer.init(w0)
    accepted = None  # (weights, optimizer state) of the last evaluation that kept every lane
    final = best = None  # (weights, value, excluded, iteration) of evaluated, kept weights
    rejected, step_times = [], []
    # iteration k evaluates J(w_k) and its gradient, then steps; the extra last call
    # (k = iterations) only evaluates J(w_final): its update is discarded
    for k in range(opts.iterations + 1):
        t0 = time.perf_counter()
        new, new_state, value, grad, excluded = step(weights, opt_state, train)
        value = float(value)
        dt = time.perf_counter() - t0
        step_times.append(dt)
        gnorm = float(optax.global_norm(grad))
        n_excl = int(np.sum(excluded))
        lr = float(opt_state.hyperparams["learning_rate"])
        reject = (
            opts.backtrack and (n_excl > 0 or not math.isfinite(value)) and accepted is not None
        )
        history["train"].append(
            {
                "iteration": k,
                "value": _finite(value),
                "excluded": n_excl,
                "grad_norm": gnorm,
                "learning_rate": lr,
                "rejected": bool(reject),
            }
        )
        log.info(
            "iteration %3d: training objective %.6g, %d of %d lanes excluded, |grad| %.3e,"
            " learning rate %.3g (%.2f s%s)%s",
            k,
            value,
            n_excl,
            len(opts.train_seeds),
            gnorm,
            lr,
            dt,
            ", compile included" if k == 0 else "",
            ": step rejected, back to the last weights that kept every lane, learning rate halved"
            if reject
            else "",
        )
        if reject:
            rejected.append(k)
            weights, state = accepted
            hyper = dict(state.hyperparams, learning_rate=state.hyperparams["learning_rate"] / 2)
            opt_state = accepted[1]._replace(hyperparams=hyper)
            accepted = (weights, opt_state)
            if k == opts.iterations:
                break
            continue
        if n_excl == 0 and math.isfinite(value):
            accepted = (weights, opt_state)
        final = (weights, value, n_excl, k)
        if math.isfinite(value) and (best is None or (n_excl, value) < (best[2], best[1])):
            best = final  # fewest excluded lanes first, then the lowest objective
        if k == opts.iterations:
            break
        weights, opt_state = new, new_state
        if (k + 1) % opts.heldout_every == 0 and k + 1 < opts.iterations:
            evaluate_heldout(weights, k + 1)
    weights = final[0]
    heldout_final, _ = evaluate_heldout(weights, opts.iterations)
    if best is None:
        best = final
    if best[3] == final[3]:
        heldout_best = heldout_final
    elif best[3] == 0:
        heldout_best = heldout_initial
    else:
        heldout_best = float(heldout_eval(best[0], heldout)[0])
    train_values = [h["value"] for h in history["train"]]
    timings["step_first_s"] = step_times[0]  # compile included
    timings["step_mean_s"] = float(np.mean(step_times[1:])) if len(step_times) > 1 else None
    timings["total_s"] = time.perf_counter() - t_start
    result = {
        "objective_initial": train_values[0],
        "objective_final": _finite(final[1]),
        "heldout_initial": _finite(heldout_initial),
        "heldout_final": _finite(heldout_final),
        "objective_best": _finite(best[1]),
        "heldout_best": _finite(heldout_best),
        "best_iteration": best[3],
        "final_iteration": final[3],
        "excluded_final": final[2],
        "heldout_excluded_initial": history["heldout"][0]["excluded"],
        "heldout_excluded_final": history["heldout"][-1]["excluded"],
        "rejected_iterations": rejected,
        "weights_initial": natural(w0),
        "weights_final": natural(weights),
        "weights_best": natural(best[0]),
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
    write_json(out_dir / "tuning.json", result)
    log.info(
        "training objective %.6g -> %.6g (best %.6g at iteration %d), held-out %.6g -> %.6g;"
        " %.1f s in all; tuning.json in %s",
        result["objective_initial"],
        final[1],
        best[1],
        best[3],
        heldout_initial,
        heldout_final,
        timings["total_s"],
        out_dir,
    )
    log.info("weights: %s -> %s", natural(w0), natural(weights))
    if opts.plots:
        _write_figures(
            out_dir, problem, heldout, w0, weights, history, study, opts.heldout_seeds[0]
        )
    return result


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
    err = np.asarray(traj.ref) - np.asarray(traj.s)  # [2, T, N, 3]
    t = study.Ts * np.arange(err.shape[1])
    agents = [0] if study.n_agents == 1 else [0, 1]
    fig, axes = plt.subplots(3, 1, figsize=(7, 7), sharex=True)
    for c, name in enumerate(("x", "v", "theta")):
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
    unread={"seed": "it trains on seeds 0..train_seeds-1 and holds out seeds from 1000"},
)


@hydra.main(config_path="../conf", config_name="tune", version_base="1.3")
def main(cfg: DictConfig) -> float:
    result = run_job(run, cfg, log, KEYS)
    final = result["worst_case"]["heldout_final"] if "worst_case" in result else None
    return float(result.get("objective_final") or final or math.nan)
