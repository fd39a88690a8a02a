"""Plant disturbance models of SPEC §4 and §12 (``disturbance.kind``).

Host side (numpy, data made once per study point): :func:`thesis_disturbance`, the thesis' constant
draw ``rng(seed); val1 = -1 + 2*rand; val2 = -1 + 2*rand; w = w_bar * val``
(``numpy.random.RandomState(seed).random_sample()`` yields MATLAB's default Mersenne-Twister
doubles), and :func:`constant_draw` for the time-constant kinds.

Inside the jitted closed loop (jax.numpy, every numeric argument may be traced):
:func:`initial_state` and :func:`sample`, which gives the disturbance ``w(t_k) [N, nw]`` held over
sample ``k`` (``t_k = k Ts``, zero-order hold).

Kinds (SPEC §12): ``constant`` one draw shared by all agents (the thesis); ``per_agent`` one
constant draw per agent; ``piecewise`` a new ``U(-w_bar, w_bar)`` draw every ``period`` seconds;
``gauss_markov`` an Ornstein-Uhlenbeck process of time constant ``tau`` and stationary standard
deviation ``sigma = w_bar / sqrt(3)`` (the uniform's), clipped to ``[-w_bar, w_bar]``;
``sequence`` explicit values ``[K, N, nw]`` (or ``[K, 1, nw]``, shared) over ``K`` equal
intervals of the run: the differentiable input of the worst-case search
(:mod:`jaxugv.analysis.worstcase`).

Reproducibility: every key is derived from the seed alone,
``key(agent) = fold_in(PRNGKey(seed), agent)`` (agent 0 for every agent when ``shared``), then
``fold_in(key(agent), j)`` with ``j`` the piecewise interval, or for gauss_markov ``j = 0`` for
the initial state and ``j = k + 1`` for the innovation of sample ``k`` (distinct fold-in data, so
the initial state and all innovations are independent). Nothing depends on a batch index, so a
vmapped batch gives exactly the per-seed results.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

KINDS = ("constant", "per_agent", "piecewise", "gauss_markov", "sequence")

#: Guard of the piecewise interval ``j = floor(k Ts / period + 1e-9)``: ``k Ts`` and the division
#: round, so a sample that lies exactly on a boundary (``k Ts = j period``, e.g. ``k = 50`` for
#: ``Ts = 0.01, period = 0.5``) may compute to ``j - 1e-16``; the guard puts it in interval ``j``.
_INTERVAL_EPS = 1e-9


def validate_kind(kind: str) -> str:
    """Return ``kind`` if it is one of :data:`KINDS`, else raise ``ValueError`` naming it."""
    if kind not in KINDS:
        raise ValueError(f"disturbance.kind = {kind!r}: expected one of {', '.join(KINDS)}")
    return kind


def thesis_disturbance(seed: int, w_bar=(0.2, 0.2)) -> np.ndarray:
    """Constant disturbance ``w ~ U(-w_bar, w_bar) [2]`` drawn as the thesis' MATLAB code does."""
    return np.asarray(w_bar, dtype=np.float64) * _thesis_draws([seed], len(w_bar))[0]


def _thesis_draws(seeds, nw: int) -> np.ndarray:
    """``val [S, nw]``: ``-1 + 2 rand`` ``nw`` times from ``RandomState(seed)`` for each seed.
    One generator, reseeded (``RandomState(s)`` seeds as ``.seed(s)`` does: 40x cheaper than a
    new generator per seed)."""
    rng = np.random.RandomState()
    out = np.empty((len(seeds), nw))
    for row, seed in zip(out, seeds):
        rng.seed(int(seed))
        row[:] = [-1.0 + 2.0 * rng.random_sample() for _ in range(nw)]
    return out


def constant_draw(kind: str, seed: int, n_agents: int, w_bar) -> np.ndarray:
    """Host draw ``w_const [N, nw]`` of the time-constant kinds (one seed of
    :func:`constant_draws`)."""
    w_bar = np.asarray(w_bar, dtype=np.float64)
    return constant_draws(kind, np.asarray([seed]), n_agents, w_bar[None])[0]


def constant_draws(kind: str, seeds: np.ndarray, n_agents: int, w_bar: np.ndarray) -> np.ndarray:
    """Host draws ``w_const [S, N, nw]`` of the time-constant kinds, for ``seeds [S]`` with the
    bounds ``w_bar [S, nw]``; each seed is drawn once however often it repeats.

    ``constant``: every row is :func:`thesis_disturbance` ``(seed, w_bar)`` (SPEC §4).
    ``per_agent``: row ``i = w_bar * U(-1, 1)`` from ``np.random.default_rng([seed, i])``, a
    SeedSequence of ``(seed, agent)`` alone, so a row does not depend on ``n_agents``.
    Other kinds: zeros (they draw inside the loop, see :func:`sample`).
    """
    validate_kind(kind)
    w_bar = np.asarray(w_bar, dtype=np.float64)
    S, nw = w_bar.shape
    if kind not in ("constant", "per_agent") or S == 0:
        return np.zeros((S, n_agents, nw))
    distinct, which = np.unique(np.asarray(seeds, dtype=np.int64), return_inverse=True)
    if kind == "constant":
        val = _thesis_draws(distinct, nw)[which]  # [S, nw]
        return np.broadcast_to((w_bar * val)[:, None, :], (S, n_agents, nw)).copy()
    val = np.stack(
        [
            [np.random.default_rng([int(seed), i]).uniform(-1.0, 1.0, nw) for i in range(n_agents)]
            for seed in distinct
        ]
    ).reshape(len(distinct), n_agents, nw)[which]
    return w_bar[:, None, :] * val


def _per_agent(seed, n_agents: int, shared: bool, draw):
    """``[N, nw]`` of ``draw(fold_in(PRNGKey(seed), agent))``: agent 0 broadcast when ``shared``."""
    base = jax.random.PRNGKey(seed)
    if shared:
        row = draw(jax.random.fold_in(base, 0))
        return jnp.broadcast_to(row[None, :], (n_agents, row.shape[0]))
    return jax.vmap(lambda a: draw(jax.random.fold_in(base, a)))(jnp.arange(n_agents))


def initial_state(kind: str, seed, w_bar, n_agents: int, *, shared: bool = True) -> jax.Array:
    """Model state at ``t = 0`` ``[N, nw]``.

    ``gauss_markov``: ``x_0 ~ N(0, sigma^2)``, ``sigma = w_bar / sqrt(3)``, the stationary law,
    from ``fold_in(key(agent), 0)``. Other kinds: zeros (they carry no state).
    """
    validate_kind(kind)
    w_bar = jnp.asarray(w_bar, dtype=jnp.float64)
    if kind != "gauss_markov":
        return jnp.zeros((n_agents, w_bar.shape[0]))
    sigma = w_bar / jnp.sqrt(3.0)
    draw = lambda key: sigma * jax.random.normal(jax.random.fold_in(key, 0), sigma.shape)
    return _per_agent(seed, n_agents, shared, draw)


def sample(
    kind: str,
    k,
    state,
    *,
    w_const,
    seed,
    w_bar,
    period,
    tau,
    sequence,
    ts,
    n_steps,
    shared: bool = True,
):
    """Disturbance held over sample ``k`` and the next model state: ``(w [N, nw], state')``.

    - ``constant`` / ``per_agent``: ``w = w_const`` (the host draw of :func:`constant_draw`).
    - ``piecewise``: ``w = w_bar * U(-1, 1)`` from ``fold_in(key(agent), j)``,
      ``j = floor(k Ts / period + 1e-9)`` (rounding guard, see ``_INTERVAL_EPS``).
    - ``gauss_markov``: exact discretisation of the Ornstein-Uhlenbeck process,
      ``x_{k+1} = a x_k + sigma sqrt(1 - a^2) xi_k``, ``a = exp(-Ts / tau)``,
      ``sigma = w_bar / sqrt(3)``, ``xi_k ~ N(0, I)`` from ``fold_in(key(agent), k + 1)``;
      ``w = clip(x_k, -w_bar, w_bar)`` (the state itself is not clipped), ``state' = x_{k+1}``.
    - ``sequence``: ``w = sequence[i]``, ``i = min(floor(k K / (n_steps + 1)), K - 1)`` for
      ``sequence [K, N, nw]`` (differentiable w.r.t. ``sequence``).

    ``state`` is passed through unchanged by every kind but ``gauss_markov``. ``w_bar = 0`` gives
    exactly zero ``w`` for piecewise and gauss_markov.
    """
    validate_kind(kind)
    w_const = jnp.asarray(w_const, dtype=jnp.float64)
    state = jnp.asarray(state, dtype=jnp.float64)
    n_agents, nw = w_const.shape
    if kind in ("constant", "per_agent"):
        return w_const, state
    if kind == "sequence":
        seq = jnp.asarray(sequence, dtype=jnp.float64)
        n_int = seq.shape[0]
        i = jnp.clip((jnp.asarray(k) * n_int) // (jnp.asarray(n_steps) + 1), 0, n_int - 1)
        return jnp.broadcast_to(seq[i], (n_agents, nw)), state
    w_bar = jnp.asarray(w_bar, dtype=jnp.float64)
    if kind == "piecewise":
        j = jnp.floor(k * ts / period + _INTERVAL_EPS).astype(jnp.int64)
        draw = lambda key: (
            w_bar * jax.random.uniform(jax.random.fold_in(key, j), (nw,), minval=-1.0, maxval=1.0)
        )
        return _per_agent(seed, n_agents, shared, draw), state
    # gauss_markov
    a = jnp.exp(-ts / tau)
    scale = w_bar / jnp.sqrt(3.0) * jnp.sqrt(1.0 - a * a)
    draw = lambda key: scale * jax.random.normal(jax.random.fold_in(key, k + 1), (nw,))
    innovation = _per_agent(seed, n_agents, shared, draw)
    w_box = jnp.broadcast_to(w_bar[None, :], state.shape)
    return jnp.clip(state, -w_box, w_box), a * state + innovation
