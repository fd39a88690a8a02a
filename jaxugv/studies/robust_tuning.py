"""``python experiments/tune.py worst_case=true``: tune the weights against the worst disturbance.

A min-max problem over the weights ``theta`` (the ``tune`` list: log Q, log R, log P, 1/gamma,
the APF intensity) and the bounded piecewise-constant disturbance profile ``z`` of
:mod:`jaxugv.analysis.worstcase`::

    min_theta  max_z  D(theta, z),        D the attack's damage (``worstcase.damage``)

solved by alternating the two players: at every outer iteration the attack (inner max)
continues ``worstcase.iterations`` projected-Adam steps from the profiles of the previous
iteration (the first from ``worstcase.restarts`` random profiles), then one Adam step on
``theta`` (outer min) follows the gradient of ``max_r D(theta, z_r)`` over the restarts' best
profiles ``z_r`` held fixed: by Danskin's theorem that is the gradient of the inner maximum where
its maximiser is unique. ``1/gamma`` and the intensity are projected onto ``>= 0``.

**Held out.** The reported worst-case damage of a weight set is that of a fresh attack from
restarts of another seed (``worstcase.seed + 1000``), never seen by the training attack; it is
evaluated for the initial and the final weights. ``tuning.json`` records both (``worst_case.
heldout_initial`` / ``heldout_final``), the training values per iteration and the weights.

**Divergence.** A disturbance that makes the closed loop diverge is the worst case (damage
``inf``): a step whose weights let the training attack find one is rejected, the weights go back
to the last ones without, and the learning rate is halved (as ``backtrack`` does for seeds).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxugv.analysis import worstcase as wc
from jaxugv.analysis.gradients import Weights, weights_of, with_weights
from jaxugv.runtime.chunks import take_lanes
from jaxugv.studies import worstcase
from jaxugv.studies.build import study_batch
from jaxugv.studies.tune_config import HELDOUT_START, TuneOptions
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


def make_players(problem, attack: wc.Attack, optimizer, mask: tuple[bool, ...]):
    """``(attack_step, defend_step)``:

    - ``attack_step(weights, lanes, z) -> AscentResult``: the inner max from profiles ``z``
      ``[R, K, Na, nw]``, one (point, restart) pair per restart (``lanes``: the point repeated,
      :func:`jaxugv.studies.worstcase.all_lanes`) through the worst-case
      study's own compiled ascent (:mod:`jaxugv.studies.worstcase`; the weights are values);
    - ``defend_step(weights, opt_state, params, z) -> (weights', opt_state', value, per
      restart damages)``, jitted: one Adam step on ``max_r D(weights, z_r)`` (untuned fields'
      gradient zeroed; diverged or non-finite restarts left out of the max).
    """
    ascender = worstcase.ascender(problem, attack, 1)

    def attack_step(weights, lanes, z):  # lanes: the point once per restart (all_lanes)
        return ascender(with_weights_batch(lanes, weights), z)

    def worst(weights, params, z):
        p = with_weights(params, weights)
        one = lambda z: wc.damage(problem, p, wc.disturbance_of(p, z), attack, differentiable=True)
        _, totals, diverged = jax.vmap(one)(z)
        ok = ~diverged & jnp.isfinite(totals)
        return jnp.max(jnp.where(ok, totals, -jnp.inf)), jnp.where(ok, totals, jnp.inf)

    def defend_step(weights, opt_state, params, z):
        (value, totals), grad = jax.value_and_grad(worst, has_aux=True)(weights, params, z)
        ok = jnp.all(jnp.stack([jnp.all(jnp.isfinite(g)) for g in jax.tree.leaves(grad)]))
        grad = masked(jax.tree.map(lambda g: jnp.where(ok, g, 0.0), grad), mask)
        updates, opt_state = optimizer.update(grad, opt_state, weights)
        return project(optax.apply_updates(weights, updates)), opt_state, value, totals

    return attack_step, jax.jit(defend_step)


def with_weights_batch(params, weights: Weights):
    """:func:`jaxugv.analysis.gradients.with_weights` on every lane of a batch."""
    return jax.vmap(lambda p: with_weights(p, weights))(params)


@dataclass
class _Game:
    """The two players of one worst-case tuning (:func:`_game`) and what they play on."""

    attack_step: object
    defend_step: object
    params: object  # the point (one lane): the defence's gradient
    lanes: object  # the point once per restart: the attacks
    z_train: object  # [R, K, Na, nw] the training attack's profiles (continued every iteration)
    z_heldout: object  # [R, K, Na, nw] the held-out attack's starts (another seed)
    w0: Weights  # the config's weights
    history: list = field(default_factory=list)

    def heldout(self, weights) -> tuple[float, int]:
        """``(damage, diverged restarts)`` of a fresh held-out attack on ``weights``."""
        res = self.attack_step(weights, self.lanes, self.z_heldout)
        return float(jnp.max(res.damage)), int(jnp.sum(res.diverged))

    def evaluate(self, k, weights, opt_state) -> _Attacked:
        """The training attack on ``weights``, from the last accepted iteration's profiles."""
        t0 = time.perf_counter()
        inner = self.attack_step(weights, self.lanes, self.z_train)
        n_div = int(jnp.sum(inner.diverged))
        # the initial weights are kept whatever the attack finds: nothing to go back to
        return _Attacked(n_div == 0 or k == 0, inner, n_div, opt_state, t0)

    def accept(self, k, weights, trial: _Attacked):
        """The defence: one Adam step against the attack's profiles, held fixed (Danskin)."""
        self.z_train = trial.inner.z
        new, new_state, value, _ = self.defend_step(
            weights, trial.opt_state, self.params, self.z_train
        )
        found = float(jnp.max(trial.inner.damage))
        seconds = time.perf_counter() - trial.t0
        self.history.append(
            {
                "iteration": k,
                "attack_damage": finite(found),
                "defended_damage": finite(value),
                "diverged": trial.diverged,
                "learning_rate": learning_rate(trial.opt_state),
                "rejected": False,
                "seconds": seconds,
            }  # fmt: skip
        )
        log.info(
            "iteration %3d: attack finds damage %.6g (%d diverged restarts), %.2f s%s",
            k,
            found,
            trial.diverged,
            seconds,
            " (compile included)" if k == 0 else "",
        )
        return new, new_state

    def reject(self, k, trial: _Attacked) -> None:
        """The attack broke these weights: recorded; :func:`descend` goes back."""
        self.history.append({"iteration": k, "attack_damage": None, "diverged": trial.diverged,
                             "rejected": True})  # fmt: skip
        log.info("iteration %3d: the attack made the loop diverge: step rejected", k)


@dataclass(frozen=True)
class _Attacked:
    """One evaluation of :class:`_Game`: the training attack's result on the weights."""

    kept: bool
    inner: wc.AscentResult
    diverged: int
    opt_state: object
    t0: float


def _game(study, opts: TuneOptions, optimizer) -> _Game:
    """The players and the profiles of the study's single point (its disturbance: attacked)."""
    wcopts = opts.worst_case
    batch = study_batch(study)
    params = jax.tree.map(lambda a: jnp.asarray(a)[0], batch.params)
    lanes = worstcase.all_lanes(
        take_lanes(batch.params, np.zeros(wcopts.restarts, int)), wcopts.restarts
    )
    shape = wc.profile_shape(wcopts.attack, batch.problem)
    attack_step, defend_step = make_players(batch.problem, wcopts.attack, optimizer, opts.mask)
    return _Game(
        attack_step,
        defend_step,
        params,
        lanes,
        z_train=wc.random_starts(wcopts.seed, wcopts.restarts, shape),
        z_heldout=wc.random_starts(wcopts.seed + HELDOUT_START, wcopts.restarts, shape),
        w0=weights_of(params),
    )


def run(study, opts: TuneOptions, out_dir: Path) -> dict:
    """Alternate the attack and Adam on the weights; write ``tuning.json`` (see the module
    docstring)."""
    t_start = time.perf_counter()
    optimizer = make_optimizer(opts.learning_rate)
    game = _game(study, opts, optimizer)
    attack = opts.worst_case.attack
    log.info(
        "worst-case tuning of %s: %d outer iterations, each %d attack steps x %d restarts "
        "(%s damage, K = %d) then one Adam step; held-out attacks from seed %d",
        "/".join(opts.tune),
        opts.iterations,
        attack.iterations,
        opts.worst_case.restarts,
        attack.damage,
        attack.intervals,
        opts.worst_case.seed + HELDOUT_START,
    )
    initial = game.heldout(game.w0)
    log.info("held-out worst-case damage, initial weights: %.6g", initial[0])
    w0 = game.w0
    descent = descend(
        game.evaluate, game.accept, game.reject, w0, optimizer.init(w0), iterations=opts.iterations
    )
    final = game.heldout(descent.weights)
    result = _result(study, opts, game, descent, initial, final)
    result["timings"] = {"total_s": time.perf_counter() - t_start}
    write_json(Path(out_dir) / "tuning.json", result)
    log.info(
        "held-out worst-case damage %.6g -> %.6g; weights %s -> %s; tuning.json in %s",
        initial[0],
        final[0],
        natural(w0),
        natural(descent.weights),
        out_dir,
    )
    return result


def _result(study, opts: TuneOptions, game: _Game, descent, initial, final) -> dict:
    """``tuning.json`` of a worst-case tuning (``initial`` / ``final``: the held-out
    ``(damage, diverged restarts)`` of the initial and the final weights)."""
    wcopts = opts.worst_case
    train = [h["attack_damage"] for h in game.history if h["attack_damage"] is not None]
    return {
        "worst_case": {
            "heldout_initial": finite(initial[0]),
            "heldout_final": finite(final[0]),
            "heldout_diverged_initial": initial[1],
            "heldout_diverged_final": final[1],
            "train_initial": train[0] if train else None,
            "train_final": train[-1] if train else None,
            "damage": wcopts.attack.damage,
            "attack": wcopts.attack._asdict(),
            "restarts": wcopts.restarts,
            "train_seed": wcopts.seed,
            "heldout_seed": wcopts.seed + HELDOUT_START,
            "history": game.history,
            "rejected_iterations": descent.rejected,
        },
        "weights_initial": natural(game.w0),
        "weights_final": natural(descent.weights),
        "tuned": list(opts.tune),
        "learning_rate": opts.learning_rate,
        "iterations": opts.iterations,
        "scenario": study.scenario[0],
        "gamma": study.gamma[0],
        "n_agents": study.n_agents,
        "t_stop": study.t_stop,
    }
