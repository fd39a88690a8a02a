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
from jaxugv.studies.tune import _finite, natural, write_json
from jaxugv.studies.tune_config import HELDOUT_START, TuneOptions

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
    mask_tree = Weights(*mask)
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
        finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(g)) for g in jax.tree.leaves(grad)]))
        grad = jax.tree.map(
            lambda g, m: jnp.where(finite, g, 0.0) if m else jnp.zeros_like(g),
            grad,
            mask_tree,
        )
        updates, opt_state = optimizer.update(grad, opt_state, weights)
        new = optax.apply_updates(weights, updates)
        new = new._replace(
            inv_gamma=jnp.maximum(new.inv_gamma, 0.0),
            apf_intensity=jnp.maximum(new.apf_intensity, 0.0),
        )
        return new, opt_state, value, totals

    return attack_step, jax.jit(defend_step)


def with_weights_batch(params, weights: Weights):
    """:func:`jaxugv.analysis.gradients.with_weights` on every lane of a batch."""
    return jax.vmap(lambda p: with_weights(p, weights))(params)


def run(study, opts: TuneOptions, out_dir: Path) -> dict:
    """Alternate the attack and Adam on the weights; write ``tuning.json`` (see the module
    docstring)."""
    wcopts = opts.worst_case
    attack = wcopts.attack
    t_start = time.perf_counter()
    batch = study_batch(study)
    problem = batch.problem
    params = jax.tree.map(lambda a: jnp.asarray(a)[0], batch.params)  # the disturbance: attacked
    lanes = worstcase.all_lanes(
        take_lanes(batch.params, np.zeros(wcopts.restarts, int)), wcopts.restarts
    )
    w0 = weights_of(params)
    shape = wc.profile_shape(attack, problem)
    z_train = wc.random_starts(wcopts.seed, wcopts.restarts, shape)
    z_heldout = wc.random_starts(wcopts.seed + HELDOUT_START, wcopts.restarts, shape)
    optimizer = optax.inject_hyperparams(optax.adam)(learning_rate=opts.learning_rate)
    attack_step, defend_step = make_players(problem, attack, optimizer, opts.mask)
    log.info(
        "worst-case tuning of %s: %d outer iterations, each %d attack steps x %d restarts "
        "(%s damage, K = %d) then one Adam step; held-out attacks from seed %d",
        "/".join(opts.tune),
        opts.iterations,
        attack.iterations,
        wcopts.restarts,
        attack.damage,
        attack.intervals,
        wcopts.seed + HELDOUT_START,
    )

    def heldout(weights):
        res = attack_step(weights, lanes, z_heldout)
        return float(jnp.max(res.damage)), int(jnp.sum(res.diverged))

    heldout_initial, heldout_initial_div = heldout(w0)
    log.info("held-out worst-case damage, initial weights: %.6g", heldout_initial)
    weights, opt_state = w0, optimizer.init(w0)
    accepted = (w0, opt_state)
    history, rejected = [], []
    for k in range(opts.iterations + 1):
        t0 = time.perf_counter()
        inner = attack_step(weights, lanes, z_train)
        n_div = int(jnp.sum(inner.diverged))
        found = float(jnp.max(inner.damage))
        if n_div and k > 0:  # the attack broke these weights: back, halve the step
            weights, state = accepted
            hyper = dict(state.hyperparams, learning_rate=state.hyperparams["learning_rate"] / 2)
            opt_state = state._replace(hyperparams=hyper)
            accepted = (weights, opt_state)
            rejected.append(k)
            history.append({"iteration": k, "attack_damage": None, "diverged": n_div,
                            "rejected": True})  # fmt: skip
            log.info("iteration %3d: the attack made the loop diverge: step rejected", k)
            continue
        z_train = inner.z
        accepted = (weights, opt_state)
        new, new_state, value, _ = defend_step(weights, opt_state, params, z_train)
        lr = float(opt_state.hyperparams["learning_rate"])
        history.append(
            {
                "iteration": k,
                "attack_damage": _finite(found),
                "defended_damage": _finite(value),
                "diverged": n_div,
                "learning_rate": lr,
                "rejected": False,
                "seconds": time.perf_counter() - t0,
            }  # fmt: skip
        )
        log.info(
            "iteration %3d: attack finds damage %.6g (%d diverged restarts), %.2f s%s",
            k,
            found,
            n_div,
            time.perf_counter() - t0,
            " (compile included)" if k == 0 else "",
        )
        if k == opts.iterations:
            break
        weights, opt_state = new, new_state
    weights = accepted[0]
    heldout_final, heldout_final_div = heldout(weights)
    train = [h["attack_damage"] for h in history if h["attack_damage"] is not None]
    result = {
        "worst_case": {
            "heldout_initial": _finite(heldout_initial),
            "heldout_final": _finite(heldout_final),
            "heldout_diverged_initial": heldout_initial_div,
            "heldout_diverged_final": heldout_final_div,
            "train_initial": train[0] if train else None,
            "train_final": train[-1] if train else None,
            "damage": attack.damage,
            "attack": attack._asdict(),
            "restarts": wcopts.restarts,
            "train_seed": wcopts.seed,
            "heldout_seed": wcopts.seed + HELDOUT_START,
            "history": history,
            "rejected_iterations": rejected,
        },
        "weights_initial": natural(w0),
        "weights_final": natural(weights),
        "tuned": list(opts.tune),
        "learning_rate": opts.learning_rate,
        "iterations": opts.iterations,
        "scenario": study.scenario[0],
        "gamma": study.gamma[0],
        "n_agents": study.n_agents,
        "t_stop": study.t_stop,
        "timings": {"total_s": time.perf_counter() - t_start},
    }
    write_json(Path(out_dir) / "tuning.json", result)
    log.info(
        "held-out worst-case damage %.6g -> %.6g; weights %s -> %s; tuning.json in %s",
        heldout_initial,
        heldout_final,
        natural(w0),
        natural(weights),
        out_dir,
    )
    return result
