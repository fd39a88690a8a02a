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
Tracing and compiling a Problem takes 20-40 s of one core here, about as long as running it, so
the (grid, part) tasks run on ``horizon.workers`` threads, costliest first: one traces (Python,
holding the GIL) while another's compiled call runs (XLA, every device, without the GIL). Lanes
are independent, so results do not depend on it; the tasks' results are assembled in report
order.
Writes ``horizon_report.md``, ``horizon.csv`` (one row per lane and agent: part, call, player,
Tp, horizon_steps, segments, then the ``metrics.csv`` columns) and ``horizon_*.png``.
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
from jaxugv.runtime.host import enable_compilation_cache, run_job
from jaxugv.studies.build import (
    StudyBatch,
    make_point,
    make_problem,
    point_params,
    stack_params,
)
from jaxugv.studies.config import ConfigError, Study, validate, validate_options
from jaxugv.studies.overrides import WORSTCASE_UNREAD, Keys
from jaxugv.studies.run import STUDIES, check_devices, run_study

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
    steps = round(tp / rk4_step)
    if steps < 1 or abs(steps * rk4_step - tp) > 1e-9 * max(tp, 1.0):
        raise ConfigError(
            f"config key 'horizon.Tp' = {tp!r}: must be a multiple of horizon.rk4_step = "
            f"{rk4_step!r}"
        )
    fewest = max(1, math.ceil(tp / segment_max - 1e-9))
    return steps, next(m for m in range(fewest, steps + 1) if steps % m == 0)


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
    """:func:`jaxugv.ocp.robust.model_critical_gammas` (about 0.5 s each), once per value."""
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
    study = dataclasses.replace(
        study, horizon_steps=grid.horizon_steps, segments=grid.segments
    ).with_axis("Tp", grid.tps[:1])  # the points carry their own Tp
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
def _validate_horizon(cfg: dict, hz) -> dict:
    """Check the ``horizon`` keys before anything is compiled; return them with defaults."""

    def fail(key, value, why):
        raise ConfigError(f"config key 'horizon.{key}' = {value!r}: {why}")

    def numbers(key, values, length=None, positive=True):
        if not isinstance(values, list | tuple) or not values:
            fail(key, values, "must be a non-empty list of numbers")
        if length is not None and len(values) != length:
            fail(key, values, f"must be a list of {length} numbers")
        for v in values:
            ok = isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
            if not ok or (positive and v <= 0):
                fail(key, values, "must hold finite numbers" + (" > 0" if positive else ""))
        return [float(v) for v in values]

    def positive(key, value):
        ok = isinstance(value, int | float) and not isinstance(value, bool)
        if not ok or not math.isfinite(value) or value <= 0:
            fail(key, value, "must be a finite number > 0")
        return float(value)

    def count(key, value):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            fail(key, value, "must be an integer >= 1")
        return value

    if not isinstance(hz, dict):
        raise ConfigError(f"config key 'horizon' = {hz!r}: must be a mapping (conf/horizon.yaml)")
    if cfg.get("model", "thesis") != "thesis":
        raise ConfigError(
            f"config key 'model' = {cfg.get('model')!r}: the horizon study is for the thesis "
            "model (its unicycle part selects the unicycle itself)"
        )
    for key in ("scenario", "gamma", "seed", "Tp"):
        if isinstance(cfg.get(key), list):
            raise ConfigError(
                f"config key '{key}' = {cfg[key]!r}: the horizon study sets its own axes "
                "(horizon.Tp, horizon.formation.gammas, ...)"
            )
    out = {"Tp": sorted(set(numbers("Tp", hz.get("Tp"))))}
    out["workers"] = count("workers", hz.get("workers", 2))
    for key in ("rk4_step", "segment_max"):
        out[key] = positive(key, hz.get(key))
    for part in ("formation", "single", "unicycle"):
        sub = hz.get(part)
        if not isinstance(sub, dict):
            fail(part, sub, "must be a mapping")
        out[part] = dict(sub)
        out[part]["t_stop"] = positive(f"{part}.t_stop", sub.get("t_stop"))
        out[part]["chunk_size"] = count(f"{part}.chunk_size", sub.get("chunk_size"))
        share = sub.get("share_problem", False)
        if not isinstance(share, bool):
            fail(f"{part}.share_problem", share, "must be true or false")
        out[part]["share_problem"] = share
    fm, sg, un = out["formation"], out["single"], out["unicycle"]
    fm["master_ref"] = numbers("formation.master_ref", fm.get("master_ref"), 3, positive=False)
    fm["gammas"] = sorted(set(numbers("formation.gammas", fm.get("gammas"))))
    fm["w_bound"] = numbers("formation.w_bound", fm.get("w_bound"), 2)
    sg["master_ref"] = numbers("single.master_ref", sg.get("master_ref"), 3, positive=False)
    sg["s0"] = numbers("single.s0", sg.get("s0"), 3, positive=False)
    sg["gamma_factors"] = sorted(set(numbers("single.gamma_factors", sg.get("gamma_factors"))))
    for part, sub in (("single", sg), ("unicycle", un)):  # null: horizon.Tp; []: part off
        given = sub.get("Tp")
        if given is None:
            sub["Tp"] = out["Tp"]
        elif isinstance(given, list | tuple) and not given:
            sub["Tp"] = []
        else:
            sub["Tp"] = sorted(set(numbers(f"{part}.Tp", given)))
    for tp in set(out["Tp"]) | set(sg["Tp"]) | set(un["Tp"]):
        discretise(tp, out["rk4_step"], out["segment_max"])
    if cfg.get("n_agents") != 6:
        raise ConfigError(
            f"config key 'n_agents' = {cfg.get('n_agents')!r}: the formation parts are the "
            "thesis' 6 agents"
        )
    return out


# ------------------------------------------------------------------ the study
def run_horizon(cfg: dict, out_dir: Path) -> dict:
    """Run the horizon study; write ``horizon_report.md``, ``horizon.csv`` and the figures."""
    base = validate(cfg)
    hz = _validate_horizon(cfg, cfg.get("horizon"))
    ustudy = unicycle_study(cfg, hz)
    opts = validate_options(cfg)
    check_devices(opts)
    enable_compilation_cache(opts.compilation_cache)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    timings: dict[str, float] = {}
    model = get_model(base.model)
    tps = hz["Tp"]
    step, seg = hz["rk4_step"], hz["segment_max"]

    def linearised() -> dict:
        t0 = time.perf_counter()
        heads = formation_headings(
            model, hz["formation"]["master_ref"], base.n_agents, base.formation_radius
        )
        linear = linearised_gammas(model, base, tps, heads)
        heading = hz["single"]["master_ref"][model.heading]
        linear["single"] = {
            tp: max(_critical(model, base, tp, heading).values()) for tp in hz["single"]["Tp"]
        }
        linear["headings"] = heads.tolist()
        timings["linearised critical gammas"] = time.perf_counter() - t0
        return linear

    sg, un, fm = hz["single"], hz["unicycle"], hz["formation"]
    pool = ThreadPoolExecutor(max_workers=hz["workers"], thread_name_prefix="horizon")
    try:
        linear_done = pool.submit(linearised)
        single = lambda g: run_single(base, hz, g, linear_done.result(), out_dir, opts)
        tasks = [  # (cost estimate, task) per part and grid, in report order
            *((6 * fm["t_stop"], g, partial(run_formation, base, hz, g, out_dir, opts))
              for g in grids(tps, step, seg, share=fm["share_problem"])),
            *((sg["t_stop"], g, partial(single, g))
              for g in (grids(sg["Tp"], step, seg, share=sg["share_problem"]) if sg["Tp"] else [])),
            *((un["t_stop"], g, partial(run_unicycle, ustudy, hz, g, out_dir, opts))
              for g in (grids(un["Tp"], step, seg, share=un["share_problem"]) if un["Tp"] else [])),
        ]  # fmt: skip
        # submitted costliest first: while one worker's call runs (XLA, every device), the
        # other traces and compiles the next grid's (Python, one core)
        cost = lambda i: -tasks[i][0] * tasks[i][1].horizon_steps * len(tasks[i][1].tps)
        futures = {i: pool.submit(tasks[i][2]) for i in sorted(range(len(tasks)), key=cost)}
        calls = [call for i in range(len(tasks)) for call in futures[i].result()]
        linear = linear_done.result()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    for call in calls:
        timings[f"call {call.name}"] = call.wall

    rows = tidy_rows(calls)
    columns = list(LEADING) + [c for c in _all_columns(calls) if c not in LEADING]
    store.write_csv(out_dir / "horizon.csv", [{c: r.get(c, "") for c in columns} for r in rows],
                    columns)  # fmt: skip
    summary = summary_of(calls, base, hz, linear)
    res = dict(
        calls=calls,
        summary=summary,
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
def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in rows]) + "\n"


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


def write_report(path: Path, res: dict) -> None:
    """Write ``horizon_report.md`` for the results ``res`` of :func:`run_horizon`."""
    study, hz, summ = res["study"], res["horizon"], res["summary"]
    tps = hz["Tp"]
    fm, sg, un = hz["formation"], hz["single"], hz["unicycle"]
    out = ["# Horizon study: critical gamma, bounded game, offsets and the unicycle vs Tp\n"]
    grid_text = ", ".join(
        f"Tp = {tp:g}: {summ['grid'][('formation', tp)][0]} steps / "
        f"{summ['grid'][('formation', tp)][1]} segments"
        for tp in tps
    )
    out.append(
        f"Thesis model (SPEC §1-§3): Q = {study.Q}, R = {study.R}, P = {study.P}, u_max = "
        f"{study.u_max}, Ts = {study.Ts}, seed {study.seed[0]}, solver {study.method} (tol "
        f"{study.tol:g}). Prediction: RK4 steps of {hz['rk4_step'] * 1e3:g} ms, multiple-shooting "
        f"segments of at most {hz['segment_max']:g} s ({grid_text}; M = 1 is the thesis' single "
        f"shooting). Simulated time, shortened from the thesis' 40 s: formation {fm['t_stop']:g}"
        f" s, single UGV {sg['t_stop']:g} s, unicycle {un['t_stop']:g} s; errors are r - s at "
        "t_stop and consumption is trapz(0:T-1, |u1|) over those samples, so it is not comparable "
        "with the 40 s tables of report.md.\n"
    )
    out.append(
        "Wall time (compile included; the calls overlap on the worker threads, so they add up "
        "to more than the total): "
        + "; ".join(f"{k}: {v:.1f} s" for k, v in res["timings"].items())
        + ". Chunks read back from the results stores: "
        + ", ".join(f"{k}: {v}" for k, v in res["resumed"].items())
        + ".\n"
    )
    out.append(_part_critical(res))
    out.append(_part_bounded(res))
    out.append(_part_offsets(res))
    out.append(_part_unicycle(res))
    pngs = sorted(p.name for p in path.parent.glob("horizon_*.png"))
    out.append("## Figures\n\n" + "\n".join(f"![{n}]({n})" for n in pngs) + "\n")
    path.write_text("\n".join(out))


def _part_critical(res: dict) -> str:
    study, hz, summ, lin = res["study"], res["horizon"], res["summary"], res["linear"]
    tps, headings = hz["Tp"], lin["headings"]
    fm, sg = hz["formation"], hz["single"]
    heads = " / ".join(f"{h:.3f}" for h in headings)
    rows = []
    for tp in tps:
        rows.append(
            [
                f"{tp:g}",
                f"{lin['theta'][tp]:.2f}",
                " / ".join(f"{g:.2f}" for g in lin["xv"][tp]),
                f"{lin['single'][tp]:.2f}" if tp in lin["single"] else "",
                _fmt_bracket(*summ["brackets"][("single", tp)]),
                _fmt_bracket(*summ["brackets"][("bounded", tp)]),
                _fmt_bracket(*summ["brackets"][("unbounded", tp)]),
            ]
        )
    rows.append(
        [
            "inf",
            f"{lin['theta_inf']:.2f}",
            " / ".join(f"{g:.2f}" for g in lin["xv_inf"]),
            f"{max(lin['theta_inf'], study.R[0] / math.cos(sg['master_ref'][2]) ** 2):.2f}",
            "",
            "",
            "",
        ]
    )
    text = [
        "## 1. Critical gamma vs Tp\n",
        "Linearised (SPEC §3, §11; `jaxugv.ocp.robust.model_critical_gammas`, the game Riccati "
        "equation must not escape within Tp): theta channel and x-v channel at the reference "
        f"headings {heads} rad of agents 0..5 (formed around the master at "
        f"{tuple(round(v, 3) for v in fm['master_ref'])}); the single UGV's value is the larger "
        f"channel at its heading {sg['master_ref'][2]:.3f}. Row inf: gamma > R22 (theta) and "
        "gamma > R11 / cos^2(heading) (x-v). Closed loop: `(lo, hi]` = largest diverged gamma "
        "below the smallest surviving one, from a first batch and one refining batch "
        "(`jaxugv.ocp.robust.closed_loop_bracket`). (a) one UGV from "
        f"{tuple(sg['s0'])} to {tuple(round(v, 3) for v in sg['master_ref'])} (no saturation), "
        f"gammas {', '.join(f'{f:g}' for f in sg['gamma_factors'])} x its linearised value; "
        f"(b) the thesis formation (6 agents from its initial states, seed {study.seed[0]}) "
        f"with the bounded player w_bound = {fm['w_bound']}; (c) the same with the unbounded "
        f"player; (b) and (c) first batch gammas {', '.join(f'{g:g}' for g in fm['gammas'])}.\n",
        _table(
            [
                "Tp",
                "linearised theta",
                f"linearised x-v by heading ({heads})",
                "linearised, single UGV",
                "(a) single UGV, closed loop",
                "(b) formation, bounded player",
                "(c) formation, unbounded player",
            ],
            rows,
        ),
    ]
    text.append(_flagged_text(res))
    text.append(_critical_findings(res))
    return "\n".join(text)


def _flagged_text(res: dict) -> str:
    """Part 1c: which unbounded lanes the loop flagged, and why."""
    summ, tps = res["summary"], res["horizon"]["Tp"]
    parts = []
    for tp in tps:
        lanes = sorted(
            (g, e) for (t, p, g), e in summ["lanes"].items() if t == tp and p == "unbounded"
        )
        flagged = [(g, e) for g, e in lanes if e["failure"] == "saturated_game"]
        other = [
            (g, e)
            for g, e in lanes
            if e["status"] == "diverged" and e["failure"] != "saturated_game"
        ]
        if not flagged and not other:
            parts.append(f"Tp = {tp:g}: none of {len(lanes)} diverged")
            continue
        text = f"Tp = {tp:g}: {len(flagged)} of {len(lanes)} flagged saturated_game"
        if flagged:
            text += (
                " (gamma "
                + ", ".join(
                    f"{g:g} at {e['failed_at']:.2f} s, agent {e['failed_agent']}"
                    for g, e in flagged
                )
                + ")"
            )
        if other:
            text += "; other failures: " + ", ".join(
                f"gamma {g:g} {e['failure']}" for g, e in other
            )
        parts.append(text)
    return (
        "**(c) Unbounded player from the thesis' start: flagged lanes** (failure column, "
        "`jaxugv.FAILURE_NAMES`; time and agent of the first failure). " + "; ".join(parts) + ".\n"
    )


def _where(value: float, lo: float, hi: float) -> str:
    """Where a linearised value lies against a closed-loop bracket ``(lo, hi]``."""
    if np.isfinite(hi) and value > hi:
        return "above the bracket"
    if np.isfinite(lo) and value <= lo:
        return "below the bracket"
    return "inside the bracket" if np.isfinite(lo) and np.isfinite(hi) else "below hi"


def _critical_findings(res: dict) -> str:
    summ, lin, tps = res["summary"], res["linear"], res["horizon"]["Tp"]
    brackets = summ["brackets"]
    ratios = [
        f"{tp:g}: {brackets[('single', tp)][1] / lin['single'][tp]:.2f}"
        for tp in lin["single"]
        if np.isfinite(brackets[("single", tp)][1])
    ]
    unb_all = [
        tp
        for tp in tps
        if np.isnan(brackets[("unbounded", tp)][1]) and np.isfinite(brackets[("unbounded", tp)][0])
    ]
    bounded = [
        f"Tp = {tp:g}: {_fmt_bracket(*brackets[('bounded', tp)][:2])}, linearised "
        f"{max(lin['xv'][tp]):.2f} {_where(max(lin['xv'][tp]), *brackets[('bounded', tp)][:2])}"
        for tp in tps
    ]
    return (
        "**Findings.** The linearised critical gamma grows with Tp in both channels: theta "
        f"from {lin['theta'][tps[0]]:.2f} to {lin['theta'][tps[-1]]:.2f}, x-v (largest "
        f"heading) from {max(lin['xv'][tps[0]]):.2f} to {max(lin['xv'][tps[-1]]):.2f}, towards "
        f"the infinite-horizon limits {lin['theta_inf']:.0f} and {max(lin['xv_inf']):.2f}. "
        "(a) Without saturation the closed loop follows the linearised value: smallest "
        "surviving gamma / linearised, by Tp: "
        + (", ".join(ratios) or "none")
        + ". (c) With the unbounded player every gamma of the grid diverged at Tp = "
        + (", ".join(f"{t:g}" for t in unb_all) or "none")
        + ". (b) The bounded player against the largest follower heading's linearised x-v "
        "value: " + "; ".join(bounded) + ".\n"
    )


def _part_bounded(res: dict) -> str:
    summ, hz = res["summary"], res["horizon"]
    tps, gammas = hz["Tp"], hz["formation"]["gammas"]
    lanes = summ["lanes"]
    header = ["gamma"] + [f"Tp = {tp:g} unbounded / bounded" for tp in tps]
    rows = []
    for g in gammas:
        row = [f"{g:g}"]
        for tp in tps:
            u, b = lanes[(tp, "unbounded", g)], lanes[(tp, "bounded", g)]
            row.append(f"{_short(u['status'], u['failure'])} / {_short(b['status'], b['failure'])}")
        rows.append(row)
    rescued = [
        (tp, g)
        for tp in tps
        for g in gammas
        if lanes[(tp, "unbounded", g)]["status"] == "diverged"
        and lanes[(tp, "bounded", g)]["status"] != "diverged"
    ]
    lost = [
        (tp, g)
        for tp in tps
        for g in gammas
        if lanes[(tp, "unbounded", g)]["status"] != "diverged"
        and lanes[(tp, "bounded", g)]["status"] == "diverged"
    ]
    both = [
        (tp, g)
        for tp in tps
        for g in gammas
        if lanes[(tp, "unbounded", g)]["status"] != "diverged"
        and lanes[(tp, "bounded", g)]["status"] != "diverged"
    ]
    orows = []
    for tp, g in both:
        u, b = lanes[(tp, "unbounded", g)], lanes[(tp, "bounded", g)]
        nominal = summ["nominal"].get(tp, {})
        orows.append(
            [f"{tp:g}", f"{g:g}"]
            + [f"{e[k]:.4f}" for k in ("err_x", "err_theta") for e in (u, b, nominal)]
        )
    n = sum(lanes[(tp, "unbounded", g)]["status"] == "diverged" for tp in tps for g in gammas)
    w_bound = hz["formation"]["w_bound"]
    text = [
        "## 2. What the bounded game rescues\n",
        f"The thesis formation from its initial states (seed {res['study'].seed[0]}, master "
        f"reference {tuple(round(v, 3) for v in hz['formation']['master_ref'])}), robust "
        f"scenario, first-batch gammas; unbounded player vs w_bound = {w_bound}. conv: every "
        "sample converged; not_conv: some samples hit the Newton cap and recovered; div: the "
        "lane froze (its failure cause).\n",
        _table(header, rows),
        f"Of the {n} lanes (of {len(tps) * len(gammas)}) that diverge with the unbounded player, "
        f"the bounded player keeps {len(rescued)}"
        + (" (" + ", ".join(f"Tp {tp:g} gamma {g:g}" for tp, g in rescued) + ")" if rescued else "")
        + f"; {len(lost)} lanes diverge only with the bounded player"
        + (" (" + ", ".join(f"Tp {tp:g} gamma {g:g}" for tp, g in lost) + ")" if lost else "")
        + ".\n",
        "Final offsets where both players survive (means over the 6 agents; nominal: the "
        "plain-NMPC lane of the same Tp):\n",
    ]
    if not orows:
        return "\n".join(text + ["(no gamma where both survive)\n"])
    players = ("unbounded", "bounded", "nominal")
    text.append(
        _table(
            ["Tp", "gamma"] + [f"{k} {p}" for k in ("err_x", "err_theta") for p in players], orows
        )
    )
    d_theta = np.asarray(
        [lanes[(tp, "bounded", g)]["err_theta"] - lanes[(tp, "unbounded", g)]["err_theta"]
         for tp, g in both]
    )  # fmt: skip
    d_x = np.asarray(
        [
            lanes[(tp, "bounded", g)]["err_x"] - lanes[(tp, "unbounded", g)]["err_x"]
            for tp, g in both
        ]
    )
    same = np.abs(d_theta) < 1e-4
    to_nominal = np.asarray(  # the bounded offset lies on plain NMPC's side of the unbounded
        [(summ["nominal"][tp]["err_theta"] - lanes[(tp, "unbounded", g)]["err_theta"]) * d > 0
         for (tp, g), d in zip(both, d_theta)]
    )  # fmt: skip
    differ = [(tp, g) for (tp, g), s_ in zip(both, same) if not s_]
    text.append(
        f"The two players give the same offsets (|difference| < 1e-4 in err_theta) on "
        f"{int(same.sum())} of {len(both)} lanes: there the unbounded player's w* stays inside "
        "the box. "
        + (
            "Where they differ ("
            + ", ".join(f"Tp {tp:g} gamma {g:g}" for tp, g in differ)
            + "), the box caps the predicted disturbance: the bounded player's theta offset "
            f"lies towards plain NMPC's on {int(to_nominal[~same].sum())} of {len(differ)}, "
            f"by {np.max(np.abs(d_theta[~same])):.4f} at most"
            f" (err_x changes by {np.min(d_x[~same]):+.4f} .. {np.max(d_x[~same]):+.4f})."
            if differ
            else ""
        )
        + "\n"
    )
    return "\n".join(text)


def _part_offsets(res: dict) -> str:
    summ, study, tps = res["summary"], res["study"], res["horizon"]["Tp"]
    nominal = summ["nominal"]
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
    w2 = nominal[tps[0]]["w2"]
    limit = math.sqrt(study.Q[2] * study.R[1])
    best = int(np.argmin(rel))
    worst = int(np.argmax(rel))
    return "\n".join(
        [
            "## 3. Nominal steady offsets and consumption vs Tp\n",
            f"Plain NMPC, nominal scenario, seed {study.seed[0]} (w2 = {w2:.6f}), thesis "
            "initial states. Analytic (SPEC §8, §11): at rest u2 = -w2, lam3(t_k) = 2 R22 w2 and "
            "the linear theta channel gives err_theta = -R22 w2 / S(0), S(0) of -Sdot = Q33 - "
            "S^2 / R22, S(Tp) = P33 (`jaxugv.ocp.robust.riccati_value`); S(0) tends to sqrt(Q33 "
            f"R22) = {limit:.2f}.\n",
            _table(
                [
                    "Tp",
                    "status",
                    "S(0)",
                    "analytic err_theta",
                    "jaxugv err_theta mean (min .. max)",
                    "rel. diff",
                    "err_x (agents)",
                    "max |err_v|",
                    "consumption, agents 0-5",
                ],
                rows,
            ),
            "Agreement: the mean theta offset matches the linearised value to "
            f"{100 * min(rel):.2f} % (Tp = {tps[best]:g}) .. {100 * max(rel):.2f} % "
            f"(Tp = {tps[worst]:g}); S(0) goes "
            f"from {nominal[tps[0]]['S0']:.2f} to {nominal[tps[-1]]['S0']:.2f}, so the offset "
            f"shrinks from {nominal[tps[0]]['analytic']:.5f} to {nominal[tps[-1]]['analytic']:.5f}"
            f" (limit {-study.R[1] * w2 / limit:.5f}). The residual differences are the x-v "
            "channel's coupling through lam2 u1 sin(theta) and what has not settled by t_stop: "
            "at rest err_v = 0 (xdot = v), and max |err_v| is below 1e-6 at Tp = "
            + (", ".join(f"{tp:g}" for tp in tps if nominal[tp]["err_v_max"] < 1e-6) or "none")
            + (
                "; not yet at rest at Tp = "
                + ", ".join(f"{tp:g}" for tp in tps if nominal[tp]["err_v_max"] >= 1e-6)
                + " (the x-v channel settles slowest at short horizons; its err_x is still "
                "moving)"
                if any(nominal[tp]["err_v_max"] >= 1e-6 for tp in tps)
                else ""
            )
            + ". "
            + _consumption_text(nominal, tps),
        ]
    )


def _consumption_text(nominal: dict, tps) -> str:
    cons = np.asarray([nominal[tp]["consumption"] for tp in tps])  # [Tp, agent]
    rising = int(np.sum(np.all(np.diff(cons, axis=0) > 0, axis=0)))
    ex = [max(abs(v) for v in nominal[tp]["err_x_agents"]) for tp in tps]
    return (
        f"Consumption over t_stop grows with Tp for {rising} of {cons.shape[1]} agents (master "
        f"{cons[0, 0]:.1f} at Tp = {tps[0]:g}, {cons[-1, 0]:.1f} at Tp = {tps[-1]:g}): the "
        "longer horizon's larger gains drive the formation in faster (largest |err_x| at "
        f"t_stop {ex[0]:.4f} at Tp = {tps[0]:g}, {ex[-1]:.4f} at Tp = {tps[-1]:g}).\n"
    )


def _part_unicycle(res: dict) -> str:
    summ, us = res["summary"], res["unicycle_study"]
    uni = summ["unicycle"]
    title = "## 4. The unicycle's lateral residual vs Tp\n"
    if not uni:
        return title + "Not run (horizon.unicycle.Tp is empty).\n"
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
    res_y = [abs(uni[tp]["err_y"]) for tp in tps]
    failed = [tp for tp in tps if uni[tp]["status"] == "diverged"]
    s0 = tuple(float(v) + 0.0 for v in get_model(us.model).initial_states(1)[0])
    return "\n".join(
        [
            title,
            f"model=unicycle (SPEC §10), one vehicle from {s0} to the pose {us.master_ref}, ideal "
            f"scenario, Q = {us.Q}, R = {us.R}, P = {us.P}, t_stop = {us.t_stop:g} s. By "
            "Brockett's condition no smooth static feedback stabilises the pose: the lateral "
            "residual err_y is what a finite horizon leaves.\n",
            _table(
                ["Tp", "steps / segments", "RK4 step (ms)", "status", *names, "consumption"],
                rows,
            ),
            f"The lateral residual |err_y| goes from {res_y[0]:.4f} at Tp = {tps[0]:g} to "
            f"{res_y[-1]:.4f} at Tp = {tps[-1]:g} (smallest {min(res_y):.4f} at Tp = "
            f"{tps[int(np.argmin(res_y))]:g}; ratio first / last {res_y[0] / res_y[-1]:.1f}"
            + (
                "; it shrinks monotonically"
                if all(b <= a for a, b in zip(res_y, res_y[1:]))
                else "; not monotonically: it grows from Tp = "
                + ", ".join(
                    f"{t0:g} to {t1:g}"
                    for t0, t1, a, b in zip(tps, tps[1:], res_y, res_y[1:])
                    if b > a
                )
            )
            + "). "
            + (
                "Diverged at Tp = " + ", ".join(f"{t:g}" for t in failed)
                if failed
                else f"Every horizon up to {tps[-1]:g} s converged with multiple shooting"
            )
            + ".\n",
        ]
    )


# ------------------------------------------------------------------ figures
def write_figures(out_dir: Path, res: dict) -> None:
    """The report's figures as ``horizon_*.png`` in ``out_dir``."""
    from jaxugv.viz import plotting

    summ, lin, hz = res["summary"], res["linear"], res["horizon"]
    tps = hz["Tp"]
    save = lambda fig, name: plotting.save(fig, out_dir / name)
    b = summ["brackets"]
    heads = lin["headings"]
    hmax = int(np.argmax(heads))
    series = {
        "linearised theta": [lin["theta"][tp] for tp in tps],
        f"linearised x-v, heading {heads[0]:.3f}": [lin["xv"][tp][0] for tp in tps],
        f"linearised x-v, heading {heads[hmax]:.3f}": [lin["xv"][tp][hmax] for tp in tps],
        "Tp = inf: R22": [lin["theta_inf"]] * len(tps),
        f"Tp = inf: R11/cos^2({heads[hmax]:.3f})": [lin["xv_inf"][hmax]] * len(tps),
        "(a) single UGV, survives from": [b[("single", tp)][1] for tp in tps],
        "(a) single UGV, diverges at": [b[("single", tp)][0] for tp in tps],
        "(b) bounded formation, survives from": [b[("bounded", tp)][1] for tp in tps],
        "(b) bounded formation, diverges at": [b[("bounded", tp)][0] for tp in tps],
        "(c) unbounded formation, survives from": [b[("unbounded", tp)][1] for tp in tps],
    }
    save(
        plotting.plot_series(tps, series, "Tp (s)", "gamma", "critical gamma vs Tp", logy=True),
        "horizon_critical_gamma.png",
    )
    gammas = hz["formation"]["gammas"]
    lanes = summ["lanes"]
    offsets = {}
    for tp in tps:
        for player in PLAYERS:
            offsets[f"{player}, Tp = {tp:g}"] = [
                lanes[(tp, player, g)]["err_theta"]
                if lanes[(tp, player, g)]["status"] != "diverged"
                else np.nan
                for g in gammas
            ]
    save(
        plotting.plot_series(
            gammas,
            offsets,
            "gamma",
            "mean err_theta",
            "final theta offset of surviving lanes, unbounded vs bounded player",
        ),
        "horizon_bounded_offsets.png",
    )
    survivors = {
        player: [sum(lanes[(tp, player, g)]["status"] != "diverged" for g in gammas) for tp in tps]
        for player in PLAYERS
    }
    save(
        plotting.plot_series(
            tps,
            survivors,
            "Tp (s)",
            f"surviving lanes of {len(gammas)} gammas",
            "what the bounded player rescues (thesis formation start)",
        ),  # fmt: skip
        "horizon_bounded_survivors.png",
    )
    nominal = summ["nominal"]
    save(
        plotting.plot_series(
            tps,
            {
                "jaxugv, mean over agents": [
                    np.mean(nominal[tp]["err_theta_agents"]) for tp in tps
                ],
                "analytic -R22 w2 / S(0)": [nominal[tp]["analytic"] for tp in tps],
            },
            "Tp (s)",
            "err_theta",
            "nominal steady theta offset vs Tp",
        ),
        "horizon_nominal_offsets.png",
    )
    save(
        plotting.plot_series(
            tps,
            {f"agent {a}": [nominal[tp]["consumption"][a] for tp in tps] for a in range(6)},
            "Tp (s)",
            "consumption",
            f"nominal consumption over {hz['formation']['t_stop']:g} s vs Tp",
        ),
        "horizon_consumption.png",
    )
    uni = summ["unicycle"]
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
    },
)


@hydra.main(config_path="../conf", config_name="horizon", version_base="1.3")
def main(cfg: DictConfig) -> None:
    run_job(run_horizon, cfg, log, KEYS)
