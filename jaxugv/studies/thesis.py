"""``python experiments/thesis.py``: the main job, every study of thesis chapter 3 (SPEC §9).

Compiled calls, as few as the shapes allow:

1. one 6-agent batch holding the formation run of 3.2.1 (ideal, master to (20, 0, pi/6)), the
   ideal / nominal / robust comparison of 3.2.2 (gamma 2, 4, 10, 25, master to (10, 0, pi/6)),
   the APF grid of 3.3 (gamma 4 and 10 x r x m) and a closed-loop critical-gamma bracket;
2. one batch with the re-formation (restart from the formed states towards (10, 0, pi/6)) and
   the gammas refining the critical-gamma bracket (both depend on call 1 only);
3. the single UGV of 3.2.1 (one agent: another shape).

Each call runs through a results store of its own (``studies/main``, ``studies/second``,
``studies/single`` in the run dir; finished chunks, trajectories included, are read back when
the job is rerun with ``hydra.run.dir=`` the same directory after an interruption). Writes
``metrics.csv`` (every study row, with a ``study`` column), ``results.npz`` (all calls merged,
``jaxugv.load``), ``report.md`` (Tables 3.1-3.12, thesis beside jaxugv, and the discussion) and
the figures into the hydra run dir. The points are selected with
:meth:`jaxugv.results.store.StudyResults.mask`.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from pathlib import Path

import hydra
import jax
import numpy as np
from omegaconf import DictConfig

import jaxugv
from jaxugv.ocp.robust import closed_loop_bracket, model_critical_gammas, refinement_gammas
from jaxugv.results import store
from jaxugv.results.axes import SPEC_COLUMNS
from jaxugv.results.store import write_csv
from jaxugv.runtime.host import run_job
from jaxugv.sim.rollout import reformation_tolerance_met, restart_params
from jaxugv.studies import config
from jaxugv.studies.build import (
    StudyBatch,
    StudyPoint,
    make_point,
    make_problem,
    point_params,
    stack_params,
)
from jaxugv.studies.config import Study, validate, validate_options
from jaxugv.studies.overrides import PARQUET_UNREAD, SHARDS_UNREAD, WORSTCASE_UNREAD, Keys
from jaxugv.studies.report import write_figures, write_report
from jaxugv.studies.run import STUDIES, prepare_host, run_study

log = logging.getLogger(__name__)


@dataclasses.dataclass
class Batch:
    """One compiled call of the job: its points, params, trajectories and labeled results."""

    points: list[StudyPoint]
    params: jaxugv.ScenarioParams
    traj: jaxugv.Trajectory
    results: store.StudyResults
    resumed_chunks: int = 0  # chunks read back from the store instead of computed

    @property
    def metrics(self) -> dict:
        return self.results.metrics

    def lane(self, study: str, **coords) -> int:
        """Index of the single point of ``study`` whose coordinates equal ``coords``."""
        hits = np.flatnonzero(self.results.mask(study=study, **coords))
        if len(hits) != 1:
            raise KeyError(f"{study} {coords}: {len(hits)} matches")
        return int(hits[0])


THESIS_GRID = {  # values the report's Tables 3.2-3.12 set beside the thesis
    "gammas": (2.0, 4.0, 10.0, 25.0),
    "apf_gammas": (10.0,),
    "apf_radii": (1.0, 2.0, 3.5),
    "apf_intensities": (5.0, 10.0, 17.5, 25.0),
}


def _validate_thesis(cfg: dict, th: dict) -> None:
    """Check the thesis keys (and the base keys the report relies on) before any compile."""
    config.one_value(
        cfg, ("scenario", "gamma", "seed"), "the thesis job takes one value (its studies set"
        " their own axes)",
    )  # fmt: skip
    config.fixed_value(cfg, "model", "thesis", "the thesis tables are for the thesis model",
                       default="thesis")  # fmt: skip
    # extensions that would change what the tables compare
    for key, want in (("formation.shape", "polygon"), ("disturbance.kind", "constant"),
                      ("w_scale", 1.0)):  # fmt: skip
        config.fixed_value(cfg, key, want, f"the thesis tables need {want!r}", default=want)
    config.fixed_value(cfg, "n_agents", 6, "the thesis tables are for 6 agents")
    for key in ("gammas", "apf_gammas", "apf_radii", "critical_scan", "apf_intensities"):
        values = config.numbers(
            f"thesis.{key}", th.get(key), positive=key != "apf_intensities", nonneg=True
        )
        missing = set(THESIS_GRID.get(key, ())) - set(values)
        if missing:
            why = f"must contain the thesis' values {sorted(missing)}"
            config.fail(f"thesis.{key}", th.get(key), why)
    for key in ("single_ref", "robust_ref"):
        config.vector(f"thesis.{key}", th.get(key), 3)
    config.integer("thesis.critical_refine", th.get("critical_refine"), minimum=1)
    config.number("thesis.reform_tol", th.get("reform_tol"), positive=True)


def _point(
    base: Study, name: str, index: int, scenario: str, gamma=math.inf, seed=None, r=None, m=None
):
    return make_point(
        index, base, name, scenario=scenario, gamma=gamma, seed=seed, apf_radius=r, apf_intensity=m
    )


def run_batch(name: str, problem, study: Study, points, params, out_dir: Path, opts) -> Batch:
    """Run one call through its results store ``out_dir/studies/name`` (resumed when
    interrupted: its finished chunks, trajectories included, are read back)."""
    stacked = stack_params(params)
    lanes = np.arange(len(points))
    batch = StudyBatch(study, problem, points, lanes, lanes, stacked, SPEC_COLUMNS)
    results, traj, run_store, _ = run_study(
        batch, out_dir / STUDIES / name, opts, metrics_only=False
    )
    if run_store.resumed:
        log.info("%s: %d of %d chunks resumed", name, len(run_store.resumed), run_store.n_chunks)
    return Batch(points, stacked, traj, results, len(run_store.resumed))


def formation_points(base: Study, th: dict) -> tuple[list, list]:
    """Call 1: formation, robust comparison, APF grid and the critical-gamma scan (6 agents)."""
    seed, points, refs = base.seed[0], [], []

    def add(ref, *args, **kw):
        points.append(_point(base, args[0], len(points), *args[1:], **kw))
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
    return points, params


def critical_bracket(batch: Batch, study_names=("robust", "critical")) -> tuple[float, float]:
    """The closed-loop critical-gamma bracket of the robust points of ``study_names``
    (:func:`jaxugv.ocp.robust.closed_loop_bracket`)."""
    res = batch.results
    robust = np.isin(res.coords["study"], study_names) & (res.coords["scenario"] == "robust")
    diverged = np.any(res.metrics["status"] == jaxugv.DIVERGED, axis=1)
    return closed_loop_bracket(res.coords["gamma"][robust], diverged[robust])


def _sub(batch: Batch, lanes: list[int]) -> Batch:
    """The sub-batch of ``lanes`` (points re-indexed from 0)."""
    take = lambda tree: jax.tree.map(lambda a: a[np.asarray(lanes)], tree)
    points = [dataclasses.replace(batch.points[i], index=k) for k, i in enumerate(lanes)]
    results = batch.results.take(np.asarray(lanes))
    return Batch(points, take(batch.params), take(batch.traj), results)


def _timed(timings: dict, key: str, fn, *args):
    """``fn(*args)``, its wall time (compile included) recorded as ``timings[key]``."""
    t0 = time.perf_counter()
    out = fn(*args)
    timings[key] = time.perf_counter() - t0
    return out


def run_thesis(cfg: dict, out_dir: Path) -> dict:
    """Run every study of chapter 3; write metrics.csv, results.npz, report.md and figures."""
    base = validate(cfg)
    th = cfg["thesis"]
    _validate_thesis(cfg, th)
    # every sample recorded: the report reads final states and times off the trajectories
    opts = dataclasses.replace(validate_options(cfg), progress=False, record_every=1)
    prepare_host(opts)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    timings = {}
    six = make_problem(base).replace(apf=base.apf)  # the APF grid's
    run = lambda *args: run_batch(*args, out_dir, opts)
    call_1 = "call 1: formation, robust, APF, critical scan"
    main = _timed(timings, call_1, run, "main", six, base, *formation_points(base, th))
    log.info("call 1: %d study points x %d agents", len(main.points), base.n_agents)
    call_2 = "call 2: re-formation and critical-gamma refinement"
    second, found = _timed(timings, call_2, _second_call, run, six, base, th, main)
    single = _timed(timings, "call 3: single UGV", _single_call, run, base, th)
    analytic = _timed(timings, "analytic critical gamma", _analytic, six.model, base, main)
    batches = {"main": main, "second": second, "single": single}
    results = dict(
        main=main,
        single=single,
        **found,
        analytic=analytic,
        timings=timings,
        study=base,
        thesis=th,
        rows=_write_results(out_dir),
        resumed={name: batch.resumed_chunks for name, batch in batches.items()},
    )
    figures = write_figures if cfg.get("plots", True) else lambda *args: None
    _timed(timings, "figures", figures, out_dir, results)
    timings["total"] = time.perf_counter() - t_start
    write_report(out_dir / "report.md", results)
    if opts.animate:
        lanes = {"formation": (main, main.lane("formation")), "reformation": (results["reform"], 0)}
        _animate(out_dir, six.model, base.Ts, lanes)
    log.info("thesis reproduction written to %s in %.1f s", out_dir, timings["total"])
    return results


def _second_call(run, six, base: Study, th: dict, main: Batch) -> tuple[Batch, dict]:
    """Call 2: the re-formation (restart from the formed states towards ``robust_ref``, SPEC
    §5) and the refinement of call 1's closed-loop critical-gamma bracket, in one batch.

    Returns the batch and ``{reform, refine, formed, critical_closed_loop}``: its sub-batches
    (``refine`` ``None`` without refinement), whether the formation had formed, and the refined
    bracket ``(lo, hi)``."""
    f_lane = main.lane("formation")
    traj_f = jax.tree.map(lambda a: a[f_lane], main.traj)
    formed = bool(reformation_tolerance_met(traj_f, th["reform_tol"]))
    if not formed:
        log.warning(
            "formation not within %g at t_stop: re-formation starts anyway", th["reform_tol"]
        )
    params_f = jax.tree.map(lambda a: a[f_lane], main.params)
    restart = restart_params(params_f, traj_f, np.asarray(th["robust_ref"], dtype=np.float64))
    points, params = [_point(base, "reformation", 0, "ideal")], [restart]
    lo, hi = critical_bracket(main)
    robust = dataclasses.replace(base, master_ref=tuple(th["robust_ref"]))
    for g in refinement_gammas(lo, hi, int(th["critical_refine"])):
        points.append(
            _point(base, "critical_refine", len(points), "robust", float(g), base.seed[0])
        )
        params.append(point_params(robust, points[-1]))
    second = run("second", six, base, points, params)
    refine = _sub(second, list(range(1, len(points)))) if len(points) > 1 else None
    if refine is not None:
        lo_r, hi_r = critical_bracket(refine, ("critical_refine",))
        lo = lo_r if np.isfinite(lo_r) else lo
        hi = hi_r if np.isfinite(hi_r) else hi
    found = dict(reform=_sub(second, [0]), refine=refine, formed=formed)
    return second, {**found, "critical_closed_loop": (lo, hi)}


def _single_call(run, base: Study, th: dict) -> Batch:
    """Call 3: the single UGV of 3.2.1 (one agent: another compiled shape)."""
    study = dataclasses.replace(base, n_agents=1, master_ref=tuple(th["single_ref"]))
    point = _point(study, "single", 0, "ideal")
    return run("single", make_problem(study), study, [point], [point_params(study, point)])


def _analytic(model, base: Study, main: Batch) -> dict:
    """Linearised critical gammas per agent and channel at the formation's reference headings."""
    theta_ref = np.asarray(main.traj.ref[main.lane("robust", scenario="ideal"), -1, :, 2])
    per_agent = [
        model_critical_gammas(model, base.Q, base.R, base.P, base.Tp, h) for h in theta_ref
    ]
    return {
        "theta": per_agent[0]["theta"],
        "xv": [g["xv"] for g in per_agent],
        "theta_ref": theta_ref,
    }


def _write_results(out_dir: Path) -> list[dict]:
    """Merge the three calls' stores into ``results.npz`` and ``metrics.csv``; their rows."""
    merged = store.merge([out_dir / STUDIES / name for name in ("main", "second", "single")])
    store.write_results(out_dir, merged)
    rows = merged.to_rows()
    write_csv(out_dir / "metrics.csv", rows, merged.columns)
    return rows


def _animate(out_dir: Path, model, ts: float, lanes: dict) -> None:
    """GIFs of the formation and the re-formation in the plane (``animate=true``)."""
    from jaxugv.viz.animation import animate_formation

    for name, (batch, lane) in lanes.items():
        p = np.asarray(model.position(batch.traj.s[lane]))
        refs = np.asarray(model.position(batch.traj.ref[lane]))
        animate_formation(p, out_dir / f"formation_{name}.gif", dt=ts, references=refs, title=name)


_OWN_AXES = "the thesis job sets its own (thesis.gammas, thesis.apf_radii, thesis.apf_intensities)"
KEYS = Keys(
    "thesis.py",
    unread={
        **dict.fromkeys(("scenario", "gamma", "apf.radius", "apf.intensity"), _OWN_AXES),
        "master_ref": "the thesis job sets thesis.single_ref and thesis.robust_ref",
        **WORSTCASE_UNREAD,
        **SHARDS_UNREAD,
        **PARQUET_UNREAD,
    },
)


@hydra.main(config_path="../conf", config_name="thesis", version_base="1.3")
def main(cfg: DictConfig) -> None:
    run_job(run_thesis, cfg, log, KEYS)
