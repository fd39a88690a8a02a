"""``python experiments/horizon.py``: the horizon study (issue 10 item 4; SPEC §8, §10, §11).

How the prediction horizon ``Tp`` changes the controller, in four parts:

1. **critical gamma vs Tp**: the closed-loop critical gamma (bisection over batches as SPEC §3:
   a batch of gammas, the bracket, a refining batch inside it) beside the linearised values
   (:func:`jaxugv.ocp.robust.model_critical_gammas`, theta and x-v channel at every formation
   heading) and the infinite-horizon limits (``gamma > R22``; ``gamma > R11 / cos^2``), for
   (a) one UGV from a start that does not saturate the control, (b) the thesis formation with a
   bounded disturbance player (``w_bound``) and (c) the same with the unbounded player, whose
   lanes the loop flags ``saturated_game`` (SPEC §11);
2. **what the bounded game rescues**: status and failure of every gamma x Tp x player lane of
   the thesis formation, and the final offsets of both players where both converge;
3. **nominal offsets and consumption vs Tp** beside the linearised theta offset
   ``-R22 w2 / S(0)`` (:func:`theta_offset`);
4. **the unicycle's lateral residual vs Tp** (pose stabilisation, SPEC §10).

Discretisation (:func:`discretise`): ``horizon_steps = Tp / rk4_step`` (5 ms steps) and the
fewest segments not longer than ``segment_max`` that divide it (M = 1 at Tp = 0.1, the thesis;
10 at Tp = 1). ``horizon_steps`` and ``segments`` are static, so each distinct pair is one
compiled :class:`jaxugv.Problem` and the Tp values are grouped by it (:func:`grids`); with
``share_problem`` a part runs every Tp in one Problem with the longest Tp's steps (shorter
horizons get finer steps and shorter segments, never coarser).

Compiled calls, each through a results store of its own in ``studies/<call>`` of the run dir
(a rerun there reads the finished chunks back, as the thesis job does), per grid: the formation
batch (nominal, then both players x ``formation.gammas``), its refining batch (one chunk of
gammas inside the finite brackets of both players), the single-UGV batch (``gamma_factors`` x
the linearised critical gamma at its heading) and its refining batch; and the unicycle batch.
The refining batch fills exactly one chunk so that it reuses the first batch's compiled shape.
Tracing and compiling a Problem costs one core about as long as running it does, so
the (grid, part) tasks run on ``horizon.workers`` threads, costliest first: one traces (Python,
holding the GIL) while another's compiled call runs (XLA, every device, without the GIL). Lanes
are independent, so results do not depend on it; the tasks' results are assembled in report
order.
Writes ``horizon_report.md`` (its prose in ``templates/horizon_*.md``), ``horizon.csv`` (one row
per lane and agent: part, call, player, Tp, horizon_steps, segments, then the ``metrics.csv``
columns) and ``horizon_*.png``.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from concurrent.futures import ThreadPoolExecutor
from functools import partial
from pathlib import Path

import hydra
import jax.numpy as jnp
import numpy as np
from omegaconf import DictConfig

import jaxugv
from jaxugv.formation.shapes import formation_references
from jaxugv.models.model import get_model
from jaxugv.ocp.options import fewest_segments
from jaxugv.ocp.robust import (
    channel_matrices,
    closed_loop_bracket,
    model_critical_gammas,
    refinement_gammas,
    riccati_value,
)
from jaxugv.results import store
from jaxugv.results.axes import SPEC_COLUMNS
from jaxugv.runtime.chunks import device_count
from jaxugv.runtime.host import run_job
from jaxugv.studies import config
from jaxugv.studies.build import (
    StudyBatch,
    make_point,
    make_problem,
    point_params,
    stack_params,
)
from jaxugv.studies.config import Study, validate, validate_options
from jaxugv.studies.overrides import PARQUET_UNREAD, SHARDS_UNREAD, WORSTCASE_UNREAD, Keys
from jaxugv.studies.report import figure_list, markdown_table, render_template
from jaxugv.studies.run import STUDIES, prepare_host, run_study

log = logging.getLogger(__name__)
COLUMNS = SPEC_COLUMNS + ("Tp",)  # coordinate columns of every call
PLAYERS = ("unbounded", "bounded")
LEADING = ("part", "call", "player", "Tp", "horizon_steps", "segments")  # horizon.csv


# ------------------------------------------------------------------ discretisation
@dataclasses.dataclass(frozen=True)
class Grid:
    """One compiled discretisation: ``horizon_steps`` RK4 steps in ``segments`` segments, for
    the horizons ``tps``."""

    horizon_steps: int
    segments: int
    tps: tuple[float, ...]

    @property
    def name(self) -> str:
        return f"H{self.horizon_steps}_M{self.segments}"


def discretise(tp: float, rk4_step: float, segment_max: float) -> tuple[int, int]:
    """``(horizon_steps, segments)`` of horizon ``tp``: steps of ``rk4_step`` (``tp`` must be a
    multiple of it) and the fewest segments of at most ``segment_max`` that divide the steps."""
    steps = config.multiple_of("horizon.Tp", tp, rk4_step, "horizon.rk4_step")
    return steps, fewest_segments(tp, steps, segment_max)


def grids(tps, rk4_step: float, segment_max: float, *, share: bool = False) -> list[Grid]:
    """The Tp values grouped by their ``(horizon_steps, segments)`` (in order of first Tp);
    ``share``: one grid for all, discretised as the longest Tp (finer steps for the others)."""
    tps = tuple(float(t) for t in tps)
    if share:
        return [Grid(*discretise(max(tps), rk4_step, segment_max), tps)]
    groups: dict[tuple[int, int], list[float]] = {}
    for tp in tps:
        groups.setdefault(discretise(tp, rk4_step, segment_max), []).append(tp)
    return [Grid(h, m, tuple(t)) for (h, m), t in groups.items()]


# ------------------------------------------------------------------ analytic values
def formation_headings(model, master_ref, n_agents: int, radius: float) -> np.ndarray:
    """Reference headings ``[N]`` of the formation formed around the master at ``master_ref``
    (the x-v channel's input gain is ``cos`` of them, SPEC §11)."""
    ref = jnp.asarray(master_ref, dtype=jnp.float64)
    refs = formation_references(jnp.tile(ref, (n_agents, 1)), ref, jnp.float64(radius), model)
    return np.asarray(refs)[:, model.heading]


def linearised_gammas(model, study: Study, tps, headings) -> dict:
    """Linearised critical gammas: ``{"theta": {Tp: g}, "xv": {Tp: [g per heading]}}`` and the
    infinite-horizon limits ``theta_inf = R22``, ``xv_inf = R11 / cos^2(heading)``."""
    theta, xv = {}, {}
    for tp in tps:
        per = [_critical(model, study, tp, h) for h in headings]
        theta[tp] = per[0]["theta"]
        xv[tp] = [g["xv"] for g in per]
    cos2 = np.cos(np.asarray(headings, dtype=np.float64)) ** 2
    return {
        "theta": theta,
        "xv": xv,
        "theta_inf": float(study.R[1]),
        "xv_inf": (study.R[0] / cos2).tolist(),
    }


def _critical(model, study: Study, tp: float, heading: float) -> dict:
    """:func:`jaxugv.ocp.robust.model_critical_gammas` (a Riccati flow per call), once per
    value."""
    key = (model.name, study.Q, study.R, study.P, float(tp), round(float(heading), 12))
    if key not in _CRITICAL:
        _CRITICAL[key] = model_critical_gammas(model, study.Q, study.R, study.P, tp, heading)
    return _CRITICAL[key]


_CRITICAL: dict[tuple, dict] = {}


def theta_offset(Q, R, P, w2: float, tp: float) -> tuple[float, float]:
    """``(S(0), -R22 w2 / S(0))``: the linearised nominal steady theta offset (SPEC §8, §11),
    ``S(0)`` of ``-Sdot = Q33 - S^2 / R22``, ``S(Tp) = P33``
    (:func:`jaxugv.ocp.robust.riccati_value`,
    theta channel, ``gamma = inf``)."""
    A, B, D = channel_matrices("theta")
    S = float(riccati_value(A, B, D, [Q[2]], [R[1]], [P[2]], math.inf, tp)[0, 0])
    return S, -R[1] * w2 / S


# ------------------------------------------------------------------ compiled calls
@dataclasses.dataclass
class Call:
    """One compiled call: its grid, its points' results and how it ran."""

    name: str
    part: str
    grid: Grid
    results: store.StudyResults
    params: jaxugv.ScenarioParams
    wall: float
    n_chunks: int
    resumed: int

    def lanes(self, **where) -> np.ndarray:
        return np.flatnonzero(self.results.mask(**where))

    def diverged(self) -> np.ndarray:
        return np.any(self.results.metrics["status"] == jaxugv.DIVERGED, axis=1)


def run_call(name, part, study, grid, points, params, out_dir: Path, opts) -> Call:
    """Run ``points`` (their ``params``) as one compiled call through ``studies/name``."""
    solver = study.solver.replace(horizon_steps=grid.horizon_steps, segments=grid.segments)
    study = dataclasses.replace(study, solver=solver).with_axis("Tp", grid.tps[:1])
    # the points carry their own Tp
    problem = make_problem(study)
    lanes = np.arange(len(points))
    batch = StudyBatch(study, problem, points, lanes, lanes, stack_params(params), COLUMNS)
    results, _, run_store, wall = run_study(
        batch, out_dir / STUDIES / name, opts, metrics_only=True
    )
    resumed = len(run_store.resumed)
    log.info(
        "%s: %d lanes x %d agents, %s (Tp %s) in %.1f s (%d of %d chunks resumed)",
        name,
        len(points),
        study.n_agents,
        grid.name,
        ", ".join(f"{t:g}" for t in grid.tps),
        wall,
        resumed,
        run_store.n_chunks,
    )
    return Call(name, part, grid, results, batch.params, wall, run_store.n_chunks, resumed)


def _chunk(size: int, opts) -> int:
    """Lanes per chunk as the store plans it (a multiple of the device count)."""
    n_devices = device_count(opts.devices)
    return -(-size // n_devices) * n_devices


def _lanes_of(calls: list[Call], tp: float, player: str) -> tuple[np.ndarray, np.ndarray]:
    """``(gammas, diverged)`` of ``player``'s robust lanes at ``tp`` over ``calls``."""
    gammas, diverged = [], []
    for call in calls:
        lanes = call.lanes(study=player, Tp=tp, scenario="robust")
        gammas += call.results.coords["gamma"][lanes].tolist()
        diverged += call.diverged()[lanes].tolist()
    return np.asarray(gammas, dtype=np.float64), np.asarray(diverged, dtype=bool)


def bracket(calls: list[Call], tp: float, player: str) -> tuple[float, float]:
    """Closed-loop critical-gamma bracket of ``player``'s robust lanes at ``tp`` over
    ``calls`` (:func:`jaxugv.ocp.robust.closed_loop_bracket`)."""
    return closed_loop_bracket(*_lanes_of(calls, tp, player))


def diverged_above(calls: list[Call], tp: float, player: str) -> list[float]:
    """Gammas above the bracket's surviving side whose lanes diverged all the same."""
    gammas, diverged = _lanes_of(calls, tp, player)
    hi = closed_loop_bracket(gammas, diverged)[1]
    return sorted(gammas[diverged & (gammas > hi)].tolist()) if np.isfinite(hi) else []


def _refine_split(brackets: dict, n: int) -> dict:
    """``{key: gammas}``: ``n`` gammas shared evenly by the brackets with both sides finite."""
    finite = [k for k, (lo, hi) in brackets.items() if np.isfinite(lo) and np.isfinite(hi)]
    out, left = {}, n
    for i, key in enumerate(finite):
        share = left // (len(finite) - i)
        out[key] = refinement_gammas(*brackets[key], share)
        left -= share
    return out


def run_formation(base: Study, hz: dict, grid: Grid, out_dir: Path, opts) -> list[Call]:
    """The formation batch of ``grid`` and its refining batch (parts 1b, 1c, 2, 3)."""
    fm = hz["formation"]
    study = dataclasses.replace(base, master_ref=tuple(fm["master_ref"]), t_stop=fm["t_stop"])
    bounded = dataclasses.replace(study, w_bound=tuple(fm["w_bound"]))
    unbounded = dataclasses.replace(study, w_bound=None)
    seed = base.seed[0]
    chunk = _chunk(fm["chunk_size"], opts)
    run_opts = dataclasses.replace(opts, chunk_size=chunk)
    points, params = [], []

    def add(player, owner: Study, tp: float, **coords):
        point = make_point(len(points), study, player, Tp=tp, seed=seed, **coords)
        points.append(point)
        params.append(point_params(owner, point))

    for tp in grid.tps:
        add("nominal", unbounded, tp, scenario="nominal")
        for g in fm["gammas"]:
            add("bounded", bounded, tp, scenario="robust", gamma=float(g))
    for tp in grid.tps:  # the unbounded lanes last, together: at long Tp they all fail early,
        for g in fm["gammas"]:  # and a chunk costs as much as its longest-running lane
            add("unbounded", unbounded, tp, scenario="robust", gamma=float(g))
    first = run_call(f"formation_{grid.name}", "formation", study, grid, points, params,
                     out_dir, run_opts)  # fmt: skip

    # refining batch: one chunk of gammas inside every finite bracket (player, Tp)
    brackets = {(p, tp): bracket([first], tp, p) for p in PLAYERS for tp in grid.tps}
    points, params = [], []
    for (player, tp), gammas in _refine_split(brackets, chunk).items():
        owner = bounded if player == "bounded" else unbounded
        for g in gammas:
            add(player, owner, tp, scenario="robust", gamma=float(g))
    if not points:
        return [first]
    refine = run_call(f"formation_{grid.name}_refine", "formation", study, grid, points,
                      params, out_dir, run_opts)  # fmt: skip
    return [first, refine]


def run_single(base: Study, hz: dict, grid: Grid, linear: dict, out_dir: Path, opts):
    """The single-UGV batch of ``grid`` (gammas: ``gamma_factors`` x the larger linearised
    critical gamma at its reference heading) and its refining batch (part 1a)."""
    sg = hz["single"]
    study = dataclasses.replace(
        base, n_agents=1, master_ref=tuple(sg["master_ref"]), t_stop=sg["t_stop"], w_bound=None
    )
    s0 = np.asarray([sg["s0"]], dtype=np.float64)
    chunk = _chunk(sg["chunk_size"], opts)
    run_opts = dataclasses.replace(opts, chunk_size=chunk)
    points, params = [], []

    def add(tp, g):
        point = make_point(
            len(points), study, "single", scenario="robust", gamma=float(g), seed=base.seed[0],
            Tp=tp,
        )  # fmt: skip
        points.append(point)
        params.append(point_params(study, point, s0=s0))

    for tp in grid.tps:
        for factor in sg["gamma_factors"]:
            add(tp, factor * linear["single"][tp])
    first = run_call(f"single_{grid.name}", "single", study, grid, points, params, out_dir,
                     run_opts)  # fmt: skip
    brackets = {tp: bracket([first], tp, "single") for tp in grid.tps}
    points, params = [], []
    for tp, gammas in _refine_split(brackets, chunk).items():
        for g in gammas:
            add(tp, g)
    if not points:
        return [first]
    refine = run_call(f"single_{grid.name}_refine", "single", study, grid, points, params,
                      out_dir, run_opts)  # fmt: skip
    return [first, refine]


def unicycle_study(cfg: dict, hz: dict) -> Study:
    """The unicycle's study: one vehicle, the model's own weights, reference and start."""
    un = hz["unicycle"]
    ucfg = {
        **cfg,
        "model": "unicycle",
        "n_agents": 1,
        "t_stop": un["t_stop"],
        "Q": None,
        "R": None,
        "P": None,
        "master_ref": None,
        "w_bound": None,
        "scenario": "ideal",
    }
    return validate(ucfg)


def run_unicycle(study: Study, hz: dict, grid: Grid, out_dir: Path, opts) -> list[Call]:
    """Ideal pose stabilisation of one unicycle at every Tp of ``grid`` (part 4)."""
    chunk = _chunk(hz["unicycle"]["chunk_size"], opts)
    points = [
        make_point(i, study, "unicycle", scenario="ideal", Tp=tp) for i, tp in enumerate(grid.tps)
    ]
    params = [point_params(study, p) for p in points]
    call = run_call(f"unicycle_{grid.name}", "unicycle", study, grid, points, params, out_dir,
                    dataclasses.replace(opts, chunk_size=chunk))  # fmt: skip
    return [call]


# ------------------------------------------------------------------ config
def _numbers(key, values, length=None, positive=True) -> list[float]:
    """``horizon.<key>``: a non-empty list of finite numbers (``> 0`` unless ``positive`` is
    off)."""
    return config.numbers(f"horizon.{key}", values, length=length, positive=positive)


def _positive(key, value) -> float:
    return config.number(f"horizon.{key}", value, positive=True)


def _count(key, value) -> int:
    return config.integer(f"horizon.{key}", value, minimum=1)


def _validate_horizon(cfg: dict, hz) -> dict:
    """Check the ``horizon`` keys before anything is compiled; return them with defaults."""
    if not isinstance(hz, dict):
        config.fail("horizon", hz, "must be a mapping (conf/horizon.yaml)")
    why = (
        "the horizon study is for the thesis model (its unicycle part selects the unicycle itself)"
    )
    config.fixed_value(cfg, "model", "thesis", why, default="thesis")
    why = "the horizon study sets its own axes (horizon.Tp, horizon.formation.gammas, ...)"
    config.one_value(cfg, ("scenario", "gamma", "seed", "Tp"), why)
    out = {"Tp": sorted(set(_numbers("Tp", hz.get("Tp"))))}
    out["workers"] = _count("workers", hz.get("workers", 2))
    for key in ("rk4_step", "segment_max"):
        out[key] = _positive(key, hz.get(key))
    for part in ("formation", "single", "unicycle"):
        out[part] = _part_keys(part, hz.get(part), out["Tp"])
    for tp in set(out["Tp"]) | set(out["single"]["Tp"]) | set(out["unicycle"]["Tp"]):
        discretise(tp, out["rk4_step"], out["segment_max"])
    config.fixed_value(cfg, "n_agents", 6, "the formation parts are the thesis' 6 agents")
    return out


def _part_keys(part: str, sub, tps: list[float]) -> dict:
    """The keys of ``horizon.<part>`` checked, with defaults (``tps``: ``horizon.Tp``)."""
    if not isinstance(sub, dict):
        config.fail(f"horizon.{part}", sub, "must be a mapping")
    out = dict(sub)
    out["t_stop"] = _positive(f"{part}.t_stop", sub.get("t_stop"))
    out["chunk_size"] = _count(f"{part}.chunk_size", sub.get("chunk_size"))
    out["share_problem"] = config.flag(sub, "share_problem", False, f"horizon.{part}.share_problem")
    if part == "formation":
        out["master_ref"] = _numbers(f"{part}.master_ref", sub.get("master_ref"), 3, positive=False)
        out["gammas"] = sorted(set(_numbers(f"{part}.gammas", sub.get("gammas"))))
        out["w_bound"] = _numbers(f"{part}.w_bound", sub.get("w_bound"), 2)
        return out
    if part == "single":
        out["master_ref"] = _numbers(f"{part}.master_ref", sub.get("master_ref"), 3, positive=False)
        out["s0"] = _numbers(f"{part}.s0", sub.get("s0"), 3, positive=False)
        factors = _numbers(f"{part}.gamma_factors", sub.get("gamma_factors"))
        out["gamma_factors"] = sorted(set(factors))
    given = sub.get("Tp")  # null: horizon.Tp; []: part off
    if given is None:
        out["Tp"] = tps
    elif isinstance(given, list | tuple) and not given:
        out["Tp"] = []
    else:
        out["Tp"] = sorted(set(_numbers(f"{part}.Tp", given)))
    return out


# ------------------------------------------------------------------ the study
def run_horizon(cfg: dict, out_dir: Path) -> dict:
    """Run the horizon study; write ``horizon_report.md``, ``horizon.csv`` and the figures."""
    base = validate(cfg)
    hz = _validate_horizon(cfg, cfg.get("horizon"))
    ustudy = unicycle_study(cfg, hz)
    opts = validate_options(cfg)
    prepare_host(opts)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    timings: dict[str, float] = {}
    calls, linear = _run_calls(base, hz, ustudy, out_dir, opts, timings)
    for call in calls:
        timings[f"call {call.name}"] = call.wall
    rows = tidy_rows(calls)
    columns = list(LEADING) + [c for c in _all_columns(calls) if c not in LEADING]
    tidy = [{c: r.get(c, "") for c in columns} for r in rows]
    store.write_csv(out_dir / "horizon.csv", tidy, columns)
    res = dict(
        calls=calls,
        summary=summary_of(calls, base, hz, linear),
        linear=linear,
        study=base,
        unicycle_study=ustudy,
        horizon=hz,
        timings=timings,
        rows=rows,
        resumed={c.name: c.resumed for c in calls},
    )
    t0 = time.perf_counter()
    if opts.plots:
        write_figures(out_dir, res)
    timings["figures"] = time.perf_counter() - t0
    timings["total"] = time.perf_counter() - t_start
    write_report(out_dir / "horizon_report.md", res)
    log.info("horizon study written to %s in %.1f s", out_dir, timings["total"])
    return res


def _linearised(base: Study, hz: dict, timings: dict) -> dict:
    """:func:`linearised_gammas` at the formation's headings, ``"single"``: the larger channel
    at the single UGV's heading per Tp, and ``"headings"``."""
    t0 = time.perf_counter()
    model = get_model(base.model)
    heads = formation_headings(
        model, hz["formation"]["master_ref"], base.n_agents, base.formation_radius
    )
    linear = linearised_gammas(model, base, hz["Tp"], heads)
    heading = hz["single"]["master_ref"][model.heading]
    linear["single"] = {
        tp: max(_critical(model, base, tp, heading).values()) for tp in hz["single"]["Tp"]
    }
    linear["headings"] = heads.tolist()
    timings["linearised critical gammas"] = time.perf_counter() - t0
    return linear


def _run_calls(base: Study, hz: dict, ustudy: Study, out_dir: Path, opts, timings: dict):
    """Every (grid, part) task on ``horizon.workers`` threads, costliest first; ``(calls in
    report order, linearised gammas)``. While one worker's call runs (XLA, every device), another
    traces and compiles the next grid's (Python, one core)."""
    pool = ThreadPoolExecutor(max_workers=hz["workers"], thread_name_prefix="horizon")
    try:
        linear_done = pool.submit(_linearised, base, hz, timings)
        tasks = _tasks(base, hz, ustudy, out_dir, opts, lambda: linear_done.result())
        cost = lambda i: -tasks[i][0] * tasks[i][1].horizon_steps * len(tasks[i][1].tps)
        futures = {i: pool.submit(tasks[i][2]) for i in sorted(range(len(tasks)), key=cost)}
        calls = [call for i in range(len(tasks)) for call in futures[i].result()]
        return calls, linear_done.result()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _tasks(base: Study, hz: dict, ustudy: Study, out_dir: Path, opts, linear) -> list[tuple]:
    """``(cost estimate, grid, task)`` per part and grid, in report order (``linear()``: the
    linearised gammas, which the single-UGV part waits for)."""
    step, seg = hz["rk4_step"], hz["segment_max"]
    part_grids = lambda part, tps: grids(tps, step, seg, share=hz[part]["share_problem"])
    single = lambda g: run_single(base, hz, g, linear(), out_dir, opts)
    fm, sg, un = hz["formation"], hz["single"], hz["unicycle"]
    return [
        *((6 * fm["t_stop"], g, partial(run_formation, base, hz, g, out_dir, opts))
          for g in part_grids("formation", hz["Tp"])),
        *((sg["t_stop"], g, partial(single, g))
          for g in (part_grids("single", sg["Tp"]) if sg["Tp"] else [])),
        *((un["t_stop"], g, partial(run_unicycle, ustudy, hz, g, out_dir, opts))
          for g in (part_grids("unicycle", un["Tp"]) if un["Tp"] else [])),
    ]  # fmt: skip


def tidy_rows(calls: list[Call]) -> list[dict]:
    """``horizon.csv``: one row per lane and agent, the call's identity first."""
    rows = []
    for call in calls:
        for row in call.results.to_rows():
            player = row.pop("study")
            rows.append(
                {
                    "part": call.part,
                    "call": call.name,
                    "player": player,
                    "Tp": row.pop("Tp"),
                    "horizon_steps": call.grid.horizon_steps,
                    "segments": call.grid.segments,
                    **row,
                }
            )
    return rows


def _all_columns(calls: list[Call]) -> list[str]:
    seen: dict[str, None] = {}
    for call in calls:
        for c in call.results.columns:
            if c not in ("study", "Tp"):
                seen.setdefault(c, None)
    return list(seen)


# ------------------------------------------------------------------ derived numbers
def _mean(call: Call, lane: int, metric: str) -> float:
    return float(np.mean(call.results.metrics[metric][lane]))


def _lane_status(call: Call, lane: int) -> tuple[str, str]:
    """``(status, failure)`` names of a lane (worst over agents; failure is per scenario)."""
    m = call.results.metrics
    status = jaxugv.STATUS_NAMES[int(np.max(m["status"][lane]))]
    return status, jaxugv.FAILURE_NAMES[int(m["failure"][lane, 0])]


def summary_of(calls: list[Call], base: Study, hz: dict, linear: dict) -> dict:
    """Every number of the report, derived from the calls' results."""
    by_part = {p: [c for c in calls if c.part == p] for p in ("formation", "single", "unicycle")}
    fm = by_part["formation"]
    out = {"brackets": {}, "lanes": {}, "nominal": {}, "unicycle": {}, "grid": {}}
    for call in calls:
        for tp in call.grid.tps:
            out["grid"].setdefault((call.part, tp), (call.grid.horizon_steps, call.grid.segments))
    for tp in hz["Tp"]:  # (lo, hi, diverged gammas above hi); (nan, nan, []): not run
        for player, part in (("single", "single"), *((p, "formation") for p in PLAYERS)):
            done = by_part[part]
            out["brackets"][(player, tp)] = (
                *bracket(done, tp, player),
                diverged_above(done, tp, player),
            )
    # every formation lane: (Tp, player, gamma) -> its status, failure and offsets
    for call in fm:
        res = call.results
        for lane in range(res.n_points):
            player = str(res.coords["study"][lane])
            tp, gamma = float(res.coords["Tp"][lane]), float(res.coords["gamma"][lane])
            status, failure = _lane_status(call, lane)
            entry = {
                "status": status,
                "failure": failure,
                "failed_agent": int(res.metrics["failed_agent"][lane, 0]),
                "failed_at": float(res.metrics["failed_at"][lane, 0]),
                "err_x": _mean(call, lane, "err_x"),
                "err_theta": _mean(call, lane, "err_theta"),
                "first_batch": not call.name.endswith("_refine"),
            }
            if player == "nominal":
                w2 = float(np.asarray(call.params.w[lane]).reshape(-1, 2)[0, 1])
                S, analytic = theta_offset(base.Q, base.R, base.P, w2, tp)
                m = res.metrics
                out["nominal"][tp] = {
                    **entry,
                    "w2": w2,
                    "S0": S,
                    "analytic": analytic,
                    "err_theta_agents": m["err_theta"][lane].tolist(),
                    "err_x_agents": m["err_x"][lane].tolist(),
                    "err_v_max": float(np.max(np.abs(m["err_v"][lane]))),
                    "consumption": m["consumption"][lane].tolist(),
                }
            else:
                out["lanes"][(tp, player, gamma)] = entry
    for call in by_part["unicycle"]:
        res = call.results
        for lane in range(res.n_points):
            tp = float(res.coords["Tp"][lane])
            out["unicycle"][tp] = {
                "status": _lane_status(call, lane)[0],
                **{k: float(res.metrics[k][lane, 0]) for k in res.metrics if k.startswith("err_")},
                "consumption": float(res.metrics["consumption"][lane, 0]),
                "grid": (call.grid.horizon_steps, call.grid.segments),
            }
    return out


# ------------------------------------------------------------------ report
def _fmt_bracket(lo: float, hi: float, above=()) -> str:
    """A closed-loop bracket as text: ``(lo, hi]`` or the side that is missing; ``above``:
    gammas above ``hi`` that diverged all the same (the bisection assumes they do not)."""
    if np.isfinite(lo) and np.isfinite(hi):
        text = f"({lo:.2f}, {hi:.2f}]"
    elif np.isfinite(hi):
        text = f"<= {hi:.2f} (none diverged below)"
    elif np.isfinite(lo):
        text = f"> {lo:.2f} (all diverged)"
    else:
        text = "not run"
    if len(above):
        text += "; diverged above it: " + ", ".join(f"{g:.2f}" for g in above)
    return text


def _short(status: str, failure: str) -> str:
    names = {"converged": "conv", "not_converged": "not_conv"}
    return names.get(status, f"div: {failure}")


def _ref(values) -> tuple:
    return tuple(round(v, 3) for v in values)


def _tp_gammas(pairs) -> str:
    return ", ".join(f"Tp {tp:g} gamma {g:g}" for tp, g in pairs)


def write_report(path: Path, res: dict) -> None:
    """Write ``horizon_report.md`` for the results ``res`` of :func:`run_horizon`."""
    study, hz, summ = res["study"], res["horizon"], res["summary"]
    grid = lambda tp: summ["grid"][("formation", tp)]
    text = render_template(
        "horizon_report.md",
        Q=study.Q,
        R=study.R,
        P=study.P,
        u_max=study.u_max,
        Ts=study.Ts,
        seed=study.seed[0],
        method=study.solver.method,
        tol=f"{study.solver.tol:g}",
        rk4_step_ms=f"{hz['rk4_step'] * 1e3:g}",
        segment_max=f"{hz['segment_max']:g}",
        grids=", ".join(
            f"Tp = {tp:g}: {grid(tp)[0]} steps / {grid(tp)[1]} segments" for tp in hz["Tp"]
        ),
        **{f"t_{part}": f"{hz[part]['t_stop']:g}" for part in ("formation", "single", "unicycle")},
        timings="; ".join(f"{k}: {v:.1f} s" for k, v in res["timings"].items()),
        resumed=", ".join(f"{k}: {v}" for k, v in res["resumed"].items()),
        part_critical=_part_critical(res),
        part_bounded=_part_bounded(res),
        part_offsets=_part_offsets(res),
        part_unicycle=_part_unicycle(res),
        figures=figure_list(path.parent, "horizon_*.png"),
    )
    path.write_text(text + "\n")


def _part_critical(res: dict) -> str:
    study, hz, lin = res["study"], res["horizon"], res["linear"]
    fm, sg = hz["formation"], hz["single"]
    heads = " / ".join(f"{h:.3f}" for h in lin["headings"])
    header = [
        "Tp",
        "linearised theta",
        f"linearised x-v by heading ({heads})",
        "linearised, single UGV",
        "(a) single UGV, closed loop",
        "(b) formation, bounded player",
        "(c) formation, unbounded player",
    ]
    return render_template(
        "horizon_critical.md",
        headings=heads,
        formation_ref=_ref(fm["master_ref"]),
        single_heading=f"{sg['master_ref'][2]:.3f}",
        single_s0=tuple(sg["s0"]),
        single_ref=_ref(sg["master_ref"]),
        gamma_factors=", ".join(f"{f:g}" for f in sg["gamma_factors"]),
        seed=study.seed[0],
        w_bound=fm["w_bound"],
        gammas=", ".join(f"{g:g}" for g in fm["gammas"]),
        table=markdown_table(header, _critical_rows(res)),
        flagged="; ".join(_flagged(res["summary"], tp) for tp in hz["Tp"]),
        **_critical_findings(res),
    )


def _critical_rows(res: dict) -> list[list[str]]:
    """Table of part 1: linearised and closed-loop critical gammas per Tp, then Tp = inf."""
    study, summ, lin = res["study"], res["summary"], res["linear"]
    brackets = summ["brackets"]
    rows = [
        [
            f"{tp:g}",
            f"{lin['theta'][tp]:.2f}",
            " / ".join(f"{g:.2f}" for g in lin["xv"][tp]),
            f"{lin['single'][tp]:.2f}" if tp in lin["single"] else "",
            *(_fmt_bracket(*brackets[(p, tp)]) for p in ("single", "bounded", "unbounded")),
        ]
        for tp in res["horizon"]["Tp"]
    ]
    heading = res["horizon"]["single"]["master_ref"][2]
    single_inf = max(lin["theta_inf"], study.R[0] / math.cos(heading) ** 2)
    inf = ["inf", f"{lin['theta_inf']:.2f}", " / ".join(f"{g:.2f}" for g in lin["xv_inf"])]
    return rows + [inf + [f"{single_inf:.2f}", "", "", ""]]


def _flagged(summ: dict, tp: float) -> str:
    """Part 1c at ``tp``: which unbounded lanes the loop flagged ``saturated_game``, and why
    the others diverged."""
    lanes = sorted((g, e) for (t, p, g), e in summ["lanes"].items() if t == tp and p == "unbounded")
    flagged = [(g, e) for g, e in lanes if e["failure"] == "saturated_game"]
    other = [
        (g, e) for g, e in lanes if e["status"] == "diverged" and e["failure"] != "saturated_game"
    ]
    if not flagged and not other:
        return f"Tp = {tp:g}: none of {len(lanes)} diverged"
    text = f"Tp = {tp:g}: {len(flagged)} of {len(lanes)} flagged saturated_game"
    if flagged:
        when = (f"{g:g} at {e['failed_at']:.2f} s, agent {e['failed_agent']}" for g, e in flagged)
        text += " (gamma " + ", ".join(when) + ")"
    if other:
        text += "; other failures: " + ", ".join(f"gamma {g:g} {e['failure']}" for g, e in other)
    return text


def _where(value: float, lo: float, hi: float) -> str:
    """Where a linearised value lies against a closed-loop bracket ``(lo, hi]``."""
    if np.isfinite(hi) and value > hi:
        return "above the bracket"
    if np.isfinite(lo) and value <= lo:
        return "below the bracket"
    return "inside the bracket" if np.isfinite(lo) and np.isfinite(hi) else "below hi"


def _critical_findings(res: dict) -> dict:
    """The findings of part 1: trends of the linearised values, the closed loop against them."""
    summ, lin, tps = res["summary"], res["linear"], res["horizon"]["Tp"]
    brackets = summ["brackets"]
    ratios = [
        f"{tp:g}: {brackets[('single', tp)][1] / lin['single'][tp]:.2f}"
        for tp in lin["single"]
        if np.isfinite(brackets[("single", tp)][1])
    ]
    all_diverged = [
        tp
        for tp in tps
        if np.isnan(brackets[("unbounded", tp)][1]) and np.isfinite(brackets[("unbounded", tp)][0])
    ]
    bounded = [
        f"Tp = {tp:g}: {_fmt_bracket(*brackets[('bounded', tp)][:2])}, linearised "
        f"{max(lin['xv'][tp]):.2f} {_where(max(lin['xv'][tp]), *brackets[('bounded', tp)][:2])}"
        for tp in tps
    ]
    return dict(
        theta_first=f"{lin['theta'][tps[0]]:.2f}",
        theta_last=f"{lin['theta'][tps[-1]]:.2f}",
        xv_first=f"{max(lin['xv'][tps[0]]):.2f}",
        xv_last=f"{max(lin['xv'][tps[-1]]):.2f}",
        theta_inf=f"{lin['theta_inf']:.0f}",
        xv_inf=f"{max(lin['xv_inf']):.2f}",
        ratios=", ".join(ratios) or "none",
        all_diverged=", ".join(f"{t:g}" for t in all_diverged) or "none",
        bounded="; ".join(bounded),
    )


def _part_bounded(res: dict) -> str:
    summ, hz = res["summary"], res["horizon"]
    tps, gammas, lanes = hz["Tp"], hz["formation"]["gammas"], summ["lanes"]
    pairs = [(tp, g) for tp in tps for g in gammas]
    survives = {
        (tp, g, p): lanes[(tp, p, g)]["status"] != "diverged" for tp, g in pairs for p in PLAYERS
    }
    outcome = lambda unbounded, bounded: [  # the (Tp, gamma) where each player survives or not
        (tp, g) for tp, g in pairs if survives[(tp, g, "unbounded")] == unbounded
        and survives[(tp, g, "bounded")] == bounded
    ]  # fmt: skip
    rescued, lost, both = outcome(False, True), outcome(True, False), outcome(True, True)
    in_brackets = lambda found: " (" + _tp_gammas(found) + ")" if found else ""
    return render_template(
        "horizon_bounded.md",
        seed=res["study"].seed[0],
        master_ref=_ref(hz["formation"]["master_ref"]),
        w_bound=hz["formation"]["w_bound"],
        status_table=_status_table(tps, gammas, lanes),
        n_diverged=sum(not survives[(tp, g, "unbounded")] for tp, g in pairs),
        n_lanes=len(pairs),
        n_rescued=len(rescued),
        rescued=in_brackets(rescued),
        n_lost=len(lost),
        lost=in_brackets(lost),
        offsets=_both_survive(both, lanes, summ["nominal"]),
    )


def _status_table(tps, gammas, lanes: dict) -> str:
    """Status (failure cause) of every gamma x Tp lane of both players."""
    header = ["gamma"] + [f"Tp = {tp:g} unbounded / bounded" for tp in tps]
    short = lambda tp, g: " / ".join(
        _short(lanes[(tp, p, g)]["status"], lanes[(tp, p, g)]["failure"]) for p in PLAYERS
    )
    rows = [[f"{g:g}"] + [short(tp, g) for tp in tps] for g in gammas]
    return markdown_table(header, rows)


def _both_survive(both: list, lanes: dict, nominal: dict) -> str:
    """The offsets of both players (and plain NMPC's) where both survive, and how they differ."""
    if not both:
        return "(no gamma where both survive)"
    players = ("unbounded", "bounded", "nominal")
    header = ["Tp", "gamma"] + [f"{k} {p}" for k in ("err_x", "err_theta") for p in players]
    rows = []
    for tp, g in both:
        u, b = lanes[(tp, "unbounded", g)], lanes[(tp, "bounded", g)]
        e = (u, b, nominal.get(tp, {}))
        rows.append(
            [f"{tp:g}", f"{g:g}"] + [f"{x[k]:.4f}" for k in ("err_x", "err_theta") for x in e]
        )
    delta = lambda k: np.asarray(
        [lanes[(tp, "bounded", g)][k] - lanes[(tp, "unbounded", g)][k] for tp, g in both]
    )
    d_theta, d_x = delta("err_theta"), delta("err_x")
    same = np.abs(d_theta) < 1e-4
    # the bounded offset lies on plain NMPC's side of the unbounded
    unbounded = np.asarray([lanes[(tp, "unbounded", g)]["err_theta"] for tp, g in both])
    towards = (np.asarray([nominal[tp]["err_theta"] for tp, _ in both]) - unbounded) * d_theta > 0
    differ = [pair for pair, s_ in zip(both, same) if not s_]
    where_differ = ""
    if differ:
        where_differ = render_template(
            "horizon_bounded_differ.md",
            differ=_tp_gammas(differ),
            n_towards=int(towards[~same].sum()),
            n_differ=len(differ),
            largest=f"{np.max(np.abs(d_theta[~same])):.4f}",
            dx_min=f"{np.min(d_x[~same]):+.4f}",
            dx_max=f"{np.max(d_x[~same]):+.4f}",
        )
    return render_template(
        "horizon_bounded_offsets.md",
        offsets_table=markdown_table(header, rows),
        n_same=int(same.sum()),
        n_both=len(both),
        where_differ=where_differ,
    )


_NOT_AT_REST = (  # part 3's clause on the horizons whose x-v channel has not settled
    "; not yet at rest at Tp = {tps} (the x-v channel settles slowest at short horizons; its "
    "err_x is still moving)"
)


def _part_offsets(res: dict) -> str:
    study, tps, nominal = res["study"], res["horizon"]["Tp"], res["summary"]["nominal"]
    rows, rel = _offset_rows(nominal, tps)
    w2 = nominal[tps[0]]["w2"]
    limit = math.sqrt(study.Q[2] * study.R[1])
    best, worst = int(np.argmin(rel)), int(np.argmax(rel))
    moving = [tp for tp in tps if nominal[tp]["err_v_max"] >= 1e-6]
    not_at_rest = _NOT_AT_REST.format(tps=", ".join(f"{tp:g}" for tp in moving)) if moving else ""
    header = [
        "Tp",
        "status",
        "S(0)",
        "analytic err_theta",
        "jaxugv err_theta mean (min .. max)",
        "rel. diff",
        "err_x (agents)",
        "max |err_v|",
        "consumption, agents 0-5",
    ]
    return render_template(
        "horizon_offsets.md",
        seed=study.seed[0],
        w2=f"{w2:.6f}",
        limit=f"{limit:.2f}",
        table=markdown_table(header, rows),
        rel_min=f"{100 * min(rel):.2f}",
        tp_best=f"{tps[best]:g}",
        rel_max=f"{100 * max(rel):.2f}",
        tp_worst=f"{tps[worst]:g}",
        S_first=f"{nominal[tps[0]]['S0']:.2f}",
        S_last=f"{nominal[tps[-1]]['S0']:.2f}",
        offset_first=f"{nominal[tps[0]]['analytic']:.5f}",
        offset_last=f"{nominal[tps[-1]]['analytic']:.5f}",
        offset_limit=f"{-study.R[1] * w2 / limit:.5f}",
        at_rest=", ".join(f"{tp:g}" for tp in tps if tp not in moving) or "none",
        not_at_rest=not_at_rest,
        **_consumption_values(nominal, tps),
    )


def _offset_rows(nominal: dict, tps) -> tuple[list[list[str]], list[float]]:
    """Table of part 3, and the relative difference of the mean theta offset per Tp."""
    rows, rel = [], []
    for tp in tps:
        e = nominal[tp]
        th = np.asarray(e["err_theta_agents"])
        r = abs(float(np.mean(th)) - e["analytic"]) / abs(e["analytic"])
        rel.append(r)
        rows.append(
            [
                f"{tp:g}",
                _short(e["status"], e["failure"]),
                f"{e['S0']:.2f}",
                f"{e['analytic']:.5f}",
                f"{np.mean(th):.5f} ({np.min(th):.5f} .. {np.max(th):.5f})",
                f"{100 * r:.2f} %",
                f"{min(e['err_x_agents']):.4f} .. {max(e['err_x_agents']):.4f}",
                f"{e['err_v_max']:.1e}",
                ", ".join(f"{c:.1f}" for c in e["consumption"]),
            ]
        )
    return rows, rel


def _consumption_values(nominal: dict, tps) -> dict:
    cons = np.asarray([nominal[tp]["consumption"] for tp in tps])  # [Tp, agent]
    ex = [max(abs(v) for v in nominal[tp]["err_x_agents"]) for tp in tps]
    return dict(
        rising=int(np.sum(np.all(np.diff(cons, axis=0) > 0, axis=0))),
        n_agents=cons.shape[1],
        cons_first=f"{cons[0, 0]:.1f}",
        cons_last=f"{cons[-1, 0]:.1f}",
        tp_first=f"{tps[0]:g}",
        tp_last=f"{tps[-1]:g}",
        ex_first=f"{ex[0]:.4f}",
        ex_last=f"{ex[-1]:.4f}",
    )


def _part_unicycle(res: dict) -> str:
    uni, us = res["summary"]["unicycle"], res["unicycle_study"]
    if not uni:
        return render_template("horizon_unicycle_off.md")
    tps = sorted(uni)
    names = [k for k in uni[tps[0]] if k.startswith("err_")]
    rows = [
        [
            f"{tp:g}",
            f"{uni[tp]['grid'][0]} / {uni[tp]['grid'][1]}",
            f"{tp / uni[tp]['grid'][0] * 1e3:.2f}",
            uni[tp]["status"],
            *(f"{uni[tp][k]:.4f}" for k in names),
            f"{uni[tp]['consumption']:.1f}",
        ]
        for tp in tps
    ]
    header = ["Tp", "steps / segments", "RK4 step (ms)", "status", *names, "consumption"]
    s0 = tuple(float(v) + 0.0 for v in get_model(us.model).initial_states(1)[0])
    return render_template(
        "horizon_unicycle.md",
        s0=s0,
        pose=us.master_ref,
        Q=us.Q,
        R=us.R,
        P=us.P,
        t_stop=f"{us.t_stop:g}",
        table=markdown_table(header, rows),
        **_residual_values(uni, tps),
    )


def _residual_values(uni: dict, tps: list) -> dict:
    """How the unicycle's lateral residual changes with Tp, and which horizons diverged."""
    res_y = [abs(uni[tp]["err_y"]) for tp in tps]
    steps = list(zip(tps, tps[1:], res_y, res_y[1:]))
    grows = ", ".join(f"{t0:g} to {t1:g}" for t0, t1, a, b in steps if b > a)
    failed = [tp for tp in tps if uni[tp]["status"] == "diverged"]
    return dict(
        first=f"{res_y[0]:.4f}",
        tp_first=f"{tps[0]:g}",
        last=f"{res_y[-1]:.4f}",
        tp_last=f"{tps[-1]:g}",
        smallest=f"{min(res_y):.4f}",
        tp_smallest=f"{tps[int(np.argmin(res_y))]:g}",
        ratio=f"{res_y[0] / res_y[-1]:.1f}",
        monotone="; not monotonically: it grows from Tp = " + grows
        if grows
        else "; it shrinks monotonically",
        outcome="Diverged at Tp = " + ", ".join(f"{t:g}" for t in failed)
        if failed
        else f"Every horizon up to {tps[-1]:g} s converged with multiple shooting",
    )


# ------------------------------------------------------------------ figures
def write_figures(out_dir: Path, res: dict) -> None:
    """The report's figures as ``horizon_*.png`` in ``out_dir``."""
    from jaxugv.viz import plotting

    save = lambda fig, name: plotting.save(fig, out_dir / name)
    _critical_figure(save, plotting, res)
    _bounded_figures(save, plotting, res)
    _nominal_figures(save, plotting, res)
    _unicycle_figure(save, plotting, res["summary"]["unicycle"])


def _critical_figure(save, plotting, res: dict) -> None:
    """Critical gamma vs Tp: the linearised values, their limits and the closed-loop brackets."""
    lin, tps, b = res["linear"], res["horizon"]["Tp"], res["summary"]["brackets"]
    heads = lin["headings"]
    hmax = int(np.argmax(heads))
    series = {
        "linearised theta": [lin["theta"][tp] for tp in tps],
        f"linearised x-v, heading {heads[0]:.3f}": [lin["xv"][tp][0] for tp in tps],
        f"linearised x-v, heading {heads[hmax]:.3f}": [lin["xv"][tp][hmax] for tp in tps],
        "Tp = inf: R22": [lin["theta_inf"]] * len(tps),
        f"Tp = inf: R11/cos^2({heads[hmax]:.3f})": [lin["xv_inf"][hmax]] * len(tps),
    }
    sides = [("survives from", 1), ("diverges at", 0)]
    for player, label, shown in [
        ("single", "(a) single UGV", sides),
        ("bounded", "(b) bounded formation", sides),
        ("unbounded", "(c) unbounded formation", sides[:1]),
    ]:
        for side, i in shown:
            series[f"{label}, {side}"] = [b[(player, tp)][i] for tp in tps]
    save(
        plotting.plot_series(tps, series, "Tp (s)", "gamma", "critical gamma vs Tp", logy=True),
        "horizon_critical_gamma.png",
    )


def _bounded_figures(save, plotting, res: dict) -> None:
    """Final theta offsets of the surviving lanes, and survivors per player vs Tp."""
    tps, gammas = res["horizon"]["Tp"], res["horizon"]["formation"]["gammas"]
    lanes = res["summary"]["lanes"]
    alive = lambda e: e["status"] != "diverged"
    offsets = {
        f"{player}, Tp = {tp:g}": [
            e["err_theta"] if alive(e) else np.nan for e in (lanes[(tp, player, g)] for g in gammas)
        ]
        for tp in tps
        for player in PLAYERS
    }
    title = "final theta offset of surviving lanes, unbounded vs bounded player"
    save(
        plotting.plot_series(gammas, offsets, "gamma", "mean err_theta", title),
        "horizon_bounded_offsets.png",
    )
    survivors = {
        player: [sum(alive(lanes[(tp, player, g)]) for g in gammas) for tp in tps]
        for player in PLAYERS
    }
    ylabel = f"surviving lanes of {len(gammas)} gammas"
    title = "what the bounded player rescues (thesis formation start)"
    save(
        plotting.plot_series(tps, survivors, "Tp (s)", ylabel, title),
        "horizon_bounded_survivors.png",
    )


def _nominal_figures(save, plotting, res: dict) -> None:
    """The nominal steady theta offset beside the analytic one, and consumption, vs Tp."""
    hz, nominal = res["horizon"], res["summary"]["nominal"]
    tps = hz["Tp"]
    offsets = {
        "jaxugv, mean over agents": [np.mean(nominal[tp]["err_theta_agents"]) for tp in tps],
        "analytic -R22 w2 / S(0)": [nominal[tp]["analytic"] for tp in tps],
    }
    title = "nominal steady theta offset vs Tp"
    save(
        plotting.plot_series(tps, offsets, "Tp (s)", "err_theta", title),
        "horizon_nominal_offsets.png",
    )
    consumption = {f"agent {a}": [nominal[tp]["consumption"][a] for tp in tps] for a in range(6)}
    title = f"nominal consumption over {hz['formation']['t_stop']:g} s vs Tp"
    save(
        plotting.plot_series(tps, consumption, "Tp (s)", "consumption", title),
        "horizon_consumption.png",
    )


def _unicycle_figure(save, plotting, uni: dict) -> None:
    """The unicycle's final lateral error vs Tp (none when part 4 is off)."""
    utps = sorted(uni)
    if not utps:
        return
    save(
        plotting.plot_series(
            utps,
            {"|err_y| (lateral)": [abs(uni[tp]["err_y"]) for tp in utps]},
            "Tp (s)",
            "final lateral error",
            "unicycle pose stabilisation: lateral residual vs Tp",
            logy=True,
        ),
        "horizon_unicycle_residual.png",
    )


_HORIZON_OWN = (
    "the horizon study sets its own (horizon.Tp, horizon.rk4_step, horizon.segment_max,"
    " horizon.<part>.*)"
)
_HORIZON_KEYS = ("scenario", "gamma", "Tp", "horizon_steps", "solver.segments", "t_stop")
KEYS = Keys(
    "horizon.py",
    unread={
        **dict.fromkeys((*_HORIZON_KEYS, "master_ref", "w_bound"), _HORIZON_OWN),
        **WORSTCASE_UNREAD,
        **SHARDS_UNREAD,
        **PARQUET_UNREAD,
    },
)


@hydra.main(config_path="../conf", config_name="horizon", version_base="1.3")
def main(cfg: DictConfig) -> None:
    run_job(run_horizon, cfg, log, KEYS)
