"""``python experiments/run.py KEY=VALUE ...``: one study from config (SPEC §9).

List values of ``scenario``, ``gamma``, ``seed``, ``apf.radius`` and ``apf.intensity`` are
vectorised axes of one compiled ``jit(vmap(simulate))`` shape. Only the distinct points run
(plain NMPC repeats across ``gamma``, ideal across ``seed``); their metrics are expanded back to
every point. The lanes run in chunks through the results store (:mod:`jaxugv.store`) of the
hydra run directory, so a rerun there (``hydra.run.dir=DIR``) resumes after the last finished
chunk. Writes ``metrics.csv`` (one row per study point and agent), ``results.npz`` (reload with
``jaxugv.load(DIR)``) and, unless ``plots=false``, trajectory and control figures.
"""

from __future__ import annotations

import dataclasses
import logging
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from experiments.runtime import use_host_cores  # noqa: E402

if __name__ == "__main__":  # as a script, before JAX starts: every CPU core is a device
    use_host_cores()

import hydra  # noqa: E402
import jax  # noqa: E402
import numpy as np  # noqa: E402
from omegaconf import DictConfig, OmegaConf  # noqa: E402

import jaxugv  # noqa: E402
from experiments.build import (  # noqa: E402
    make_problem,
    point_coords,
    point_params,
    stack_params,
    study_points,
    unique_points,
)
from experiments.config import ConfigError, validate, validate_options  # noqa: E402
from experiments.results import metrics_rows, write_csv  # noqa: E402
from experiments.runtime import enable_compilation_cache, reported_errors  # noqa: E402
from jaxugv import store  # noqa: E402
from jaxugv.progress import Progress  # noqa: E402
from jaxugv.study import run_chunked  # noqa: E402

log = logging.getLogger(__name__)
logging.getLogger("jax._src.xla_bridge").setLevel(logging.WARNING)  # no TPU probe noise
SATURATION_TAIL = 100  # run_chunked's default: samples of the "pinned at saturation" test
MAX_LOGGED_ROWS = 60


def _manifest(study, points, first, chunk: int) -> dict:
    """What :class:`jaxugv.store.RunStore` records; ``config`` is fingerprinted."""
    axes = ("scenario", "gamma", "seed", "apf_radius", "apf_intensity")
    lane = {int(i): k for k, i in enumerate(first)}
    return {
        "config": {
            "study": dataclasses.asdict(study),
            "chunk_size": chunk,
            "saturation_tail": SATURATION_TAIL,
            "jaxugv": jaxugv.__version__,
        },
        "n_lanes": len(first),
        "chunk_size": chunk,
        "n_agents": study.n_agents,
        "n_steps": study.n_steps,
        "axes": {name: list(getattr(study, name)) for name in axes},
        "points": [
            {**dataclasses.asdict(p), "lane": lane.get(p.index)} for p in points
        ],  # lane: null for a duplicate (its values are those of the first equal point)
    }


def _progress_log() -> logging.Logger:
    """``jaxugv.progress``, sent only to hydra's log file when there is one (not the console:
    the terminal gets the redrawn line instead, and nothing when it is not a TTY)."""
    logger = logging.getLogger("jaxugv.progress")
    files = [h for h in logging.getLogger().handlers if isinstance(h, logging.FileHandler)]
    if files:
        logger.handlers, logger.propagate = files, False
    return logger


def run(cfg: dict, out_dir: Path) -> dict:
    """Validate ``cfg``, run its distinct points in chunks through the results store of
    ``out_dir`` (resuming finished chunks), write ``metrics.csv``, ``results.npz``, figures."""
    study = validate(cfg)  # before anything is compiled
    opts = validate_options(cfg)
    n_devices = jax.local_device_count() if opts.devices is None else opts.devices
    if n_devices > jax.local_device_count():
        raise ConfigError(
            f"config key 'devices' = {opts.devices!r}: only {jax.local_device_count()} local"
            " devices (on a CPU set JAXUGV_CPU_DEVICES or XLA_FLAGS before the run)"
        )
    enable_compilation_cache(opts.compilation_cache)
    out_dir = Path(out_dir)
    points = study_points(study)
    first, inverse = unique_points(points)
    problem = make_problem(study)
    params = stack_params([point_params(study, points[i]) for i in first])
    # run_chunked shards each chunk over the local devices: a multiple of their count
    chunk = store.chunk_lanes(len(first), opts.chunk_size, n_devices)
    run_store = store.RunStore(out_dir, _manifest(study, points, first, chunk), resume=opts.resume)
    progress = Progress(
        run_store.n_chunks,
        study.n_agents * study.n_steps,
        stream=sys.stderr,
        log=_progress_log(),
        enabled=opts.progress,
    )

    def skip(index: int):
        done = run_store.skip(index)
        if done is not None:
            progress.skipped(index)
        return done

    def on_chunk(index, lanes, metrics):
        run_store.save(index, lanes, metrics)
        progress(index, lanes, metrics)

    t0 = time.perf_counter()
    lane_metrics, traj = run_chunked(
        problem,
        params,
        chunk_size=chunk,
        metrics_only=not opts.plots,  # no figures: nothing of size T is kept
        record_every=opts.record_every,
        devices=n_devices,
        saturation_tail=SATURATION_TAIL,
        safety_radius=study.safety_radius,
        on_chunk=on_chunk,
        skip=None if opts.plots else skip,  # figures need the trajectories: recompute
    )
    wall = time.perf_counter() - t0
    metrics = {k: np.asarray(v)[inverse] for k, v in lane_metrics.items()}
    results = store.StudyResults(point_coords(points), metrics, run_store.manifest["axes"])
    store.write_results(out_dir, results)
    rows = metrics_rows(points, metrics)
    write_csv(out_dir / "metrics.csv", rows)
    log.info(
        "%d study points (%d distinct lanes computed in %d chunks of %d, %d resumed) x %d agents"
        " x %d steps in %.2f s (compile included)",
        len(points),
        len(first),
        run_store.n_chunks,
        chunk,
        len(run_store.resumed),
        study.n_agents,
        study.n_steps,
        wall,
    )
    diverged = np.any(lane_metrics["status"] == jaxugv.DIVERGED, axis=1)
    if diverged.any():
        log.warning(
            "%d of %d lanes diverged: flagged (status) in metrics.csv, excluded from statistics",
            int(diverged.sum()),
            len(first),
        )
    for row in rows[:MAX_LOGGED_ROWS]:
        log.info(
            "%-8s gamma=%-5s seed=%-4s agent %d: e=(%+.4f, %+.4f, %+.4f) consumption %.2f %s",
            row["scenario"],
            row["gamma"],
            row["seed"],
            row["agent"],
            row["err_x"],
            row["err_v"],
            row["err_theta"],
            row["consumption"],
            row["status"],
        )
    if len(rows) > MAX_LOGGED_ROWS:
        log.info("... %d more rows in metrics.csv", len(rows) - MAX_LOGGED_ROWS)
    if opts.plots:
        shown = points[: opts.max_plots]
        _write_figures(out_dir, shown, inverse, traj, study.Ts * opts.record_every)
    return {
        "study": study,
        "points": points,
        "lanes": first,
        "inverse": inverse,
        "rows": rows,
        "results": results,
        "trajectory": traj,
        "wall_s": wall,
        "computed_chunks": run_store.n_chunks - len(run_store.resumed),
        "resumed_chunks": len(run_store.resumed),
    }


def _write_figures(out_dir: Path, points, inverse, traj, ts: float) -> None:
    from jaxugv import plotting

    s, u = np.asarray(traj.s), np.asarray(traj.u)
    t = ts * np.arange(s.shape[1])
    for point in points:
        title = point.label.rsplit("_p", 1)[0].replace("_", " ")
        plotting.save(
            plotting.plot_trajectories(s[inverse[point.index]], title),
            out_dir / f"trajectory_{point.label}.png",
        )
        plotting.save(
            plotting.plot_controls(t, u[inverse[point.index]], title),
            out_dir / f"controls_{point.label}.png",
        )


@hydra.main(config_path="../conf", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> float:
    out_dir = Path(hydra.core.hydra_config.HydraConfig.get().runtime.output_dir)
    with reported_errors(log, out_dir):
        result = run(OmegaConf.to_container(cfg, resolve=True), out_dir)
    errors = [abs(r["err_x"]) + abs(r["err_v"]) + abs(r["err_theta"]) for r in result["rows"]]
    return float(max(errors))  # a scalar for hydra sweepers


if __name__ == "__main__":
    main()
