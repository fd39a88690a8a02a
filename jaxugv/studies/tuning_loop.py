"""The weight-tuning loop shared by :mod:`jaxugv.studies.tune` (the mean objective over training
seeds) and :mod:`jaxugv.studies.robust_tuning` (the worst case found by an attack), and the
pieces both write: the optimiser, the projection of the weights, natural units, ``tuning.json``.

**Backtracking** (:func:`descend`). Iteration ``k`` evaluates the weights ``w_k``; the evaluation
says whether ``w_k`` is *kept*, i.e. may serve as a restore point (no training lane excluded, a
finite value; no divergence under the attack). An evaluation that is not kept, once a kept one
exists, is *rejected*: the weights go back to the last kept ones, with their optimiser state and
the learning rate halved. Otherwise the evaluation is *accepted* and the optimiser's step from
``w_k`` gives ``w_(k+1)``. The extra last call (``k = iterations``) only evaluates: its step is
discarded. The loop owns only that rule; what an evaluation and a step are is the caller's.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple, Protocol

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxugv.analysis.gradients import Weights
from jaxugv.results import store


def make_optimizer(learning_rate: float) -> optax.GradientTransformation:
    """Adam with its learning rate a hyperparameter of the state (so backtracking can halve it)."""
    return optax.inject_hyperparams(optax.adam)(learning_rate=learning_rate)


def learning_rate(opt_state) -> float:
    """The current learning rate of a :func:`make_optimizer` state."""
    return float(opt_state.hyperparams["learning_rate"])


def halve_learning_rate(opt_state):
    """``opt_state`` (of :func:`make_optimizer`) with its learning rate halved."""
    hyper = dict(opt_state.hyperparams, learning_rate=opt_state.hyperparams["learning_rate"] / 2)
    return opt_state._replace(hyperparams=hyper)


def masked(grad: Weights, mask: tuple[bool, ...]) -> Weights:
    """``grad`` with the untuned fields (``mask`` false, in field order) zeroed."""
    return jax.tree.map(lambda g, m: g if m else jnp.zeros_like(g), grad, Weights(*mask))


def project(weights: Weights) -> Weights:
    """``1/gamma`` and the APF intensity projected onto ``>= 0`` (the log-weights are free)."""
    return weights._replace(
        inv_gamma=jnp.maximum(weights.inv_gamma, 0.0),
        apf_intensity=jnp.maximum(weights.apf_intensity, 0.0),
    )


class Trial(Protocol):
    """What an evaluation returns to :func:`descend`: at least whether its weights are kept."""

    kept: bool


class Descent(NamedTuple):
    """The outcome of :func:`descend`: the last accepted evaluation (its weights, iteration and
    trial) and the rejected iterations."""

    weights: Weights
    iteration: int
    trial: Any
    rejected: list[int]


def descend(
    evaluate: Callable[[int, Weights, Any], Trial],
    accept: Callable[[int, Weights, Any], tuple[Weights, Any]],
    reject: Callable[[int, Any], None],
    weights: Weights,
    opt_state,
    *,
    iterations: int,
    backtrack: bool = True,
) -> Descent:
    """Iterations ``k = 0..iterations`` of backtracking descent (the module docstring).

    Args:
        evaluate: ``evaluate(k, weights, opt_state) -> trial``, with ``trial.kept``.
        accept: ``accept(k, weights, trial) -> (weights', opt_state')``: called for an accepted
            trial; returns the optimiser's step from ``weights`` (ignored at the last iteration).
        reject: ``reject(k, trial)``: called for a rejected trial, before the weights go back.
        weights, opt_state: the start (``w_0``) and its optimiser state.
        iterations: the optimiser steps; ``iterations + 1`` evaluations at most.
        backtrack: ``False``: never reject (every trial is accepted).
    """
    restore = None  # (weights, optimiser state) of the last kept evaluation
    final, rejected = None, []
    for k in range(iterations + 1):
        trial = evaluate(k, weights, opt_state)
        if backtrack and not trial.kept and restore is not None:
            reject(k, trial)
            rejected.append(k)
            weights, opt_state = restore[0], halve_learning_rate(restore[1])
            restore = (weights, opt_state)
            continue
        if trial.kept:
            restore = (weights, opt_state)
        final = (weights, k, trial)
        step = accept(k, weights, trial)
        if k < iterations:
            weights, opt_state = step
    return Descent(*final, rejected)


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


def finite(x) -> float | None:
    """``float(x)``, or ``None`` where it is not finite (JSON has no nan / inf)."""
    x = float(x)
    return x if math.isfinite(x) else None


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
