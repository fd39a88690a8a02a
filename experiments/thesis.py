"""``python experiments/thesis.py``: the main job, every study of thesis chapter 3 (SPEC §9).

Compiled calls, as few as the shapes allow:

1. one 6-agent batch holding the formation run of 3.2.1 (ideal, master to (20, 0, pi/6)), the
   ideal / nominal / robust comparison of 3.2.2 (gamma 2, 4, 10, 25, master to (10, 0, pi/6)),
   the APF grid of 3.3 (gamma 4 and 10 x r x m) and a closed-loop critical-gamma bracket;
2. one batch with the re-formation (restart from the formed states towards (10, 0, pi/6)) and
   the gammas refining the critical-gamma bracket (both depend on call 1 only);
3. the single UGV of 3.2.1 (one agent: another shape).

Writes ``metrics.csv`` (every study row, with a ``study`` column), ``report.md`` (Tables
3.1-3.12, thesis beside jaxugv, and the discussion) and the figures into the hydra run dir.
"""

from __future__ import annotations

import dataclasses
import logging
import math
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
from experiments.build import StudyPoint, make_problem, point_params, stack_params  # noqa: E402
from experiments.config import ConfigError, Study, validate, validate_options  # noqa: E402
from experiments.report import write_figures, write_report  # noqa: E402
from experiments.results import metrics_rows, write_csv  # noqa: E402
from experiments.runtime import enable_compilation_cache, reported_errors  # noqa: E402
from jaxugv.robust import critical_gamma  # noqa: E402
from jaxugv.rollout import reformation_tolerance_met, restart_params  # noqa: E402
from jaxugv.study import run_chunked  # noqa: E402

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
        hits = [
            i
            for i, p in enumerate(self.points)
            if p.study == study and all(getattr(p, k) == v for k, v in coords.items())
        ]
        if len(hits) != 1:
            raise KeyError(f"{study} {coords}: {len(hits)} matches")
        return hits[0]


THESIS_GRID = {  # values the report's Tables 3.2-3.12 set beside the thesis
    "gammas": (2.0, 4.0, 10.0, 25.0),
    "apf_gammas": (10.0,),
    "apf_radii": (1.0, 2.0, 3.5),
    "apf_intensities": (5.0, 10.0, 17.5, 25.0),
}


def _validate_thesis(cfg: dict, th: dict) -> None:
    """Check the thesis keys (and the base keys the report relies on) before any compile."""

    def fail(key, value, why):
        raise ConfigError(f"config key '{key}' = {value!r}: {why}")

    for key in ("scenario", "gamma", "seed"):
        if isinstance(cfg.get(key), list):
            fail(key, cfg[key], "the thesis job takes one value (its studies set their own axes)")
    if cfg.get("n_agents") != 6:
        fail("n_agents", cfg.get("n_agents"), "the thesis tables are for 6 agents")
    for key in ("gammas", "apf_gammas", "apf_radii", "critical_scan", "apf_intensities"):
        values = th.get(key)
        if not isinstance(values, list) or not values:
            fail(f"thesis.{key}", values, "must be a non-empty list of numbers")
        for v in values:
            ok = isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
            if not ok or (v < 0 if key == "apf_intensities" else v <= 0):
                fail(f"thesis.{key}", v, "must be a finite number > 0 (intensities >= 0)")
        missing = set(THESIS_GRID.get(key, ())) - {float(v) for v in values}
        if missing:
            fail(f"thesis.{key}", values, f"must contain the thesis' values {sorted(missing)}")
    for key in ("single_ref", "robust_ref"):
        ref = th.get(key)
        if not isinstance(ref, list) or len(ref) != 3:
            fail(f"thesis.{key}", ref, "must be a list of 3 numbers")
        if not all(isinstance(v, int | float) and math.isfinite(v) for v in ref):
            fail(f"thesis.{key}", ref, "must be finite numbers")
    refine = th.get("critical_refine")
    if isinstance(refine, bool) or not isinstance(refine, int) or refine < 1:
        fail("thesis.critical_refine", refine, "must be an integer >= 1")
    tol = th.get("reform_tol")
    if isinstance(tol, bool) or not isinstance(tol, int | float) or not tol > 0:
        fail("thesis.reform_tol", tol, "must be a number > 0")


def _point(study_name, index, scenario, gamma=float("inf"), seed=None, r=None, m=None):
    return StudyPoint(
        index=index,
        scenario=scenario,
        gamma=gamma,
        seed=seed,
        apf_radius=r,
        apf_intensity=m,
        study=study_name,
    )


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
    params = [
        point_params(dataclasses.replace(base, master_ref=ref), p) for p, ref in zip(points, refs)
    ]
    return Batch(points, stack_params(params))


def run_batch(problem: jaxugv.Problem, batch: Batch, safety_radius: float) -> Batch:
    batch.metrics, batch.traj = run_chunked(
        problem, batch.params, metrics_only=False, safety_radius=safety_radius
    )
    return batch


def _diverged(batch: Batch, lane: int) -> bool:
    return bool(np.any(batch.metrics["status"][lane] == jaxugv.DIVERGED))


def critical_bracket(batch: Batch, study_names=("robust", "critical")) -> tuple[float, float]:
    """(largest diverged gamma below the smallest surviving one, smallest surviving gamma)."""
    lanes = [
        (p.gamma, i)
        for i, p in enumerate(batch.points)
        if p.study in study_names and p.scenario == "robust"
    ]
    survived = [g for g, i in lanes if not _diverged(batch, i)]
    hi = min(survived, default=float("nan"))
    diverged = [g for g, i in lanes if _diverged(batch, i) and not g > hi]
    return max(diverged, default=float("nan")), hi


def _select(batch: Batch, lanes: list[int]) -> Batch:
    """The sub-batch of ``lanes`` (points re-indexed from 0)."""
    take = lambda tree: jax.tree.map(lambda a: a[np.asarray(lanes)], tree)
    points = [dataclasses.replace(batch.points[i], index=k) for k, i in enumerate(lanes)]
    metrics = {k: v[np.asarray(lanes)] for k, v in batch.metrics.items()}
    return Batch(points, take(batch.params), take(batch.traj), metrics)


def run_thesis(cfg: dict, out_dir: Path) -> dict:
    """Run every study of chapter 3; write metrics.csv, report.md and the figures."""
    base = validate(cfg)
    th = cfg["thesis"]
    _validate_thesis(cfg, th)
    enable_compilation_cache(validate_options(cfg).compilation_cache)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    timings = {}
    six = make_problem(base)._replace(apf_placement=base.apf_placement)

    t0 = time.perf_counter()
    main = run_batch(six, formation_batch(base, th), base.safety_radius)
    timings["call 1: formation, robust, APF, critical scan"] = time.perf_counter() - t0
    log.info("call 1: %d study points x %d agents", len(main.points), base.n_agents)

    # Call 2: the re-formation (restart from the formed states towards robust_ref, SPEC §5)
    # and the refinement of the closed-loop critical-gamma bracket of call 1, in one batch.
    t0 = time.perf_counter()
    f_lane = main.lane("formation")
    traj_f = jax.tree.map(lambda a: a[f_lane], main.traj)
    formed = bool(reformation_tolerance_met(traj_f, th["reform_tol"]))
    if not formed:
        log.warning(
            "formation not within %g at t_stop: re-formation starts anyway", th["reform_tol"]
        )
    params_f = jax.tree.map(lambda a: a[f_lane], main.params)
    restart = restart_params(params_f, traj_f, np.asarray(th["robust_ref"], dtype=np.float64))
    points, params = [_point("reformation", 0, "ideal")], [restart]
    lo, hi = critical_bracket(main)
    if np.isfinite(lo) and np.isfinite(hi):
        robust = dataclasses.replace(base, master_ref=tuple(th["robust_ref"]))
        for g in np.linspace(lo, hi, int(th["critical_refine"]) + 2)[1:-1]:
            points.append(_point("critical_refine", len(points), "robust", float(g), base.seed[0]))
            params.append(point_params(robust, points[-1]))
    second = run_batch(six, Batch(points, stack_params(params)), base.safety_radius)
    reform = _select(second, [0])
    refine = _select(second, list(range(1, len(points)))) if len(points) > 1 else None
    if refine is not None:
        lo_r, hi_r = critical_bracket(refine, ("critical_refine",))
        lo = lo_r if np.isfinite(lo_r) else lo
        hi = hi_r if np.isfinite(hi_r) else hi
    timings["call 2: re-formation and critical-gamma refinement"] = time.perf_counter() - t0

    # Call 3: the single UGV of 3.2.1.
    t0 = time.perf_counter()
    single_study = dataclasses.replace(base, n_agents=1, master_ref=tuple(th["single_ref"]))
    single_point = _point("single", 0, "ideal")
    single = run_batch(
        make_problem(single_study),
        Batch([single_point], stack_params([point_params(single_study, single_point)])),
        base.safety_radius,
    )
    timings["call 3: single UGV"] = time.perf_counter() - t0

    # Analytic (linearised) critical gammas per agent and channel.
    t0 = time.perf_counter()
    theta_ref = np.asarray(main.traj.ref[main.lane("robust", scenario="ideal"), -1, :, 2])
    analytic = {
        "theta": critical_gamma("theta", [base.Q[2]], [base.R[1]], [base.P[2]], base.Tp),
        "xv": [
            critical_gamma(
                "xv", list(base.Q[:2]), [base.R[0]], list(base.P[:2]), base.Tp, float(th_i)
            )
            for th_i in theta_ref
        ],
        "theta_ref": theta_ref,
    }
    timings["analytic critical gamma"] = time.perf_counter() - t0

    rows = []
    for b in [main, second, single]:
        rows += metrics_rows(b.points, b.metrics)
    write_csv(out_dir / "metrics.csv", rows)
    results = dict(
        main=main,
        reform=reform,
        single=single,
        refine=refine,
        formed=formed,
        critical_closed_loop=(lo, hi),
        analytic=analytic,
        timings=timings,
        study=base,
        thesis=th,
        rows=rows,
    )
    t0 = time.perf_counter()
    if cfg.get("plots", True):
        write_figures(out_dir, results)
    timings["figures"] = time.perf_counter() - t0
    timings["total"] = time.perf_counter() - t_start
    write_report(out_dir / "report.md", results)
    log.info("thesis reproduction written to %s in %.1f s", out_dir, timings["total"])
    return results


@hydra.main(config_path="../conf", config_name="thesis", version_base="1.3")
def main(cfg: DictConfig) -> None:
    out_dir = Path(hydra.core.hydra_config.HydraConfig.get().runtime.output_dir)
    with reported_errors(log, out_dir):
        run_thesis(OmegaConf.to_container(cfg, resolve=True), out_dir)


if __name__ == "__main__":
    main()
