"""``python experiments/run.py KEY=VALUE ...``: one study from config (SPEC §9).

List values of ``scenario``, ``gamma``, ``seed``, ``apf.radius`` and ``apf.intensity`` are
vectorised axes of one compiled
``jit(vmap(simulate))`` call. Writes ``metrics.csv`` (one row per study point and agent) and,
unless ``plots=false``, trajectory and control figures into the hydra run directory.
"""

from __future__ import annotations

import logging
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import hydra  # noqa: E402
import numpy as np  # noqa: E402
from omegaconf import DictConfig, OmegaConf  # noqa: E402

from experiments.build import make_problem, point_params, stack_params, study_points  # noqa: E402
from experiments.config import ConfigError, validate  # noqa: E402
from experiments.results import metrics_rows, write_csv  # noqa: E402
from jaxugv.study import run_chunked  # noqa: E402

log = logging.getLogger(__name__)
logging.getLogger("jax._src.xla_bridge").setLevel(logging.WARNING)  # no TPU probe noise


def run(cfg: dict, out_dir: Path) -> dict:
    """Validate ``cfg``, run the study as one batch, write results into ``out_dir``."""
    study = validate(cfg)  # before anything is compiled
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    points = study_points(study)
    problem = make_problem(study)
    params = stack_params([point_params(study, p) for p in points])
    plots = bool(cfg.get("plots", True))
    t0 = time.perf_counter()
    metrics, traj = run_chunked(
        problem,
        params,
        chunk_size=cfg.get("chunk_size"),
        metrics_only=not plots,  # no figures: nothing of size T is kept
        safety_radius=study.safety_radius,
    )
    wall = time.perf_counter() - t0
    rows = metrics_rows(points, metrics)
    write_csv(out_dir / "metrics.csv", rows)
    log.info(
        "%d study points x %d agents x %d steps in %.2f s (compile included)",
        len(points),
        study.n_agents,
        study.n_steps,
        wall,
    )
    for row in rows:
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
    if plots:
        _write_figures(out_dir, points[: int(cfg.get("max_plots", 12))], traj, study.Ts)
    return {"study": study, "points": points, "rows": rows, "trajectory": traj, "wall_s": wall}


def _write_figures(out_dir: Path, points, traj, ts: float) -> None:
    from jaxugv import plotting

    s, u = np.asarray(traj.s), np.asarray(traj.u)
    t = ts * np.arange(s.shape[1])
    for point in points:
        title = point.label.rsplit("_p", 1)[0].replace("_", " ")
        plotting.save(
            plotting.plot_trajectories(s[point.index], title),
            out_dir / f"trajectory_{point.label}.png",
        )
        plotting.save(
            plotting.plot_controls(t, u[point.index], title),
            out_dir / f"controls_{point.label}.png",
        )


@hydra.main(config_path="../conf", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> float:
    out_dir = Path(hydra.core.hydra_config.HydraConfig.get().runtime.output_dir)
    try:
        result = run(OmegaConf.to_container(cfg, resolve=True), out_dir)
    except ConfigError as err:
        log.error("%s", err)
        raise SystemExit(f"config error: {err}") from None
    errors = [abs(r["err_x"]) + abs(r["err_v"]) + abs(r["err_theta"]) for r in result["rows"]]
    return float(max(errors))  # a scalar for hydra sweepers


if __name__ == "__main__":
    main()
