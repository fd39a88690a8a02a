"""Falsification of a requirement (issue 24): search a bounded disturbance that makes its
robustness value negative, with the project's gradient falsifier or a gradient-free peer, all
on the same black box and the same budget.

**The black box** (:class:`BlackBox`). One controller (a lane of a study), one
:class:`~jaxugv.analysis.requirements.Requirement`, and the disturbance of
:mod:`jaxugv.analysis.worstcase`: piecewise constant over ``K`` equal intervals of the run,
``w = w_bar * z`` with ``z`` in the box ``[-1, 1]^D`` (``D = K Na nw``; ``Na = 1``: one profile
shared by every agent). ``rho(z)`` is the exact robustness of the closed loop under ``w``; a run
the disturbance makes diverge has ``rho = -inf`` (the controller failed: every requirement is
violated). Every method sees ``rho`` of a batch ``Z [b, D]`` through one compiled, ``vmap``-ped
call (padded to a power of two rows, at most ``eval_batch``, so a study compiles few shapes);
the gradient falsifier also sees ``d rho_tau / dz`` (below).

**The budget** is counted in simulations: a forward evaluation costs 1, a gradient (with the
exact ``rho`` of the same run) ``gradient_cost``, the measured wall-time ratio of a batched
gradient call to a forward call of the same size (:func:`measure_gradient_cost`). A trial stops
at the first ``rho < 0`` (falsified) or when the next request is beyond its budget; a batch a
method asks for is counted in its order, as if evaluated one by one, and cut at the budget.

**The methods** (:data:`METHODS`), each a generator that yields its requests and receives their
values, so the trials of a study run in lock-step and their requests go into one call:

- ``gradient``: projected gradient descent on the smooth robustness ``rho_tau``
  (:mod:`jaxugv.analysis.requirements`; ``tau = 0``: the sub-gradient of the exact ``min`` /
  ``max``, which picks the extreme sample and agent): ``R`` restarts from uniform random
  profiles, batched, each an Adam step (``learning_rate`` in units of the bound, cosine-decayed
  to a tenth over the budget) followed by ``z <- clip(z, -1, 1)``; the exact ``rho`` of every
  iterate decides. A restart whose best ``rho`` has not dropped for ``patience`` steps is stuck
  (the sub-gradient follows one sample and pair, and a bang-bang corner is a fixed point of the
  projection): it starts again from a fresh uniform profile with a fresh Adam state and
  schedule (``patience = 0``: never). The gradient is the implicit-costate one of
  :mod:`jaxugv.analysis.gradients`.
- ``random``: uniform random search in the box, ``random_batch`` profiles a round.
- ``cma``: CMA-ES (the ``cma`` package, bounds ``[-1, 1]`` by its ``BoundTransform``, its own
  default population, a fresh start from a uniform point when it stops by itself); a population
  is evaluated in one call.
- ``annealing``: PSY-TaLiRo's ``DualAnnealing`` optimiser, which is ``scipy.optimize.
  dual_annealing(f, bounds, rng=seed, maxfun=budget, no_local_search=True)``: that call, run
  here directly (psy-taliro 3.2 pins ``antlr4-python3-runtime 4.7``, which breaks hydra's
  omegaconf, so it cannot be installed beside jaxugv). It evaluates one point at a time; it runs
  in a thread that hands each point to the lock-step driver, so the trials' points still share
  one call.

Trial ``t`` of every method draws from ``numpy.random.default_rng([seed, t])`` (common random
numbers across methods); nothing depends on wall time or on the other trials, so a study
reproduces from its seed.
"""

from __future__ import annotations

import dataclasses
import queue
import threading
import time
from collections.abc import Callable, Iterator
from functools import lru_cache
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import PartitionSpec as P

from jaxugv.analysis.gradients import fold_closed_loop
from jaxugv.analysis.requirements import Requirement, running
from jaxugv.analysis.worstcase import disturbance_of, sequence_problem
from jaxugv.runtime import exported
from jaxugv.runtime.chunks import map_chunks
from jaxugv.runtime.sharding import LANES, over_devices, program_mesh
from jaxugv.sim.problem import Problem, ScenarioParams

METHODS = ("gradient", "random", "cma", "annealing")
#: The methods that need a package of the optional ``falsify`` extra.
NEEDS = {"cma": "cma", "annealing": "scipy"}


class Search(NamedTuple):
    """Options of the search (hashable): the parameterisation and each method's settings."""

    intervals: int = 10  # K: piecewise-constant intervals over the run
    shared: bool = False  # one profile for every agent (False: one per agent, the hard case)
    tau: float = 0.0  # gradient: smoothing of the min / max (0: exact, a sub-gradient)
    restarts: int = 1  # gradient: profiles descended together
    learning_rate: float = 1.0  # gradient: Adam step in units of the bound (1: the first step
    # reaches the box's faces along every coordinate the gradient moves: bang-bang worst cases)
    patience: int = 15  # gradient: steps without a new best before a restart starts afresh
    random_batch: int = 50  # random: profiles drawn a round
    cma_sigma: float = 0.5  # cma: initial step size, in units of the bound
    eval_batch: int = 64  # rows per compiled call at most


def profile_dim(search: Search, problem: Problem) -> tuple[int, int, int]:
    """``(K, Na, nw)`` of a profile ``z``."""
    return search.intervals, 1 if search.shared else problem.n_agents, problem.model.nw


# --------------------------------------------------------------------- the black box
def robustness_under(
    problem: Problem,
    params: ScenarioParams,
    req: Requirement,
    ts: float,
    sequence,
    tau: float = 0.0,
    *,
    threshold=None,
    differentiable: bool = False,
):
    """``(rho, rho_tau)`` of one closed loop whose plant disturbance is ``sequence [K, Na, nw]``:
    the exact and the smooth robustness from one pass (``-inf`` both where it diverged);
    ``threshold`` (traced) replaces ``req.threshold``."""
    n, model = problem.n_agents, problem.model
    exact = running(req, model, n, ts, threshold=threshold)
    smooth = running(req, model, n, ts, tau, threshold=threshold) if tau > 0 else exact
    update = lambda acc, log: (exact[1](acc[0], log), smooth[1](acc[1], log))
    p = params._replace(w_sequence=jnp.asarray(sequence, jnp.float64))
    (acc, diverged) = fold_closed_loop(
        sequence_problem(problem), p, update, (exact[0], smooth[0]), differentiable=differentiable
    )
    failed = lambda rho: jnp.where(diverged, -jnp.inf, rho)
    return failed(exact[2](acc[0])), failed(smooth[2](acc[1]))


@lru_cache(maxsize=32)
def _programs(problem: Problem, req: Requirement, ts: float, search: Search, n_devices: int):
    """The compiled ``(params, threshold, Z [b, D]) -> rho [b]`` and ``-> (rho [b], grad [b,
    D])`` of a requirement's name and settle time (its threshold is an argument: every
    threshold shares them)."""
    shape = profile_dim(search, problem)

    def rho_of(p, threshold, z, differentiable):
        w = disturbance_of(p, z.reshape(shape))
        return robustness_under(problem, p, req, ts, w, search.tau, threshold=threshold,
                                differentiable=differentiable)  # fmt: skip

    def evaluate(p, threshold, z):
        return rho_of(p, threshold, z, False)[0]

    def gradient(p, threshold, z):
        def smooth(z):  # the smooth value to differentiate, the exact one along
            exact, soft = rho_of(p, threshold, z, True)
            return soft, exact

        (_, exact), grad = jax.value_and_grad(smooth, has_aux=True)(z)
        return exact, grad

    specs, mesh = (P(), P(), P(LANES)), program_mesh(n_devices, problem.agent_shards)
    static = {"problem": problem, "requirement": req, "ts": ts, "search": search,
              "n_devices": n_devices}  # fmt: skip

    def batched(fn):  # exported when the process has a compilation cache: a warm run skips tracing
        compiled = over_devices(jax.vmap(fn, in_axes=(None, None, 0)), n_devices, specs)
        key = {**static, "function": f"{__name__}._programs.{fn.__name__}"}
        return exported.program(compiled, key, mesh)

    return batched(evaluate), batched(gradient)


class BlackBox:
    """``rho`` (and its gradient) of one controller and requirement under a batch of profiles
    ``Z [b, D]`` in ``[-1, 1]`` (module docstring); host numpy in and out."""

    def __init__(self, problem, params, req, ts, search: Search = Search(), n_devices: int = 1):
        self.dim = int(np.prod(profile_dim(search, problem)))
        self.params, self.search, self.n_devices = params, search, n_devices
        self.threshold = np.float64(req.threshold)
        shape = dataclasses.replace(req, threshold=1.0)  # the programs' key: name, settle time
        self._evaluate, self._gradient = _programs(problem, shape, float(ts), search, n_devices)

    def rows_per_call(self, rows: int) -> int:
        """Rows of a call: the next power of two, a multiple of the devices, at most
        ``eval_batch`` (rounded up to the devices)."""
        d, cap = self.n_devices, self.search.eval_batch
        size = 1 << max(rows - 1, 0).bit_length()
        return -(-min(size, cap) // d) * d

    def _call(self, fn, Z: np.ndarray):
        Z = np.asarray(Z, np.float64).reshape(-1, self.dim)
        rows = self.rows_per_call(len(Z))
        call = lambda z: fn(self.params, self.threshold, z)
        outs = map_chunks(call, lambda i: Z[i], len(Z), rows)
        return jax.tree.map(lambda *a: np.concatenate(a), *outs)

    def evaluate(self, Z: np.ndarray) -> np.ndarray:
        """Exact ``rho [b]``."""
        return self._call(self._evaluate, Z)

    def gradient(self, Z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Exact ``rho [b]`` and ``d rho_tau / dz [b, D]``."""
        return self._call(self._gradient, Z)


def measure_gradient_cost(box: BlackBox, rows: int | None = None, repeats: int = 3) -> float:
    """The wall time of a batched gradient call over that of a forward call of the same
    ``rows`` (default ``eval_batch``), each compiled and warmed first, best of ``repeats``."""
    rows = rows or box.search.eval_batch
    Z = np.random.default_rng(0).uniform(-1.0, 1.0, (rows, box.dim))

    def best(fn):
        fn(Z)
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn(Z)
            times.append(time.perf_counter() - t0)
        return min(times)

    return best(box.gradient) / best(box.evaluate)


# --------------------------------------------------------------------- the methods
class Request(NamedTuple):
    """What a method asks for: ``rho`` of the rows of ``z [b, D]`` (``kind = "evaluate"``,
    answered with ``rho [b]``) or with their gradients (``"gradient"``: ``(rho, grad)``)."""

    kind: str
    z: np.ndarray


Method = Callable[[np.random.Generator, int, Search, int], Iterator[Request]]


def random_search(rng, dim: int, search: Search, budget: int):
    """Uniform random profiles, ``random_batch`` a round."""
    while True:
        yield Request("evaluate", rng.uniform(-1.0, 1.0, (search.random_batch, dim)))


def projected_gradient(rng, dim: int, search: Search, budget: int, gradient_cost: float = 1.0):
    """Projected Adam descent of ``rho_tau`` from ``restarts`` uniform profiles, each restart
    with its own Adam state, started afresh after ``patience`` steps without a new best (module
    docstring); the learning rate decays over the steps the budget affords."""
    import optax

    steps = max(int(budget // (search.restarts * gradient_cost)), 1)
    optimizer = optax.adam(optax.cosine_decay_schedule(search.learning_rate, steps, alpha=0.1))
    z = rng.uniform(-1.0, 1.0, (search.restarts, dim))
    states = [optimizer.init(row) for row in z]
    best = np.full(search.restarts, np.inf)
    stale = np.zeros(search.restarts, dtype=int)  # steps since each restart's last new best
    while True:
        rho, grad = yield Request("gradient", z)
        better = np.asarray(rho) < best
        best, stale = np.where(better, rho, best), np.where(better, 0, stale + 1)
        grad = np.where(np.isfinite(grad), grad, 0.0)
        z = z.copy()  # the driver may keep the rows it was sent (the best profile)
        for r in range(search.restarts):
            if search.patience and stale[r] >= search.patience:  # stuck: start afresh
                z[r] = rng.uniform(-1.0, 1.0, dim)
                states[r], best[r], stale[r] = optimizer.init(z[r]), np.inf, 0
                continue
            update, states[r] = optimizer.update(grad[r], states[r])
            z[r] = np.clip(z[r] + np.asarray(update), -1.0, 1.0)  # the projection onto the box


def cma_es(rng, dim: int, search: Search, budget: int):
    """CMA-ES in the box, its random numbers drawn from ``rng`` (never numpy's global state);
    a new start from a uniform point when it stops by itself."""
    import cma

    while True:
        es = cma.CMAEvolutionStrategy(
            rng.uniform(-1.0, 1.0, dim),
            search.cma_sigma,
            {
                "bounds": [-1.0, 1.0],
                "seed": np.nan,  # "do nothing" to numpy's global generator
                "randn": lambda lam, n: rng.standard_normal((lam, n)),
                "verbose": -9,
            },
        )
        while not es.stop():
            x = np.asarray(es.ask())
            rho = yield Request("evaluate", x)
            es.tell(list(x), [float(r) for r in rho])


class _Stopped(Exception):
    """Raised inside the annealing thread's objective when the driver has stopped its trial."""


def dual_annealing(rng, dim: int, search: Search, budget: int):
    """PSY-TaLiRo's ``DualAnnealing`` call (module docstring), one point a request, restarted
    with the next seed of ``rng`` if it ends within the budget."""
    from scipy import optimize

    asks, answers = queue.Queue(maxsize=1), queue.Queue(maxsize=1)
    done = object()

    def objective(x):
        asks.put(np.asarray(x, np.float64))
        rho = answers.get()
        if rho is done:
            raise _Stopped
        return float(rho) if np.isfinite(rho) else -1e300  # scipy needs a finite value

    def anneal():
        try:
            while True:
                optimize.dual_annealing(
                    objective,
                    [(-1.0, 1.0)] * dim,
                    rng=np.random.default_rng(rng.integers(2**63)),
                    maxfun=budget,
                    no_local_search=True,
                )
        except _Stopped:
            pass
        except BaseException as err:  # shown in the driver's thread, not lost in this one
            asks.put(err)

    thread = threading.Thread(target=anneal, daemon=True, name="dual-annealing")
    thread.start()
    try:
        while True:
            x = asks.get()
            if isinstance(x, BaseException):
                raise x
            rho = yield Request("evaluate", x[None])
            answers.put(rho[0])
    finally:
        if thread.is_alive():
            answers.put(done)
            thread.join()


def method(name: str, gradient_cost: float = 1.0) -> Method:
    """The generator function of method ``name`` (:data:`METHODS`)."""
    if name == "gradient":
        return lambda rng, dim, search, budget: projected_gradient(
            rng, dim, search, budget, gradient_cost
        )
    table = {"random": random_search, "cma": cma_es, "annealing": dual_annealing}
    if name not in table:
        raise ValueError(f"method {name!r}: expected one of {', '.join(METHODS)}")
    return table[name]


# --------------------------------------------------------------------- the trials
class Trials(NamedTuple):
    """What the trials of one method found, per trial ``[T]``."""

    falsified: np.ndarray  # bool: some rho < 0 within the budget
    simulations_to_falsify: np.ndarray  # simulations used up to the first rho < 0 (nan: none)
    simulations: np.ndarray  # simulations used in all
    best: np.ndarray  # smallest rho found (the falsifying one, if any)
    diverged: np.ndarray  # bool: the falsifying run diverged (rho = -inf)
    wall_s: np.ndarray  # seconds from the start until the trial stopped (trials run together)
    best_so_far: np.ndarray  # [T, budget]: best rho within s = 1..budget simulations (inf: none)
    max_abs_z: np.ndarray  # largest |z| the method asked for (<= 1: the bounds held)
    z_best: np.ndarray  # [T, D] the profile of ``best`` (w = w_bar * z over the intervals)


class _Account:
    """One trial's ledger: simulations used, the best ``rho``, where it was falsified."""

    def __init__(self, budget: int, dim: int = 0):
        self.budget, self.used, self.best, self.at = budget, 0.0, np.inf, np.nan
        self.used_k, self.best_k, self.max_abs, self.wall = [], [], 0.0, np.nan
        self.z_best = np.full(dim, np.nan)

    def affordable(self, rows: int, cost: float) -> int:
        return min(rows, int((self.budget - self.used) / cost + 1e-9))

    def record(self, rho: np.ndarray, cost: float, z: np.ndarray | None = None) -> bool:
        """Count ``rho`` (of the profiles ``z``) in order; True when the trial is falsified
        (its later rows dropped)."""
        hits = np.flatnonzero(rho < 0)
        if hits.size:
            rho = rho[: hits[0] + 1]
        if z is not None:
            self.max_abs = max(self.max_abs, float(np.max(np.abs(z[: len(rho)]))))
            if np.min(rho) < self.best:
                self.z_best = np.array(z[int(np.argmin(rho))])
        used = self.used + cost * np.arange(1, len(rho) + 1)
        best = np.minimum.accumulate(np.minimum(rho, self.best))
        self.used, self.best = float(used[-1]), float(best[-1])
        self.used_k.append(used)
        self.best_k.append(best)
        if hits.size:
            self.at = self.used
        return bool(hits.size)

    def curve(self) -> np.ndarray:
        """Best ``rho`` within ``s = 1..budget`` simulations."""
        out = np.full(self.budget, np.inf)
        if self.used_k:
            used, best = np.concatenate(self.used_k), np.concatenate(self.best_k)
            k = np.searchsorted(used, np.arange(1, self.budget + 1) + 1e-9, side="right") - 1
            out = np.where(k >= 0, best[np.maximum(k, 0)], np.inf)
        return out


def _serve(call, kind: str, requests: dict, accounts: list, cost: float) -> tuple[dict, set]:
    """Answer the requests of one kind (trial -> :class:`Request`) in one batched call, each
    cut to what its trial can afford; also the trials to stop (falsified or out of budget)."""
    rows = {t: accounts[t].affordable(len(r.z), cost) for t, r in requests.items()}
    stopped = {t for t, r in requests.items() if rows[t] < len(r.z)}
    asked = [t for t in requests if rows[t] > 0]
    answers = {}
    if not asked:
        return answers, stopped
    Z = [np.asarray(requests[t].z)[: rows[t]] for t in asked]
    out = call(np.concatenate(Z))
    split = np.cumsum([len(z) for z in Z])[:-1]
    if kind == "gradient":
        parts = list(zip(*(np.split(o, split) for o in out)))
    else:
        parts = np.split(out, split)
    for t, z, part in zip(asked, Z, parts):
        if accounts[t].record(part[0] if kind == "gradient" else part, cost, z):
            stopped.add(t)
        answers[t] = part
    return answers, stopped


def run_trials(
    box: BlackBox,
    name: str,
    trials: int,
    budget: int,
    seed: int,
    gradient_cost: float = 1.0,
) -> Trials:
    """``trials`` independent trials of method ``name`` on ``box`` within ``budget``
    simulations each, in lock-step (module docstring)."""
    make = method(name, gradient_cost)
    calls = {"evaluate": (box.evaluate, 1.0), "gradient": (box.gradient, float(gradient_cost))}
    accounts = [_Account(budget, box.dim) for _ in range(trials)]
    rngs = [np.random.default_rng([seed, t]) for t in range(trials)]
    gens = [make(rng, box.dim, box.search, budget) for rng in rngs]
    pending = {t: next(g) for t, g in enumerate(gens)}
    t0 = time.perf_counter()
    try:
        while pending:
            answers, stopped = {}, set()
            for kind, (call, cost) in calls.items():
                requests = {t: r for t, r in sorted(pending.items()) if r.kind == kind}
                got, stop = _serve(call, kind, requests, accounts, cost)
                answers.update(got)
                stopped |= stop
            for t in sorted(pending):
                try:
                    if t in stopped:
                        raise StopIteration
                    pending[t] = gens[t].send(answers[t])
                except StopIteration:  # stopped here, or the method ended by itself
                    accounts[t].wall = time.perf_counter() - t0
                    gens[t].close()
                    del pending[t]
    finally:
        for g in gens:
            g.close()
    return _trials(accounts)


def _trials(accounts: list[_Account]) -> Trials:
    return Trials(
        falsified=np.array([np.isfinite(a.at) for a in accounts]),
        simulations_to_falsify=np.array([a.at for a in accounts]),
        simulations=np.array([a.used for a in accounts]),
        best=np.array([a.best for a in accounts]),
        diverged=np.array([np.isneginf(a.best) for a in accounts]),
        wall_s=np.array([a.wall for a in accounts]),
        best_so_far=np.stack([a.curve() for a in accounts]),
        max_abs_z=np.array([a.max_abs for a in accounts]),
        z_best=np.stack([a.z_best for a in accounts]),
    )
