"""``python experiments/run.py KEY=VALUE ...``: one study from config (SPEC §9).

List values of any axis (:data:`jaxugv.results.axes.AXES`: ``scenario``, ``gamma``, ``seed``,
``apf.radius``, ``apf.intensity``, ``Tp``, ``u_max``, ``formation_radius``, ...) are vectorised
axes of one compiled ``jit(vmap(simulate))`` shape. Only the distinct points run (plain NMPC
repeats across ``gamma``, ideal across ``seed``); their metrics are expanded back to every
point. The lanes run in chunks through the results store (:mod:`jaxugv.results.store`) of the
hydra run directory, so a rerun there (``hydra.run.dir=DIR``) resumes after the last finished
chunk. Writes ``metrics.csv`` (one row per study point and agent), ``results.npz`` (reload with
``jaxugv.load(DIR)``), unless ``plots=false`` trajectory and control figures, and with
``animate=true`` a GIF of the formation for the first points.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import logging
import sys
import time
from pathlib import Path

import hydra
import jax
import numpy as np
from omegaconf import DictConfig

import jaxugv
from jaxugv.results import axes as ax
from jaxugv.results import store
from jaxugv.runtime import memory
from jaxugv.runtime.chunks import device_plan, run_chunked
from jaxugv.runtime.host import enable_compilation_cache, export_dir, run_job
from jaxugv.runtime.progress import Progress
from jaxugv.sim.metrics import MetricOptions, metric_names
from jaxugv.studies import diagnose
from jaxugv.studies.build import (
    PointTable,
    StudyBatch,
    point_coords,
    shard_batch,
    study_batch,
)
from jaxugv.studies.config import ConfigError, validate, validate_options
from jaxugv.studies.overrides import WORSTCASE_UNREAD, Keys

log = logging.getLogger(__name__)
MAX_LOGGED_ROWS = 60
STUDIES = "studies"  # sub-directory of a run dir: one results store per compiled call


#: Above this many points the manifest records a digest of the points, not their list (a
#: study of 10^6 points would write a manifest of 4 GB; the points follow from its config).
MANIFEST_POINTS = 10_000


def _manifest(batch: StudyBatch, options: MetricOptions, chunk: int, shard=(0, 1)) -> dict:
    """What :class:`jaxugv.results.store.RunStore` records; ``config`` is fingerprinted (with
    ``shard = [k, K]`` for job ``k`` of ``K``; an unsharded study's manifest is unchanged)."""
    study = batch.study
    sharded = {"shard": list(shard)} if shard[1] > 1 else {}
    return {
        "config": {
            **sharded,
            "study": dataclasses.asdict(study),
            "chunk_size": chunk,
            "metrics": options._asdict(),
            # the static structure (a hand-built one, as the thesis job's, too)
            "problem": batch.problem.as_dict(),
            "params": params_digest(batch.params),  # hand-built batches (thesis) differ here
            "jaxugv": jaxugv.__version__,
        },
        "n_lanes": len(batch.first),
        "chunk_size": chunk,
        "n_agents": study.n_agents,
        "n_steps": study.n_steps,
        "model": study.model,
        "axes": {ax.BY_KEY[k].column: list(v) for k, v in study.axes.items()},
        "points": _manifest_points(batch),
    }


def _manifest_points(batch: StudyBatch):
    """Every point's columns and lane (null for a duplicate: its values are those of the first
    equal point); above :data:`MANIFEST_POINTS` points, their number and a sha256 of the same."""
    table = PointTable.of(batch.points)
    lane = np.full(len(table), -1, dtype=np.int64)
    lane[batch.first] = np.arange(len(batch.first))
    if len(table) > MANIFEST_POINTS:
        columns = [a.column for a in ax.AXES] + ["study", "point"]
        arrays = [table.column(c) for c in columns] + [lane]
        return {"n": len(table), "sha256": params_digest(arrays)}
    return [
        {**p.columns, "lane": None if lane[i] < 0 else int(lane[i])} for i, p in enumerate(table)
    ]


def params_digest(params) -> str:
    """sha256 of the batched parameter arrays (what the lanes compute from)."""
    digest = hashlib.sha256()
    for leaf in jax.tree.leaves(params):
        a = np.ascontiguousarray(np.asarray(leaf))
        digest.update(f"{a.dtype}{a.shape}".encode())
        digest.update(a.tobytes())
    return digest.hexdigest()


def _progress_log() -> logging.Logger:
    """``jaxugv.runtime.progress``, sent only to hydra's log file when there is one (not the
    console: the terminal gets the redrawn line instead, and nothing when it is not a TTY)."""
    logger = logging.getLogger("jaxugv.runtime.progress")
    files = [h for h in logging.getLogger().handlers if isinstance(h, logging.FileHandler)]
    if files:
        logger.handlers, logger.propagate = files, False
    return logger


def _plan_chunks(batch: StudyBatch, opts, *, metrics_only: bool):
    """The device plan of the lanes (a lone big formation: its agents split, or one CPU device;
    run_chunked plans the same), the devices a chunk may use, and the chunk size, refused by
    :func:`jaxugv.runtime.memory.check` before anything compiles if a chunk cannot fit."""
    n_devices = jax.local_device_count() if opts.devices is None else opts.devices
    planned, lane_devices = device_plan(batch.problem, len(batch.first), n_devices)
    chunk = store.chunk_lanes(len(batch.first), opts.chunk_size, lane_devices)
    try:
        memory.check(
            planned, chunk, lane_devices, metrics_only=metrics_only,
            record_every=opts.record_every,
        )  # fmt: skip
    except MemoryError as err:
        raise ConfigError(str(err)) from None
    return planned, n_devices, chunk


#: A chunk of at least this many agents (lanes x agents) reports its samples from inside the
#: scan (:mod:`jaxugv.sim.reporting`), about :data:`IN_SCAN_REPORTS` times: it runs long, and
#: its program is then traced in each process (a host callback is not exported).
IN_SCAN_AGENTS = 1000
IN_SCAN_REPORTS = 100


def in_scan_reports(chunk_agents: int, n_steps: int) -> int:
    """``report_every`` of a chunk of ``chunk_agents`` agents: 0 (chunk-level progress only)
    below :data:`IN_SCAN_AGENTS`, else every ``(n_steps + 1) / IN_SCAN_REPORTS`` samples."""
    if chunk_agents < IN_SCAN_AGENTS:
        return 0
    return max(1, (n_steps + 1) // IN_SCAN_REPORTS)


def _chunk_callbacks(run_store: store.RunStore, progress: Progress, *, metrics_only: bool):
    """``(skip, on_chunk)`` of :func:`jaxugv.runtime.chunks.run_chunked`: a finished chunk is
    read back from the store, a computed one saved; both reported to ``progress``."""

    def skip(index: int):
        done = run_store.skip(index, None if metrics_only else jaxugv.Trajectory)
        if done is not None:
            progress.skipped(index)
        return done

    def on_chunk(index, lanes, metrics, **traj):  # traj=: with trajectories
        run_store.save(index, lanes, metrics, **traj)
        progress(index, lanes, metrics)

    return skip, on_chunk


def _point_results(batch: StudyBatch, lane_metrics, axes: dict, name: str) -> store.StudyResults:
    """The lanes' metrics expanded to every study point (``name``: the points' study)."""
    points = PointTable.of(batch.points)
    if name:
        points = points.named(name)
    names = metric_names(batch.problem.model)  # the model's order (jax sorts dict keys)
    metrics = {k: np.asarray(lane_metrics[k])[batch.inverse] for k in names}
    return store.StudyResults(point_coords(points, batch.columns), metrics, axes)


def _log_diagnoses(results: store.StudyResults, batch: StudyBatch, out_dir: Path, name: str):
    """Why lanes failed (:func:`jaxugv.studies.diagnose.lane_diagnoses`), named by their call."""
    call = name or (out_dir.name if out_dir.parent.name == STUDIES else "")
    for level, line in diagnose.lane_diagnoses(results.take(batch.first), batch):
        log.log(level, "%s%s", f"{call}: " if call else "", line)


def run_study(
    batch: StudyBatch, out_dir: Path, opts, *, metrics_only: bool, name: str = ""
) -> tuple[store.StudyResults, object, store.RunStore, float]:
    """Run a :class:`StudyBatch` through the results store of ``out_dir`` (finished chunks,
    with their trajectories unless ``metrics_only``, are resumed); write ``results.npz``.

    Returns ``(results [points], trajectory [lanes] or None, the store, wall seconds)``."""
    study = batch.study
    options = MetricOptions(safety_radius=study.apf.min_search_radius)
    planned, n_devices, chunk = _plan_chunks(batch, opts, metrics_only=metrics_only)
    run_store = store.RunStore(
        out_dir,
        _manifest(batch, options, chunk, (opts.shard, opts.num_shards)),
        resume=opts.resume,
        record_every=opts.record_every,
    )
    progress = Progress(
        run_store.n_chunks,
        study.n_agents * study.n_steps,
        stream=sys.stderr,
        log=_progress_log(),
        enabled=opts.progress,
        samples=study.n_steps + 1,
        chunk_lanes=chunk,
    )
    report_every = in_scan_reports(chunk * study.n_agents, study.n_steps) if opts.progress else 0
    skip, on_chunk = _chunk_callbacks(run_store, progress, metrics_only=metrics_only)
    t0 = time.perf_counter()
    lane_metrics, traj = run_chunked(
        planned,  # run_chunked keeps a plan (an agent split, or the devices) it is given
        batch.params,
        chunk_size=chunk,
        metrics_only=metrics_only,
        record_every=opts.record_every,
        devices=n_devices,
        metric_options=options,
        on_chunk=on_chunk,
        skip=skip,
        export_dir=export_dir(opts.compilation_cache),
        on_sample=progress.sample if report_every else None,
        report_every=report_every,
    )
    wall = time.perf_counter() - t0
    results = _point_results(batch, lane_metrics, run_store.manifest["axes"], name)
    store.write_results(out_dir, results)
    _log_diagnoses(results, batch, out_dir, name)
    return results, traj, run_store, wall


def job_share(batch: StudyBatch, opts) -> StudyBatch:
    """The share of ``batch`` of job ``shard`` of ``num_shards`` (:func:`shard_batch`; the
    whole batch for one job); more jobs than distinct lanes is a :class:`ConfigError`."""
    if opts.num_shards > len(batch.first):
        raise ConfigError(
            f"config key 'num_shards' = {opts.num_shards}: must be <= the study's "
            f"{len(batch.first)} distinct lanes (a job with no lane would compute nothing)"
        )
    return shard_batch(batch, opts.shard, opts.num_shards)


def check_devices(opts) -> None:
    if opts.devices is not None and opts.devices > jax.local_device_count():
        raise ConfigError(
            f"config key 'devices' = {opts.devices!r}: only {jax.local_device_count()} local"
            " devices (on a CPU set JAXUGV_CPU_DEVICES or XLA_FLAGS before the run)"
        )


def prepare_host(opts) -> None:
    """The last step of a study before it compiles: ``devices`` checked against the local
    devices, the persistent compile cache (``compilation_cache``) switched on."""
    check_devices(opts)
    enable_compilation_cache(opts.compilation_cache)


def run(cfg: dict, out_dir: Path) -> dict:
    """Validate ``cfg``, run its distinct points in chunks through the results store of
    ``out_dir`` (resuming finished chunks), write ``metrics.csv``, ``results.npz``, figures."""
    start = time.perf_counter()
    study = validate(cfg)  # before anything is compiled
    opts = validate_options(cfg)
    prepare_host(opts)
    out_dir = Path(out_dir)
    batch = job_share(study_batch(study), opts)
    figures = opts.plots or opts.animate
    setup = time.perf_counter() - start
    results, traj, run_store, wall = run_study(batch, out_dir, opts, metrics_only=not figures)
    rows = results.rows()
    columns = results.columns
    store.write_metrics_csv(out_dir / store.CSV_NAME, results)
    if opts.parquet:
        store.write_metrics_parquet(out_dir / "metrics.parquet", results)
    log.info(
        "%d study points (%d distinct lanes computed in %d chunks of %d, %d resumed) x %d agents"
        " x %d steps in %.2f s (compile included)",
        len(batch.points),
        len(batch.first),
        run_store.n_chunks,
        run_store.chunk_size,
        len(run_store.resumed),
        study.n_agents,
        study.n_steps,
        wall,
    )
    _log_rows(results, rows, batch)
    # the simulation is run_chunked's wall time; "results" the store's set-up, results.npz,
    # metrics.csv and the log (everything of run_study but the simulation, and after it)
    phases = {"setup": setup, "simulation": wall}
    phases["results"] = time.perf_counter() - start - setup - wall
    log.info("phases: %s", ", ".join(f"{k} {v:.2f} s" for k, v in phases.items()))
    shown = batch.points[: opts.max_plots]
    if opts.plots:
        _write_figures(out_dir, shown, batch, traj, study.Ts * opts.record_every)
    if opts.animate:
        _write_animations(out_dir, shown[: opts.max_animations], batch, traj, opts.record_every)
    return {
        "study": study,
        "points": batch.points,
        "lanes": batch.first,
        "inverse": batch.inverse,
        "rows": rows,
        "columns": columns,
        "results": results,
        "trajectory": traj,
        "wall_s": wall,
        "phases": phases,
        "computed_chunks": run_store.n_chunks - len(run_store.resumed),
        "resumed_chunks": len(run_store.resumed),
    }


def _log_rows(results: store.StudyResults, rows, batch: StudyBatch) -> None:
    errors = [k for k in results.metrics if k.startswith("err_")]
    for row in itertools.islice(rows, MAX_LOGGED_ROWS):
        e = ", ".join(f"{row[k]:+.4f}" for k in errors)
        log.info(
            "%-8s gamma=%-5s seed=%-4s agent %d: e=(%s) consumption %.2f %s",
            row["scenario"],
            row["gamma"],
            row["seed"],
            row["agent"],
            e,
            row["consumption"],
            row["status"],
        )
    if len(rows) > MAX_LOGGED_ROWS:
        log.info("... %d more rows in metrics.csv", len(rows) - MAX_LOGGED_ROWS)


def _positions(batch: StudyBatch) -> dict[int, int]:
    """``{point index: position in batch.points}`` (a shard's points: a subset of the study's)."""
    return {int(k): i for i, k in enumerate(PointTable.of(batch.points).index)}


def _write_figures(out_dir: Path, points, batch: StudyBatch, traj, ts: float) -> None:
    from jaxugv.viz import plotting

    model = batch.problem.model
    s, u = np.asarray(traj.s), np.asarray(traj.u)
    t = ts * np.arange(s.shape[1])
    position = _positions(batch)
    for point in points:
        title = point.label.rsplit("_p", 1)[0].replace("_", " ")
        lane = batch.inverse[position[point.index]]
        plotting.save(
            plotting.plot_trajectories(s[lane], title, model=model),
            out_dir / f"trajectory_{point.label}.png",
        )
        plotting.save(
            plotting.plot_controls(t, u[lane], title, names=model.controls),
            out_dir / f"controls_{point.label}.png",
        )


def _write_animations(out_dir: Path, points, batch: StudyBatch, traj, every: int) -> None:
    from jaxugv.viz.animation import animate_formation

    model = batch.problem.model
    p = np.asarray(model.position(traj.s))  # [L, T, N, 2]
    refs = np.asarray(model.position(traj.ref))
    position = _positions(batch)
    for point in points:
        lane = batch.inverse[position[point.index]]
        path = out_dir / f"formation_{point.label}.gif"
        title = point.label.rsplit("_p", 1)[0].replace("_", " ")
        animate_formation(
            p[lane], path, dt=batch.study.Ts * every, references=refs[lane], title=title
        )
        log.info("animation: %s", path)


KEYS = Keys("run.py", unread=WORSTCASE_UNREAD)


@hydra.main(config_path="../conf", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> float:
    result = run_job(run, cfg, log, KEYS)
    metrics = result["results"].metrics
    errors = sum(np.abs(v) for k, v in metrics.items() if k.startswith("err_"))  # [P, N]
    return float(np.nanmax(errors))  # the sweepers' objective: the largest summed |error|
