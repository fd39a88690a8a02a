"""Worst-case disturbance search (SPEC §13): how bad can a bounded disturbance make a controller?

**The disturbance.** A piecewise-constant plant disturbance over ``K`` equal intervals of the
run, ``w(t) = w_bar * z_j`` for ``t`` in interval ``j``, with ``z [K, Na, nw]`` in the box
``[-1, 1]`` (``Na = 1``: shared by every agent; ``Na = N``: one profile per agent). It enters
the closed loop as the ``sequence`` kind of :mod:`jaxugv.sim.disturbance` (sample ``k`` uses
interval ``floor(k K / T)``, ``T = n_steps + 1``), so the whole loop is differentiable in ``z``.

**The bound: projection, not a reparametrisation.** Each ascent step is an Adam step on ``z``
followed by ``z <- clip(z, -1, 1)``, so ``|w_i| <= w_bar_i`` holds exactly at every iterate. A
smooth map such as ``w = w_bar tanh(y)`` would keep the bound too, but the worst disturbances
of a tracking loop are bang-bang (they sit on the box's faces), where ``tanh``'s derivative
vanishes and the ascent stalls short of the bound; the projection reaches the faces in a
finite number of steps and keeps a non-zero gradient along the free components.

**The damage** (per agent ``[N]``, then one number per study point; :data:`DAMAGES`):

- ``tracking`` (default): ``Ts sum_k (r_k - s_k)' W (r_k - s_k)`` over the ``T`` logged samples,
  the rectangle rule of ``int (s - r)' W (s - r) dt`` (``W`` the evaluation weight, by default
  the model's ``Q``: the thesis' Q); the point's damage is the sum over agents;
- ``final_error``: ``sqrt((r_T - s_T)' W (r_T - s_T))`` at ``t_stop``; summed over agents;
- ``min_distance``: ``-min_{k, j != i} |p_i(t_k) - p_j(t_k)|`` per agent; the point's damage is
  the maximum over agents, i.e. minus the closest approach of any pair (needs ``N > 1``).

**The ascent** (:func:`ascend`): ``iterations`` steps of Adam (``learning_rate`` in units of
the bound, cosine-decayed to a tenth) on ``-damage`` with the projection, from ``R`` starting
profiles batched by ``vmap``; each restart keeps the best iterate it evaluated (the best so
far, carried through the scan, the start included: ``>=`` its start and its last iterate,
whatever a step of Adam did). The gradient is that of :mod:`jaxugv.analysis.gradients` (implicit
costate, checkpointed scan): the shooting iterations are never differentiated. A restart whose
iterate makes the closed loop diverge has found the worst case: its damage is ``inf`` and it
stops there (its later steps are masked); a non-finite gradient at a finite damage also stops
it (never a NaN step). Nothing depends on the lane's position in a batch, so a study point in
a grid equals its solo attack.

**Comparisons** (:func:`evaluate`): any disturbance given at sample resolution ``[T, N, nw]``
(Monte-Carlo constant draws, the study seed's draw, the game's predicted ``w*`` replayed, the
found profiles expanded by :func:`expand`) is scored by the same damage with the plain,
non-differentiable closed loop (the same values to rounding). ``experiments/worstcase.py``
reports the worst of all of them and of the attack as the worst known.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from jaxugv._types import Array
from jaxugv.analysis.gradients import fold_closed_loop, tracking_rate
from jaxugv.formation.geometry import distances_to_others
from jaxugv.sim.problem import Problem, ScenarioParams

DAMAGES = ("tracking", "final_error", "min_distance")


class Attack(NamedTuple):
    """Static options of the ascent (hashable; changing them recompiles)."""

    intervals: int = 10  # K: piecewise-constant intervals over the run
    shared: bool = True  # one profile for every agent (False: one per agent)
    iterations: int = 30  # projected Adam steps per restart
    learning_rate: float = 0.1  # Adam step, in units of the bound w_bar (cosine-decayed)
    damage: str = "tracking"  # DAMAGES
    state_weight: tuple | None = None  # W of the tracking / final-error damage; None: model Q


def validate_attack(attack: Attack, n_agents: int) -> None:
    """Check the options (ValueError naming the bad value)."""
    if attack.damage not in DAMAGES:
        raise ValueError(f"damage = {attack.damage!r}: expected one of {', '.join(DAMAGES)}")
    if attack.damage == "min_distance" and n_agents < 2:
        raise ValueError(f"damage = 'min_distance' needs n_agents >= 2, got {n_agents}")
    for key in ("intervals", "iterations"):
        value = getattr(attack, key)
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{key} = {value!r}: expected an integer >= 1")
    if not attack.learning_rate > 0:
        raise ValueError(f"learning_rate = {attack.learning_rate!r}: expected > 0")


def profile_shape(attack: Attack, problem: Problem) -> tuple[int, int, int]:
    """``(K, Na, nw)`` of the normalised profile ``z``."""
    n = 1 if attack.shared else problem.n_agents
    return attack.intervals, n, problem.model.nw


def sequence_problem(problem: Problem) -> Problem:
    """``problem`` with the plant disturbance read from ``params.w_sequence``."""
    return problem.replace(disturbance={"kind": "sequence"})


def expand(z: Array, n_samples: int, axis: int = 0) -> Array:
    """A profile over ``K`` intervals (along ``axis``) at sample resolution, ``K -> T``: sample
    ``k`` takes interval ``floor(k K / T)`` (the ``sequence`` kind's own indexing)."""
    n_int = jnp.shape(z)[axis]
    return jnp.take(jnp.asarray(z), (jnp.arange(n_samples) * n_int) // n_samples, axis=axis)


def disturbance_of(params: ScenarioParams, z: Array) -> Array:
    """``w = w_bar * z`` for a normalised profile ``z [..., nw]`` (the scenario's bound)."""
    nw = z.shape[-1]
    w_bar = jnp.broadcast_to(jnp.asarray(params.w_bar, jnp.float64), (nw,))
    return z * w_bar.reshape((1,) * (z.ndim - 1) + (nw,))


def damage(
    problem: Problem,
    params: ScenarioParams,
    sequence: Array,
    attack: Attack = Attack(),
    *,
    differentiable: bool = False,
    record: bool = False,
):
    """``(per-agent damage [N], point damage [], diverged [])`` of one scenario whose plant
    disturbance is ``sequence [K, Na, nw]`` (absolute values; see the module docstring); with
    ``record`` also the game's ``w* [T, N, nw]`` of every sample."""
    validate_attack(attack, problem.n_agents)
    model = problem.model
    W = model.Q if attack.state_weight is None else attack.state_weight
    n = problem.n_agents
    zero = jnp.zeros(n, params.s0.dtype)
    if attack.damage == "tracking":
        carry0 = zero
        update = lambda acc, log: acc + params.ts * tracking_rate(log, W)
        finish = lambda acc: acc
    elif attack.damage == "final_error":
        carry0 = zero
        update = lambda acc, log: tracking_rate(log, W)  # the last sample's stays
        finish = lambda acc: jnp.sqrt(acc + 1e-30)
    else:
        carry0 = jnp.full(n, jnp.inf, params.s0.dtype)
        closest = lambda log: jnp.min(distances_to_others(model.position(log.s)), axis=-1)
        update = lambda acc, log: jnp.minimum(acc, closest(log))
        finish = lambda acc: -acc
    p = params._replace(w_sequence=jnp.asarray(sequence, jnp.float64))
    out = fold_closed_loop(
        sequence_problem(problem),
        p,
        update,
        carry0,
        differentiable=differentiable,
        record=(lambda log: log.w_star) if record else None,
    )
    per_agent = finish(out[0])
    total = jnp.max(per_agent) if attack.damage == "min_distance" else jnp.sum(per_agent)
    return (per_agent, total, *out[1:])


class AscentResult(NamedTuple):
    """What :func:`ascend` found, per restart ``R``."""

    z: Array  # [R, K, Na, nw] best iterate evaluated, the start included (w = w_bar * z)
    damage: Array  # [R] its point damage, max of history (inf: it made the loop diverge)
    diverged: Array  # [R] bool: the restart found a diverging disturbance
    iterations: Array  # [R] gradient evaluations until it stopped
    history: Array  # [R, iterations] point damage of every iterate (inf: diverged; nan after)
    path: Array  # [R, iterations, K, Na, nw] every iterate (held where the restart stopped)


def ascend(problem: Problem, params: ScenarioParams, z0: Array, attack: Attack) -> AscentResult:
    """Projected gradient ascent of the point damage from the profiles ``z0 [R, K, Na, nw]``
    (in ``[-1, 1]``) for one scenario (see the module docstring)."""
    import optax  # here, not at the top: 0.1 s of the start-up of every run that never attacks

    schedule = optax.cosine_decay_schedule(attack.learning_rate, attack.iterations, alpha=0.1)
    optimizer = optax.adam(schedule)

    def objective(z):
        _, total, diverged = damage(
            problem, params, disturbance_of(params, z), attack, differentiable=True
        )
        return total, diverged

    value_and_grad = jax.value_and_grad(objective, has_aux=True)

    def restart(z_start):
        def iteration(carry, _):
            z, opt_state, best, best_z, alive, count = carry
            (value, diverged), grad = value_and_grad(z)
            finite = jnp.isfinite(value) & jnp.all(jnp.isfinite(grad))
            value = jnp.where(diverged, jnp.inf, value)
            better = alive & (value > best)
            best = jnp.where(better, value, best)
            best_z = jnp.where(better, z, best_z)
            updates, new_state = optimizer.update(-jnp.where(finite, grad, 0.0), opt_state)
            moves = alive & finite & ~diverged
            keep = lambda new, old: jnp.where(moves, new, old)
            opt_state = jax.tree.map(keep, new_state, opt_state)
            count = count + alive
            z_next = jnp.where(moves, jnp.clip(z + updates, -1.0, 1.0), z)  # the projection
            carry = (z_next, opt_state, best, best_z, moves, count)
            return carry, (jnp.where(alive, value, jnp.nan), z)

        z_start = jnp.clip(z_start, -1.0, 1.0)
        carry = (z_start, optimizer.init(z_start), -jnp.inf, z_start, jnp.array(True), 0)
        (_, _, best, best_z, _, count), (history, path) = lax.scan(
            iteration, carry, None, length=attack.iterations
        )
        return AscentResult(best_z, best, jnp.isinf(best) & (best > 0), count, history, path)

    return jax.vmap(restart)(z0)


def evaluate(
    problem: Problem, params: ScenarioParams, sequence: Array, attack: Attack = Attack()
) -> tuple[Array, Array, Array, Array]:
    """Score one disturbance ``sequence [K, Na, nw]`` (e.g. ``K = T``, sample resolution) with
    the plain closed loop: ``(per-agent damage [N], point damage [], diverged [], w* [T, N,
    nw])``, damages ``inf`` for a diverged run; ``w*`` is the game's predicted worst case at
    every sample (zeros for plain NMPC)."""
    per_agent, total, diverged, w_star = damage(problem, params, sequence, attack, record=True)
    inf = lambda a: jnp.where(diverged, jnp.inf, a)
    return inf(per_agent), inf(total), diverged, w_star


def random_starts(seed: int, restarts: int, shape: tuple[int, ...]) -> Array:
    """Starting profiles ``[R, K, Na, nw]``: restart ``r`` uniform in ``[-1, 1]`` from
    ``fold_in(PRNGKey(seed), r)``, the same for every study point."""
    draw = lambda r: jax.random.uniform(
        jax.random.fold_in(jax.random.PRNGKey(seed), r), shape, jnp.float64, -1.0, 1.0
    )
    return jax.vmap(draw)(jnp.arange(restarts))


def non_dominated(costs) -> Array:
    """The Pareto front of ``costs [n, k]`` (every column a cost, lower is better): row ``i``
    is on it unless some row ``j`` is ``<=`` it in every column and ``<`` in one. A row with a
    NaN is never on it (and dominates nothing)."""
    c = jnp.asarray(costs, jnp.float64)
    valid = ~jnp.any(jnp.isnan(c), axis=1)
    le = jnp.all(c[:, None, :] <= c[None, :, :], axis=-1)  # [j, i]: j <= i everywhere
    lt = jnp.any(c[:, None, :] < c[None, :, :], axis=-1)
    dominated = jnp.any(le & lt & valid[:, None], axis=0)
    return valid & ~dominated
