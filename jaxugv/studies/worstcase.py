"""``python experiments/worstcase.py [KEY=VALUE ...]``: the worst bounded disturbance of every study
point, found by gradient (SPEC §13, :mod:`jaxugv.analysis.worstcase`).

For every distinct point of the study grid (``scenario x gamma x apf x Tp x ...``, the same axes
as ``run.py``), in chunks of ``chunk_size`` points through the results store of the run
directory (a rerun with ``hydra.run.dir=DIR`` resumes after the last finished chunk):

1. **Comparisons**, scored by the same damage in one batched call: no disturbance, the point's
   own seed draw (the thesis' seed 42 by default), and ``worstcase.mc_samples`` Monte-Carlo
   constant draws with the same bounds (seeds ``0..n-1``: the thesis draw, or the per-agent
   draw when ``worstcase.shared=false``). The seed's run also records the game's predicted
   worst case ``w*(t_k)`` of every agent.
2. **The attack**: ``worstcase.restarts`` projected-Adam ascents of ``worstcase.iterations``
   steps from random profiles (restart 0 from the point's worst Monte-Carlo draw when
   ``worstcase.init_from_mc``), all (point, restart) pairs in one ``vmap``, sharded over the
   devices.
3. **Replays** at sample resolution: the best profile of every restart (the best iterate the
   ascent evaluated, start included; the reported damage is this re-evaluation, equal to the
   ascent's own value to rounding) and the game's ``w*`` clipped to the bounds, per agent
   (plain NMPC predicts ``w* = 0``: its replay is the undisturbed run).
4. **The worst known**: the largest point damage of everything scored within the bounds
   (:data:`SOURCES`, ties to the first: ``undisturbed``, ``thesis_seed``, ``mc_worst``,
   ``game_wstar``, ``attack``; a diverged run, ``inf``, is the worst of all).

Writes ``worstcase.csv`` (one row per study point and agent, after the study's coordinate
columns): ``damage_*`` is the agent's damage under the disturbance named (``worst``: the worst
known for the point, whichever of the sources it was; ``attack``: the attack's best restart;
``mc_worst``: the Monte-Carlo draw worst for the point; ``mc_median``: the agent's median over
the draws; ``thesis_seed``, ``game_wstar``, ``undisturbed``), and ``point_damage_*`` the point's
damage (summed over agents; for ``min_distance`` the worst agent's), the same on every row of
the point; ``point_damage_worst`` is the maximum over the sources, hence ``>=`` every other
column. ``worst_source`` names the column it came from (``attack`` only when the attack found
strictly more than every other).
``iterations`` (most gradient steps a restart ran), ``restarts``, ``restarts_diverged`` and
``mc_diverged`` (runs the disturbance made diverge: the worst case, damage ``inf``),
``status`` (``diverged`` when the worst known disturbance made the controller diverge). Also
``worst_disturbance.npz`` (the worst known profile, at sample resolution and over the
intervals, its source; every restart's profile, histories) and, unless ``plots=false``,
``worst_disturbance.png``, ``damage_vs_gamma.png`` and ``pareto.png`` (undisturbed against
worst-known damage per controller, the Pareto front marked).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from functools import lru_cache
from pathlib import Path

import hydra
import jax
import numpy as np
from omegaconf import DictConfig

import jaxugv
from jaxugv.analysis import worstcase as wc
from jaxugv.results import store
from jaxugv.results.axes import csv_coordinates
from jaxugv.runtime import exported, memory
from jaxugv.runtime.chunks import device_count, map_chunks, take_lanes
from jaxugv.runtime.host import run_job
from jaxugv.runtime.sharding import over_devices, program_mesh
from jaxugv.sim.disturbance import constant_draw
from jaxugv.sim.problem import shared_fields
from jaxugv.studies.build import StudyBatch, point_coords, study_batch
from jaxugv.studies.config import (
    ConfigError,
    WorstCaseOptions,
    validate,
    validate_options,
    validate_worstcase,
)
from jaxugv.studies.overrides import PARQUET_UNREAD, Keys
from jaxugv.studies.run import job_share, params_digest, prepare_host

log = logging.getLogger(__name__)

#: The disturbances every point is scored under, besides the Monte-Carlo draws and the attack.
REFERENCES = ("undisturbed", "thesis_seed", "game_wstar")
#: Every disturbance the study evaluates within the bounds, named by its column suffix, in the
#: tie order of ``worst_source``: the simplest first, so ``attack`` means that the attack found
#: strictly more than every other (``mc_worst``: the Monte-Carlo draw worst for the point).
SOURCES = ("undisturbed", "thesis_seed", "mc_worst", "game_wstar", "attack")
DAMAGE_COLUMNS = ("worst", "attack", "mc_worst", "mc_median", *REFERENCES)
COUNT_COLUMNS = ("iterations", "restarts", "restarts_diverged", "mc_diverged", "status")
TABLE = "worstcase.csv"
PROFILES = "worst_disturbance.npz"
#: The arrays of PROFILES that are not per point (a merge of shards takes them from one).
PROFILES_SHARED = ("t_start",)
#: Chunk outputs of this layout (in the store's fingerprint: older run dirs are not resumed).
CHUNK_FORMAT = 3


def csv_columns(coordinates) -> tuple[str, ...]:
    """The columns of ``worstcase.csv`` after the study's ``coordinates``."""
    return (
        *coordinates,
        "study",
        "point",
        "agent",
        *(f"damage_{c}" for c in DAMAGE_COLUMNS),
        *(f"point_damage_{c}" for c in DAMAGE_COLUMNS),
        "worst_source",
        *COUNT_COLUMNS,
    )


# --------------------------------------------------------------------- compiled pieces
exported.serializable(wc.AscentResult)  # the ascender's result


def all_lanes(params: jaxugv.ScenarioParams, n: int) -> jaxugv.ScenarioParams:
    """Every field with the lane axis (shared fields broadcast), for sharding."""
    shared = shared_fields(params)
    return jaxugv.ScenarioParams(
        *(np.full(n, f) if s else np.asarray(f) for f, s in zip(params, shared))
    )


def _program(name: str, one, problem: jaxugv.Problem, attack: wc.Attack, n_devices: int):
    """``vmap(one)`` over the pairs, compiled over ``n_devices``, exported when the process has
    a compilation cache (:func:`jaxugv.runtime.exported.program`: a warm run skips tracing)."""
    static = {"function": f"{__name__}.{name}", "problem": problem, "attack": attack,
              "n_devices": n_devices}  # fmt: skip
    mesh = program_mesh(n_devices, problem.agent_shards)
    return exported.program(over_devices(jax.vmap(one), n_devices), static, mesh)


@lru_cache(maxsize=16)
def evaluator(problem: jaxugv.Problem, attack: wc.Attack, n_devices: int):
    """``(params [E], sequences [E, T, N, nw]) -> evaluate`` of every pair."""
    one = lambda p, seq: wc.evaluate(problem, p, seq, attack)
    return _program("evaluator", one, problem, attack, n_devices)


@lru_cache(maxsize=16)
def ascender(problem: jaxugv.Problem, attack: wc.Attack, n_devices: int):
    """``(params [E], z0 [E, K, Na, nw]) -> AscentResult`` of one restart per pair."""
    one = lambda p, z0: jax.tree.map(lambda a: a[0], wc.ascend(problem, p, z0[None], attack))
    return _program("ascender", one, problem, attack, n_devices)


def pairs(fn, params, lanes, payload, batch: int, n_devices: int, keep=lambda out: out):
    """``keep(fn(params of lanes[i], payload(i)))`` over the pairs ``i`` in calls of exactly
    ``batch`` pairs (rounded up to the device count; the last call padded), so every call of a
    study has one compiled shape. ``payload(indices)`` builds a call's inputs (host memory stays
    ``O(batch)``); ``keep`` picks what of a call's outputs is gathered."""
    chunk = -(-batch // n_devices) * n_devices
    take = lambda idx: (all_lanes(take_lanes(params, lanes[idx]), len(idx)), payload(idx))
    outs = map_chunks(lambda args: keep(fn(*args)), take, len(lanes), chunk)
    return jax.tree.map(lambda *a: np.concatenate(a), *outs)


def lane_bounds(batch: StudyBatch) -> np.ndarray:
    """``w_bar [L, nw]`` of every distinct lane (the study's bound times its ``w_scale``)."""
    return np.broadcast_to(
        np.asarray(batch.params.w_bar), (len(batch.first), batch.problem.model.nw)
    )


def mc_profiles(opts: WorstCaseOptions, n_agents: int, nw: int) -> np.ndarray:
    """Normalised Monte-Carlo constant draws ``[M, Na, nw]`` (``w = w_bar * z``): seeds
    ``0..M-1`` of the thesis draw (shared) or of the per-agent draw."""
    kind, n = ("constant", 1) if opts.attack.shared else ("per_agent", n_agents)
    ones = np.ones(nw)
    return np.stack([constant_draw(kind, j, n, ones) for j in range(opts.mc_samples)])


def comparison_constants(batch: StudyBatch, lanes: np.ndarray, opts: WorstCaseOptions):
    """The constant disturbances every lane is scored under, absolute, ``[L, 2 + M, N, nw]``:
    none, the point's seed draw, the ``M`` Monte-Carlo draws (``w_bar * z``); and the draws'
    normalised profiles ``z [M, Na, nw]``."""
    problem, params = batch.problem, batch.params
    n, nw, L, M = problem.n_agents, problem.model.nw, len(lanes), opts.mc_samples
    w_bar = lane_bounds(batch)[lanes]
    seed_w = np.broadcast_to(np.asarray(params.w)[lanes].reshape(L, -1, nw), (L, n, nw))
    mc_z = mc_profiles(opts, n, nw)
    mc = np.broadcast_to(mc_z[None], (L, *mc_z.shape)) * w_bar.reshape(L, 1, 1, nw)
    constants = np.concatenate(
        [np.zeros((L, 1, n, nw)), seed_w[:, None], np.broadcast_to(mc, (L, M, n, nw))], 1
    )
    return constants, mc_z


def score_constants(batch, lanes, constants, opts: WorstCaseOptions, n_devices: int):
    """Score ``constants [L, S, N, nw]`` held over the run: per-agent ``[L, S, N]`` and point
    ``[L, S]`` damages, diverged ``[L, S]``, and the game's ``w* [L, T, N, nw]`` recorded on
    the run under the second disturbance (the seed's draw)."""
    problem, params = batch.problem, batch.params
    L, S, n, nw = constants.shape
    T = problem.n_steps + 1
    flat = constants.reshape(L * S, n, nw)
    held = lambda idx: np.broadcast_to(flat[idx][:, None], (len(idx), T, n, nw))
    evaluate = evaluator(problem, opts.attack, n_devices)
    lane_of_pair = np.repeat(lanes, S)
    index = np.arange(L * S).reshape(L, S)
    first_two, draws = index[:, :2].ravel(), index[:, 2:].ravel()  # the first two record w*
    per_a, tot_a, div_a, w_star = pairs(
        evaluate, params, lane_of_pair[first_two], lambda idx: held(first_two[idx]),
        opts.eval_batch, n_devices,
    )  # fmt: skip
    per_b, tot_b, div_b = pairs(
        evaluate, params, lane_of_pair[draws], lambda idx: held(draws[idx]), opts.eval_batch,
        n_devices, keep=lambda out: out[:3],
    )  # fmt: skip
    join = lambda a, b: np.concatenate([a.reshape(L, 2, *a.shape[1:]),
                                        b.reshape(L, S - 2, *b.shape[1:])], axis=1)  # fmt: skip
    return join(per_a, per_b), join(tot_a, tot_b), join(div_a, div_b), w_star[1::2]


def run_ascents(batch, lanes, z0: np.ndarray, opts: WorstCaseOptions, n_devices: int):
    """The attack from the starts ``z0 [L, R, K, Na, nw]``: the :class:`AscentResult` of every
    (lane, restart) pair, ``[L, R, ...]``, all pairs of the chunk in one call."""
    L, R = z0.shape[:2]
    ascent = pairs(
        ascender(batch.problem, opts.attack, n_devices),
        batch.params,
        np.repeat(lanes, R),
        lambda idx: z0.reshape(L * R, *z0.shape[2:])[idx],
        L * R,
        n_devices,
    )
    return jax.tree.map(lambda a: a.reshape(L, R, *a.shape[1:]), ascent)


def replay_profiles(batch, lanes, replay, found, opts: WorstCaseOptions, n_devices: int):
    """Score the game's clipped ``w*`` replay ``[L, T, N, nw]`` and every restart's found
    profile ``[L, R, T, Na, nw]`` (absolute, sample resolution): per-agent ``[L, 1 + R, N]`` and
    point ``[L, 1 + R]`` damages, the replay first, and the game's ``w* [L, 1 + R, T, N, nw]``
    recorded on each of those runs."""
    L, R, T = found.shape[:3]
    n, nw = replay.shape[2:]

    def payload(idx):  # pair i: lane i // (1 + R), then the w* replay or restart i % (1 + R) - 1
        lane, which = np.divmod(idx, 1 + R)
        best = np.broadcast_to(found[lane, np.maximum(which - 1, 0)], (len(idx), T, n, nw))
        return np.where((which == 0)[:, None, None, None], replay[lane], best)

    per, tot, _, w_star = pairs(
        evaluator(batch.problem, opts.attack, n_devices), batch.params, np.repeat(lanes, 1 + R),
        payload, opts.eval_batch, n_devices,
    )  # fmt: skip
    return per.reshape(L, 1 + R, n), tot.reshape(L, 1 + R), w_star.reshape(L, 1 + R, T, n, nw)


def attack_chunk(batch: StudyBatch, lanes: np.ndarray, opts: WorstCaseOptions, n_devices: int):
    """Everything of the worst-case study for the distinct lanes ``lanes`` (numpy arrays with
    the lane axis first; see the module docstring), with the disturbances the damages were
    scored under (``w_*``, absolute) so that the worst known one can be stored."""
    problem, attack, L = batch.problem, opts.attack, len(lanes)
    T, rows = problem.n_steps + 1, np.arange(len(lanes))
    t0 = time.perf_counter()
    w_bar = lane_bounds(batch)[lanes]
    constants, mc_z = comparison_constants(batch, lanes, opts)
    per1, tot1, div1, w_star = score_constants(batch, lanes, constants, opts, n_devices)
    log.info("%d comparison runs: %.1f s", constants.shape[0] * constants.shape[1],
             time.perf_counter() - t0)  # fmt: skip
    z0 = np.asarray(wc.random_starts(opts.seed, opts.restarts, wc.profile_shape(attack, problem)))
    z0 = np.broadcast_to(z0[None], (L, *z0.shape)).copy()
    mc_worst = _first_max(tot1[:, 2:])  # [L]
    if opts.init_from_mc:
        z0[:, 0] = mc_z[mc_worst][:, None]  # constant over the intervals
    ascent = run_ascents(batch, lanes, z0, opts, n_devices)
    log.info("%d ascents x %d steps: %.1f s", L * opts.restarts, attack.iterations,
             time.perf_counter() - t0)  # fmt: skip
    box = w_bar[:, None, None, :]
    replay = np.clip(w_star, -box, box)  # [L, T, N, nw]: the game's w*, within the bounds
    found = w_bar.reshape(L, 1, 1, 1, -1) * np.asarray(wc.expand(ascent.z, T, axis=2))
    per2, tot2, w_star2 = replay_profiles(batch, lanes, replay, found, opts, n_devices)
    log.info("%d replays: %.1f s (compile included throughout)", L * (1 + opts.restarts),
             time.perf_counter() - t0)  # fmt: skip
    return {
        "per_undisturbed": per1[:, 0],
        "per_thesis_seed": per1[:, 1],
        "per_mc": per1[:, 2:],
        "point_mc": tot1[:, 2:],
        "mc_diverged": div1[:, 2:],
        "per_game_wstar": per2[:, 0],
        "point_game_wstar": tot2[:, 0],
        "per_restart": per2[:, 1:],
        "point_restart": tot2[:, 1:],
        "ascent_damage": ascent.damage,
        "ascent_diverged": ascent.diverged,
        "ascent_iterations": ascent.iterations,
        "ascent_history": ascent.history,
        "ascent_path": ascent.path,
        "profiles": ascent.z,
        "point_undisturbed": tot1[:, 0],
        "point_thesis_seed": tot1[:, 1],
        "z0": z0,
        "w_thesis_seed": constants[:, 1],
        "w_mc_worst": constants[rows, 2 + mc_worst],
        "w_game_wstar": replay,
        # the game's own w* along the attack's run (its best restart, point_table's choice)
        "wstar_on_attack": w_star2[rows, 1 + _first_max(tot2[:, 1:])],
        "wstar_clipped": np.mean(np.abs(w_star) > box, axis=(1, 2, 3)),
    }


# --------------------------------------------------------------------- tables
def _first_max(a: np.ndarray) -> np.ndarray:
    """Index of the largest entry along the last axis (inf counts, nan never wins; ties: the
    first)."""
    return np.argmax(np.where(np.isnan(a), -np.inf, a), axis=-1)


def point_table(out: dict) -> dict:
    """Per lane ``{column: [L, N]}`` (``damage_*``) and ``[L]`` (``point_damage_*``, counts).

    ``attack``: the restart whose best iterate's replay is worst; ``mc_worst``: the worst draw;
    ``worst``: the worst known, the first of :data:`SOURCES` with the largest point damage
    (``worst_source``: its index; diverged, ``inf``, beats everything)."""
    rows = np.arange(out["point_mc"].shape[0])
    best = _first_max(out["point_restart"])
    mc = _first_max(out["point_mc"])
    table = {
        "damage_attack": out["per_restart"][rows, best],
        "damage_mc_worst": out["per_mc"][rows, mc],
        "damage_mc_median": np.median(out["per_mc"], axis=1),
        "point_damage_attack": out["point_restart"][rows, best],
        "point_damage_mc_worst": out["point_mc"][rows, mc],
        "point_damage_mc_median": np.median(out["point_mc"], axis=1),
        "iterations": out["ascent_iterations"].max(axis=1),
        "restarts_diverged": out["ascent_diverged"].sum(axis=1),
        "mc_diverged": out["mc_diverged"].sum(axis=1),
        "attack_restart": best,
    }
    for ref in REFERENCES:
        table[f"damage_{ref}"] = out[f"per_{ref}"]
        table[f"point_damage_{ref}"] = out[f"point_{ref}"]
    points = np.stack([table[f"point_damage_{s}"] for s in SOURCES], axis=-1)  # [L, S]
    source = _first_max(points)
    table["worst_source"] = source
    table["point_damage_worst"] = points[rows, source]
    per_agent = np.stack([table[f"damage_{s}"] for s in SOURCES], axis=1)  # [L, S, N]
    table["damage_worst"] = per_agent[rows, source]
    return table


def source_intervals(out: dict, table: dict, w_bar: np.ndarray, source: np.ndarray):
    """The disturbance ``SOURCES[source[l]]`` of every lane ``l`` as a profile over the attack's
    ``K`` intervals, absolute, per agent ``[L, K, N, nw]`` (``w_bar [L, nw]``): the attack's
    best restart or a constant (exact); NaN for the game's ``w*`` replay, which is not
    piecewise constant over the intervals (see :func:`source_sequences`)."""
    L, _, K, _, nw = out["profiles"].shape
    n = out["per_undisturbed"].shape[1]
    rows = np.arange(L)
    attack = out["profiles"][rows, table["attack_restart"]] * w_bar[:, None, None, :]
    constant = {
        "undisturbed": np.zeros((L, n, nw)),
        "thesis_seed": out["w_thesis_seed"],
        "mc_worst": out["w_mc_worst"],
        "game_wstar": np.full((L, n, nw), np.nan),
    }
    profiles = [
        np.broadcast_to(attack, (L, K, n, nw)) if s == "attack"
        else np.broadcast_to(constant[s][:, None], (L, K, n, nw))
        for s in SOURCES
    ]  # fmt: skip
    return np.stack(profiles, axis=1)[rows, source]


def source_sequences(out: dict, table: dict, w_bar: np.ndarray, source: np.ndarray):
    """The disturbance ``SOURCES[source[l]]`` of every lane ``l`` at sample resolution, as it
    was scored, ``[L, T, N, nw]``: :func:`source_intervals` expanded, or the game's ``w*``
    clipped to the bounds (the replayed profile); ``evaluate`` of row ``l`` gives
    ``point_damage_<source>`` of the lane."""
    T = out["w_game_wstar"].shape[1]
    sequences = np.array(wc.expand(source_intervals(out, table, w_bar, source), T, axis=1))
    game = np.asarray(source) == SOURCES.index("game_wstar")
    sequences[game] = out["w_game_wstar"][game]
    return sequences


def csv_rows(batch: StudyBatch, table: dict, restarts: int) -> list[dict]:
    """One row per study point and agent (``status``: ``diverged`` when the worst known
    disturbance made the controller diverge)."""
    rows = []
    for p, lane in enumerate(batch.inverse):
        for agent in range(batch.study.n_agents):
            point = batch.points[p]
            row = {**csv_coordinates(point.columns, batch.columns), "study": point.study}
            row.update(point=point.index, agent=agent)
            for c in DAMAGE_COLUMNS:
                row[f"damage_{c}"] = float(table[f"damage_{c}"][lane, agent])
                row[f"point_damage_{c}"] = float(table[f"point_damage_{c}"][lane])
            diverged = not np.isfinite(table["point_damage_worst"][lane])
            row.update(
                worst_source=SOURCES[table["worst_source"][lane]],
                iterations=int(table["iterations"][lane]),
                restarts=restarts,
                restarts_diverged=int(table["restarts_diverged"][lane]),
                mc_diverged=int(table["mc_diverged"][lane]),
                status="diverged" if diverged else "converged",
            )
            rows.append(row)
    return rows


# --------------------------------------------------------------------- the study
def _manifest(batch: StudyBatch, opts: WorstCaseOptions, chunk: int, shard=(0, 1)) -> dict:
    sharded = {"shard": list(shard)} if shard[1] > 1 else {}  # as run.py's
    return {
        "config": {
            **sharded,
            "study": dataclasses.asdict(batch.study),
            "worstcase": {**dataclasses.asdict(opts), "attack": opts.attack._asdict()},
            "chunk_size": chunk,
            "params": params_digest(batch.params),
            "jaxugv": jaxugv.__version__,
            "kind": "worstcase",
            "chunk_format": CHUNK_FORMAT,
        },
        "n_lanes": len(batch.first),
        "chunk_size": chunk,
    }


def _check_memory(batch: StudyBatch, opts: WorstCaseOptions, chunk: int, n_devices: int) -> None:
    """Refuse, before anything compiles, a study whose largest call cannot fit: the
    comparisons' pairs or the chunk's (point, restart) pairs."""
    try:
        memory.check(batch.problem, max(opts.eval_batch, chunk * opts.restarts), n_devices)
    except MemoryError as err:
        raise ConfigError(str(err)) from None


def _log_plan(batch: StudyBatch, opts: WorstCaseOptions, n_chunks: int) -> None:
    attack = opts.attack
    log.info(
        "worst-case search: %d points (%d distinct) x %d agents, %.3g s; %s damage, K = %d"
        " intervals (%s), %d restarts x %d iterations, %d Monte-Carlo draws; %d chunk(s)",
        len(batch.points),
        len(batch.first),
        batch.study.n_agents,
        batch.study.t_stop,
        attack.damage,
        attack.intervals,
        "shared" if attack.shared else "per agent",
        opts.restarts,
        attack.iterations,
        opts.mc_samples,
        n_chunks,
    )


def attack_in_chunks(batch, opts: WorstCaseOptions, chunk: int, n_devices: int, run_store) -> dict:
    """:func:`attack_chunk` of every chunk of ``chunk`` distinct lanes (finished ones read back
    from ``run_store``), concatenated along the lane axis."""

    def compute(lanes):  # the last chunk comes padded with repeats: the same compiled shapes
        t = time.perf_counter()
        out = attack_chunk(batch, lanes, opts, n_devices)
        log.info("chunk of %d points: %.1f s", len(lanes), time.perf_counter() - t)
        return out

    outs = map_chunks(
        compute,
        lambda lanes: lanes,
        len(batch.first),
        chunk,
        on_chunk=run_store.save,
        skip=run_store.skip,
    )
    return {k: np.concatenate([o[k] for o in outs]) for k in outs[0]}


def run(cfg: dict, out_dir: Path) -> dict:
    """Validate ``cfg`` (before anything is compiled), attack every distinct point in chunks
    through the results store of ``out_dir`` (resuming finished chunks), write the tables."""
    study = validate(cfg)
    opts = validate_worstcase(cfg, study)
    run_opts = validate_options(cfg)
    prepare_host(run_opts)
    out_dir = Path(out_dir)
    batch = job_share(study_batch(study), run_opts)
    n_devices = device_count(run_opts.devices)
    chunk = store.chunk_lanes(len(batch.first), run_opts.chunk_size)
    _check_memory(batch, opts, chunk, n_devices)
    shard = (run_opts.shard, run_opts.num_shards)
    manifest = _manifest(batch, opts, chunk, shard)
    run_store = store.RunStore(out_dir, manifest, resume=run_opts.resume)
    _log_plan(batch, opts, run_store.n_chunks)
    t0 = time.perf_counter()
    out = attack_in_chunks(batch, opts, chunk, n_devices, run_store)
    wall = time.perf_counter() - t0
    table = point_table(out)
    rows = csv_rows(batch, table, opts.restarts)
    store.write_csv(out_dir / TABLE, rows, csv_columns(batch.columns))
    _write_profiles(out_dir, batch, out, table)
    _log_summary(batch, table, out, wall, run_store)
    if run_opts.plots:
        _write_figures(out_dir, batch, out, table)
    return {
        "study": study,
        "batch": batch,
        "rows": rows,
        "table": table,
        "raw": out,
        "wall_s": wall,
    }


def _write_profiles(out_dir: Path, batch: StudyBatch, out: dict, table: dict) -> None:
    """``worst_disturbance.npz``, per point ``P``: the worst known disturbance (the one that
    scored ``point_damage_worst``, named by ``worst_source``) at sample resolution ``worst_sequence
    [P, T, N, nw]`` (what its run evaluated) and over the ``K`` intervals ``worst [P, K, N, nw]``
    (NaN where it is the game's ``w*``); the attack's best profile ``attack [P, K, Na, nw]``
    and the game's own prediction ``w*`` along that run, unclipped, ``wstar_on_attack [P, T, N,
    nw]`` (zero for plain NMPC),
    every restart's ``[P, R, K, Na, nw]`` and start, the ascent histories, the interval start
    times (all absolute)."""
    lanes, w_bar = batch.inverse, lane_bounds(batch)
    scale = w_bar[:, None, None, None, :]
    profiles = out["profiles"] * scale  # [L, R, K, Na, nw]
    K = profiles.shape[2]
    coords = point_coords(batch.points, batch.columns)
    arrays = {f"coord__{k}": v for k, v in coords.items()}
    arrays.update(
        worst=source_intervals(out, table, w_bar, table["worst_source"])[lanes],
        worst_sequence=source_sequences(out, table, w_bar, table["worst_source"])[lanes],
        worst_source=np.asarray(SOURCES)[table["worst_source"]][lanes],
        attack=profiles[np.arange(len(profiles)), table["attack_restart"]][lanes],
        wstar_on_attack=out["wstar_on_attack"][lanes],
        restarts=profiles[lanes],
        history=out["ascent_history"][lanes],
        start=out["z0"][lanes] * scale[lanes],
        point_damage_worst=table["point_damage_worst"][lanes],
        point_damage_attack=table["point_damage_attack"][lanes],
        t_start=np.arange(K) * (batch.problem.n_steps + 1) / K * batch.study.Ts,
    )
    store.atomic_write(out_dir / PROFILES, lambda fh: np.savez(fh, **arrays))


def _warn_attack(table: dict, out: dict) -> None:
    """Warn where the attack's own result is below the worst Monte-Carlo draw, or below another
    disturbance the study evaluated (a finite attack only: a diverged one found the worst);
    note where the game's ``w*`` left the bounds (its replay is clipped)."""
    attack = table["point_damage_attack"]
    below = attack < table["point_damage_mc_worst"]
    if below.any():
        log.warning(
            "%d point(s) where the attack found less than the worst Monte-Carlo draw: raise"
            " worstcase.iterations / restarts (init_from_mc=true starts from that draw)",
            int(below.sum()),
        )
    source = table["worst_source"]
    beaten = (source != SOURCES.index("attack")) & ~np.isinf(attack)
    if beaten.any():
        n_by = [(s, int(np.sum(beaten & (source == i)))) for i, s in enumerate(SOURCES)]
        counts = ", ".join(f"{s} {k}" for s, k in n_by if k)
        log.warning(
            "%d point(s) where the attack found no more than another evaluated disturbance"
            " (worst_source: %s): damage_worst reports that one, damage_attack the attack's",
            int(beaten.sum()),
            counts,
        )
    clipped = out["wstar_clipped"] > 0
    if clipped.any():
        log.info(
            "%d point(s) whose game w* left the bounds (up to %.1f %% of its entries): its"
            " replay (damage_game_wstar) is clipped to them",
            int(clipped.sum()),
            100 * float(out["wstar_clipped"].max()),
        )


def _log_summary(batch: StudyBatch, table: dict, out: dict, wall: float, run_store) -> None:
    found, replayed = out["ascent_damage"], out["point_restart"]
    finite = np.isfinite(found) & np.isfinite(replayed)
    gap = np.abs(replayed[finite] - found[finite]) / np.abs(found[finite])
    rel = float(np.max(gap)) if finite.any() else 0.0
    log.info(
        "%d distinct points in %.1f s (%d chunk(s), %d resumed); replayed profiles agree with the"
        " ascent's values to %.1e (relative)",
        len(batch.first),
        wall,
        run_store.n_chunks,
        len(run_store.resumed),
        rel,
    )
    _warn_attack(table, out)
    for i in batch.first:
        point = batch.points[i]
        lane = batch.inverse[i]
        log.info(
            "%-32s worst %.6g (%s)  attack %.6g  MC worst %.6g  MC median %.6g  undisturbed"
            " %.6g  seed %.6g  game w* %.6g%s",
            point.label.rsplit("_p", 1)[0],
            table["point_damage_worst"][lane],
            SOURCES[table["worst_source"][lane]],
            *(table[f"point_damage_{c}"][lane] for c in DAMAGE_COLUMNS[1:]),
            "  (diverged)" if not np.isfinite(table["point_damage_worst"][lane]) else "",
        )


def _write_figures(out_dir: Path, batch: StudyBatch, out: dict, table: dict) -> None:
    """``worst_disturbance.png`` (agent 0's worst known disturbance of the first points, at
    sample resolution), ``damage_vs_gamma.png`` and ``pareto.png``."""
    import matplotlib.pyplot as plt

    from jaxugv.viz import plotting

    study, model = batch.study, batch.problem.model
    lanes = batch.first
    sequences = source_sequences(out, table, lane_bounds(batch), table["worst_source"])
    edges = np.arange(sequences.shape[1] + 1) * study.Ts
    fig, axes = plt.subplots(model.nw, 1, figsize=(7, 2.2 * model.nw + 1), sharex=True)
    axes = np.atleast_1d(axes)
    for i in lanes[:8]:
        lane = batch.inverse[i]
        label = batch.points[i].label.rsplit("_p", 1)[0].replace("_", " ")
        label += f" ({SOURCES[table['worst_source'][lane]]})"
        for c in range(model.nw):
            axes[c].stairs(sequences[lane, :, 0, c], edges, baseline=None, lw=1.4, label=label)
    for c in range(model.nw):
        axes[c].set_ylabel(f"w{c + 1}")
        axes[c].grid(True, alpha=0.3)
    axes[0].legend(fontsize=7)
    axes[-1].set_xlabel("t (s)")
    axes[0].set_title("worst known disturbance (agent 0's; its source in the legend)")
    plotting.save(fig, out_dir / "worst_disturbance.png")

    plotting.save(_damage_vs_gamma(batch, table), out_dir / "damage_vs_gamma.png")
    plotting.save(_pareto(batch, table), out_dir / "pareto.png")


def draw_pareto(ax, x: np.ndarray, y: np.ndarray, names) -> None:
    """Undisturbed ``x [n]`` against worst-known damage ``y [n]`` on ``ax``, one point per
    controller named by ``names``, the Pareto front (:func:`jaxugv.analysis.worstcase.
    non_dominated`: no other controller is at least as good in both and better in one) joined
    and ringed. A diverged worst case (``inf``) is drawn at the top, marked ``x``."""
    finite = np.isfinite(y)
    front = np.asarray(wc.non_dominated(np.stack([x, np.where(finite, y, np.nan)], 1)))
    top = np.max(y[finite]) if finite.any() else 1.0
    right = np.max(x[np.isfinite(x)]) if np.isfinite(x).any() else 0.0
    for xi, yi, ok, name in zip(x, y, finite, names):
        at = (xi if np.isfinite(xi) else right, yi if ok else top)
        ax.plot(*at, "o" if ok else "x", ms=6)
        ax.annotate(name, at, fontsize=7, textcoords="offset points", xytext=(4, 3))
    order = np.argsort(x[front])
    ax.plot(x[front][order], y[front][order], "k--", lw=1, label="Pareto front")
    ax.plot(x[front], y[front], "o", mfc="none", mec="k", ms=11)
    ax.set_xlabel("undisturbed damage")
    ax.set_ylabel("worst known damage")
    ax.grid(True, alpha=0.3)


def _pareto(batch: StudyBatch, table: dict):
    """:func:`draw_pareto` of every controller (distinct lane) of the study."""
    import matplotlib.pyplot as plt

    names = [batch.points[int(i)].label.rsplit("_p", 1)[0].replace("_", " ") for i in batch.first]
    fig, ax = plt.subplots(figsize=(7, 5))
    draw_pareto(ax, table["point_damage_undisturbed"], table["point_damage_worst"], names)
    ax.legend(fontsize=8)
    ax.set_title("performance against worst case, one point per controller")
    fig.tight_layout()
    return fig


def _damage_vs_gamma(batch: StudyBatch, table: dict):
    """Point damage against gamma, min-max NMPC (lines) vs plain NMPC (horizontal): absolute
    (left) and added by the disturbance, ``damage - damage_undisturbed`` (right). A point the
    attack made diverge is marked with an ``x`` at the top of its panel."""
    import matplotlib.pyplot as plt

    lanes = [int(i) for i in batch.first]
    robust = sorted((batch.points[i].gamma, batch.inverse[i]) for i in lanes
                    if batch.points[i].scenario == "robust")  # fmt: skip
    plain = [batch.inverse[i] for i in lanes if batch.points[i].scenario == "nominal"][:1]
    base = table["point_damage_undisturbed"]
    styles = {
        "worst": ("o", "-", "worst known"),
        "attack": ("d", "-.", "attack"),
        "mc_worst": ("s", "--", "MC worst"),
        "mc_median": ("^", ":", "MC median"),
    }
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
    for ax, added in zip(axes, (False, True)):
        for key, (marker, ls, name) in styles.items():
            values = table[f"point_damage_{key}"] - (base if added else 0.0)
            color = None
            if robust:
                g = np.asarray([r[0] for r in robust])
                v = np.asarray([values[lane] for _, lane in robust])
                line = ax.plot(g, np.where(np.isfinite(v), v, np.nan), marker=marker, ls=ls,
                               label=f"min-max, {name}")  # fmt: skip
                color = line[0].get_color()
                if (~np.isfinite(v)).any():
                    top = (
                        np.nanmax(np.where(np.isfinite(v), v, np.nan))
                        if np.isfinite(v).any()
                        else 1
                    )
                    ax.plot(g[~np.isfinite(v)], np.full((~np.isfinite(v)).sum(), top), "x",
                            color=color, ms=10, label=f"min-max, {name}: diverged")  # fmt: skip
            for lane in plain:
                if np.isfinite(values[lane]):
                    ax.axhline(values[lane], ls=ls, color=color or "gray", alpha=0.5, lw=1.2,
                               label=f"plain NMPC, {name}")  # fmt: skip
        ax.set_xlabel("gamma")
        ax.set_xscale("log")
        ax.grid(True, alpha=0.3)
        ax.set_ylabel("damage added by the disturbance" if added else "damage")
    axes[0].legend(fontsize=7)
    axes[0].set_title(f"worst-case {batch.problem.model.name} formation damage")
    axes[1].set_title("minus the undisturbed run's damage")
    fig.tight_layout()
    return fig


KEYS = Keys("worstcase.py", unread=PARQUET_UNREAD)


@hydra.main(config_path="../conf", config_name="worstcase", version_base="1.3")
def main(cfg: DictConfig) -> None:
    run_job(run, cfg, log, KEYS)
