"""``python experiments/thesis.py``: the main job, every study of thesis chapter 3 (SPEC §9).

Compiled calls, as few as the shapes allow:

1. one 6-agent batch holding the formation run of 3.2.1 (ideal, master to (20, 0, pi/6)), the
   ideal / nominal / robust comparison of 3.2.2 (gamma 2, 4, 10, 25, master to (10, 0, pi/6)),
   the APF grid of 3.3 (gamma 4 and 10 x r x m) and a closed-loop critical-gamma bracket;
2. the re-formation (restart from the formed states towards (10, 0, pi/6)) and the refining
   batch of the critical-gamma bisection (new batch shapes);
3. the single UGV of 3.2.1 (one agent).

Writes ``metrics.csv`` (every study row, with a ``study`` column), ``report.md`` (Tables
3.1-3.12, thesis beside jaxugv, and the discussion) and the figures into the hydra run dir.
"""

from __future__ import annotations

import dataclasses
import logging
import sys
import time
from functools import partial
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import hydra  # noqa: E402
import jax  # noqa: E402
import numpy as np  # noqa: E402
from omegaconf import DictConfig, OmegaConf  # noqa: E402

import jaxugv  # noqa: E402
from experiments.build import StudyPoint, point_params, stack_params  # noqa: E402
from experiments.config import ConfigError, Study, validate  # noqa: E402
from experiments.report import write_figures, write_report  # noqa: E402
from experiments.results import metrics_rows, write_csv  # noqa: E402
from jaxugv.robust import critical_gamma  # noqa: E402
from jaxugv.rollout import reformation_tolerance_met, restart_params  # noqa: E402

log = logging.getLogger(__name__)
logging.getLogger("jax._src.xla_bridge").setLevel(logging.WARNING)


@dataclasses.dataclass
class Batch:
    """Study points of one compiled call, their results and metrics."""

    points: list[StudyPoint]
    params: jaxugv.ScenarioParams
    traj: jaxugv.Trajectory | None = None
    metrics: dict | None = None

    def lane(self, study: str, **coords) -> int:
        """Index of the single point of ``study`` whose fields equal ``coords``."""
        hits = [i for i, p in enumerate(self.points) if p.study == study
                and all(getattr(p, k) == v for k, v in coords.items())]
        if len(hits) != 1:
            raise KeyError(f"{study} {coords}: {len(hits)} matches")
        return hits[0]


def _validate_thesis(th: dict) -> None:
    for key in ("gammas", "apf_gammas", "apf_radii", "critical_scan"):
        for v in th[key]:
            if not isinstance(v, int | float) or not v > 0:
                raise ConfigError(f"config key 'thesis.{key}' = {th[key]!r}: values must be > 0")
    for v in th["apf_intensities"]:
        if not isinstance(v, int | float) or v < 0:
            raise ConfigError(f"config key 'thesis.apf_intensities' = {v!r}: must be >= 0")
    for key in ("single_ref", "robust_ref"):
        if len(th[key]) != 3:
            raise ConfigError(f"config key 'thesis.{key}' = {th[key]!r}: must have 3 numbers")
    if int(th["critical_refine"]) < 1:
        raise ConfigError(f"config key 'thesis.critical_refine' = {th['critical_refine']!r}")


def _point(study_name, index, scenario, gamma=float("inf"), seed=None, r=None, m=None):
    return StudyPoint(index=index, scenario=scenario, gamma=gamma, seed=seed, apf_radius=r,
                      apf_intensity=m, study=study_name)


def formation_batch(base: Study, th: dict) -> Batch:
    """Call 1: formation, robust comparison, APF grid and the critical-gamma scan (6 agents)."""
    seed, points, refs = base.seed[0], [], []

    def add(ref, *args, **kw):
        points.append(_point(args[0], len(points), *args[1:], **kw))
        refs.append(ref)

    single, robust = tuple(th["single_ref"]), tuple(th["robust_ref"])
    add(single, "formation", "ideal")
    add(robust, "robust", "ideal")
    add(robust, "robust", "nominal", seed=seed)
    for g in th["gammas"]:
        add(robust, "robust", "robust", float(g), seed)
    for g in th["apf_gammas"]:
        for r in th["apf_radii"]:
            for m in th["apf_intensities"]:
                add(robust, "apf", "robust", float(g), seed, r=float(r), m=float(m))
    for g in th["critical_scan"]:
        if g not in th["gammas"]:
            add(robust, "critical", "robust", float(g), seed)
    params = [point_params(dataclasses.replace(base, master_ref=ref), p)
              for p, ref in zip(points, refs)]
    return Batch(points, stack_params(params))


def run_batch(problem: jaxugv.Problem, batch: Batch, safety_radius: float) -> Batch:
    batch.traj = jax.block_until_ready(jaxugv.simulate_batch(problem, batch.params))
    summarise = partial(jaxugv.summarise, safety_radius=safety_radius)
    batch.metrics = {k: np.asarray(v) for k, v in jax.vmap(summarise)(batch.traj, batch.params).items()}
    return batch


def _converged(batch: Batch, lane: int) -> bool:
    return bool(np.all(batch.metrics["status"][lane] == jaxugv.CONVERGED))


def critical_bracket(batch: Batch, study_names=("robust", "critical")) -> tuple[float, float]:
    """(largest diverged gamma, smallest converged gamma) among the robust non-APF lanes."""
    lanes = [(p.gamma, i) for i, p in enumerate(batch.points)
             if p.study in study_names and p.scenario == "robust"]
    diverged = [g for g, i in lanes if not _converged(batch, i)]
    converged = [g for g, i in lanes if _converged(batch, i)]
    lo = max((g for g in diverged if not converged or g < min(converged)), default=float("nan"))
    return lo, min(converged, default=float("nan"))


def run_thesis(cfg: dict, out_dir: Path) -> dict:
    """Run every study of chapter 3; write metrics.csv, report.md and the figures."""
    base = validate(cfg)
    th = cfg["thesis"]
    _validate_thesis(th)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    timings = {}

    def problem(n_agents, apf=True):
        return jaxugv.Problem(
            n_agents=n_agents, n_steps=base.n_steps, horizon_steps=base.horizon_steps,
            max_iter=base.max_iter, tol=base.tol, method=base.method,
            apf_placement=base.apf_placement if apf else None, topology=base.topology,
        )

    six = problem(base.n_agents)
    t0 = time.perf_counter()
    main = run_batch(six, formation_batch(base, th), base.safety_radius)
    timings["formation, robust, APF, critical scan (1 call)"] = time.perf_counter() - t0
    log.info("call 1: %d study points x %d agents in %.1f s", len(main.points), base.n_agents,
             timings["formation, robust, APF, critical scan (1 call)"])

    # Re-formation: from the formed states (all errors below reform_tol) towards robust_ref.
    t0 = time.perf_counter()
    f_lane = main.lane("formation")
    traj_f = jax.tree.map(lambda a: a[f_lane], main.traj)
    formed = bool(reformation_tolerance_met(traj_f, th["reform_tol"]))
    params_f = jax.tree.map(lambda a: a[f_lane], main.params)
    restart = restart_params(params_f, traj_f, np.asarray(th["robust_ref"], dtype=np.float64))
    reform = run_batch(six, Batch([_point("reformation", 0, "ideal")],
                                  jax.tree.map(lambda a: a[None], restart)), base.safety_radius)
    timings["re-formation (1 call)"] = time.perf_counter() - t0

    # Closed-loop critical gamma: refine the bracket of call 1 with one more batch.
    t0 = time.perf_counter()
    lo, hi = critical_bracket(main)
    refine = None
    if np.isfinite(lo) and np.isfinite(hi):
        gammas = np.linspace(lo, hi, int(th["critical_refine"]) + 2)[1:-1]
        robust = dataclasses.replace(base, master_ref=tuple(th["robust_ref"]))
        points = [_point("critical_refine", i, "robust", float(g), base.seed[0])
                  for i, g in enumerate(gammas)]
        refine = run_batch(six, Batch(points, stack_params([point_params(robust, p) for p in points])),
                           base.safety_radius)
        lo_r, hi_r = critical_bracket(refine, ("critical_refine",))
        lo = lo_r if np.isfinite(lo_r) else lo
        hi = hi_r if np.isfinite(hi_r) else hi
    timings["critical-gamma refinement (1 call)"] = time.perf_counter() - t0

    # Single UGV of 3.2.1.
    t0 = time.perf_counter()
    single_study = dataclasses.replace(base, n_agents=1, master_ref=tuple(th["single_ref"]))
    single_point = _point("single", 0, "ideal")
    single = run_batch(problem(1, apf=False),
                       Batch([single_point], stack_params([point_params(single_study, single_point)])),
                       base.safety_radius)
    timings["single UGV (1 call)"] = time.perf_counter() - t0

    # Analytic (linearised) critical gammas per agent and channel.
    theta_ref = np.asarray(main.traj.ref[main.lane("robust", scenario="ideal"), -1, :, 2])
    analytic = {
        "theta": critical_gamma("theta", [base.Q[2]], [base.R[1]], [base.P[2]], base.Tp),
        "xv": [critical_gamma("xv", list(base.Q[:2]), [base.R[0]], list(base.P[:2]), base.Tp,
                              float(th_i)) for th_i in theta_ref],
        "theta_ref": theta_ref,
    }
    timings["total"] = time.perf_counter() - t_start

    batches = [main, reform, single] + ([refine] if refine is not None else [])
    rows = []
    for b in batches:
        rows += metrics_rows(b.points, b.metrics)
    write_csv(out_dir / "metrics.csv", rows)
    results = dict(main=main, reform=reform, single=single, refine=refine, formed=formed,
                   critical_closed_loop=(lo, hi), analytic=analytic, timings=timings,
                   study=base, thesis=th, rows=rows)
    if cfg.get("plots", True):
        write_figures(out_dir, results)
    write_report(out_dir / "report.md", results)
    log.info("thesis reproduction written to %s in %.1f s", out_dir, timings["total"])
    return results


@hydra.main(config_path="../conf", config_name="thesis", version_base="1.3")
def main(cfg: DictConfig) -> None:
    out_dir = Path(hydra.core.hydra_config.HydraConfig.get().runtime.output_dir)
    try:
        run_thesis(OmegaConf.to_container(cfg, resolve=True), out_dir)
    except ConfigError as err:
        log.error("%s", err)
        raise SystemExit(f"config error: {err}") from None


if __name__ == "__main__":
    main()
