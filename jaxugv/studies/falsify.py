"""``python experiments/falsify.py [KEY=VALUE ...]``: falsification of requirements by the
ARCH-COMP protocol (issue 24), the project's gradient falsifier against the field's
gradient-free tools on the same black box (:mod:`jaxugv.analysis.falsify`).

The controllers are the distinct points of the study grid (the axes of ``run.py``: scenario,
gamma, apf, Tp, ...). For every requirement instance (``falsify.requirements``, each of its
``falsify.thresholds``), controller and method (``falsify.methods``), ``falsify.trials``
independent trials of at most ``falsify.budget`` simulations each look for a disturbance that
violates it; one such cell is one chunk of the results store of the run directory, so an
interrupted run resumes after its last finished cell (rerun with ``hydra.run.dir=DIR``).

Writes

- ``falsification.csv``: one row per trial: ``requirement, threshold, settle_time``, the
  controller's coordinate columns and ``controller`` (its label), ``method, trial, falsified,
  simulations_to_falsify`` (blank: not falsified), ``best_robustness`` (the smallest value
  found; ``-inf``: the falsifying run diverged), ``wall_s`` (from the cell's start until the
  trial stopped: a cell's trials run together), ``simulations`` (used in all),
  ``diverged`` and ``gradient_cost`` (simulations one gradient is counted as);
- ``falsification.md``: per requirement, controller and method, the falsification rate, the
  median simulations to falsify (over the falsified trials) and the median best robustness;
- ``falsification.png`` (unless ``plots=false``): the best robustness found against the
  simulations used, the median and the range over the trials, one line per method, one panel per
  requirement and controller.

``falsify.gradient_cost: auto`` measures it once per run (:func:`jaxugv.analysis.falsify.
measure_gradient_cost`) and keeps it in every cell's chunk, so a resumed run counts with the
same cost; a number fixes it (a run that must reproduce bit for bit across machines).
"""

from __future__ import annotations

import dataclasses
import logging
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import hydra
import jax
import numpy as np
from omegaconf import DictConfig

import jaxugv
from jaxugv.analysis import falsify as fz
from jaxugv.analysis.requirements import REQUIREMENTS, Requirement
from jaxugv.options import Options, boolean, choice, fail, integer, names, number, section
from jaxugv.results import store
from jaxugv.results.axes import csv_coordinates
from jaxugv.runtime.chunks import device_count, take_lanes
from jaxugv.runtime.host import run_job
from jaxugv.studies.build import StudyBatch, study_batch
from jaxugv.studies.config import Study, validate, validate_options
from jaxugv.studies.overrides import PARQUET_UNREAD, SHARDS_UNREAD, WORSTCASE_UNREAD, Keys
from jaxugv.studies.run import params_digest, prepare_host
from jaxugv.studies.worstcase import all_lanes

log = logging.getLogger(__name__)

_SEARCH = fz.Search._field_defaults
TABLE = "falsification.csv"
REPORT = "falsification.md"
FIGURE = "falsification.png"
#: Chunk outputs of this layout (in the store's fingerprint: older run dirs are not resumed).
CHUNK_FORMAT = 1
TRIAL_COLUMNS = (
    "method", "trial", "falsified", "simulations_to_falsify", "best_robustness", "wall_s",
    "simulations", "diverged", "gradient_cost",
)  # fmt: skip


@dataclass(frozen=True)
class FalsifyOptions(Options):
    """The ``falsify`` keys (conf/falsify.yaml): the protocol, the requirements, the search."""

    GROUP = "falsify"
    trials: int = 10  # independent trials per (requirement, controller, method)
    budget: int = 1500  # simulations per trial
    methods: tuple = fz.METHODS
    requirements: tuple = REQUIREMENTS
    thresholds: dict = dataclasses.field(
        default_factory=lambda: {
            "safety": [0.003, 0.048],
            "settling": [3.95, 4.3],
            "heading": [0.17, 0.21],
        }
    )  # d_safe (m), eps (m), theta_max (rad): a number or a list of them per requirement
    settle_time: float = 2.0  # T_s of settling and heading (s)
    seed: int = 0  # trial t of every method draws from default_rng([seed, t])
    gradient_cost: float | str = "auto"  # simulations a gradient counts as; auto: measured
    intervals: int = _SEARCH["intervals"]
    shared: bool = _SEARCH["shared"]
    tau: dict = dataclasses.field(
        default_factory=lambda: {"safety": 0.002, "settling": 0.0, "heading": 0.0}
    )  # gradient: smoothing of each requirement's min / max, in its units (0: the sub-gradient)
    restarts: int = _SEARCH["restarts"]
    patience: int = _SEARCH["patience"]
    learning_rate: float = _SEARCH["learning_rate"]
    random_batch: int = _SEARCH["random_batch"]
    cma_sigma: float = _SEARCH["cma_sigma"]
    eval_batch: int = _SEARCH["eval_batch"]

    def __post_init__(self):
        key = self.key
        for name in ("trials", "budget", "intervals", "restarts", "random_batch", "eval_batch"):
            self._set(name, integer(key(name), getattr(self, name), minimum=1))
        self._set("seed", integer(key("seed"), self.seed, minimum=0))
        self._set("patience", integer(key("patience"), self.patience, minimum=0))
        self._set("methods", names(key("methods"), self.methods, fz.METHODS))
        self._set("requirements", names(key("requirements"), self.requirements, REQUIREMENTS))
        if not isinstance(self.thresholds, dict):
            fail(key("thresholds"), self.thresholds, "must be a mapping {requirement: threshold}")
        for name in self.requirements:
            values = self.thresholds.get(name)
            values = values if isinstance(values, list | tuple) else [values]
            for v in values:
                number(f"{key('thresholds')}.{name}", v, positive=True)
        self._set("settle_time", number(key("settle_time"), self.settle_time, nonneg=True))
        if self.gradient_cost != "auto":
            self._set("gradient_cost", number(key("gradient_cost"), self.gradient_cost))
            if self.gradient_cost < 1:
                fail(key("gradient_cost"), self.gradient_cost, "must be auto or a number >= 1")
        for name in ("learning_rate", "cma_sigma"):
            self._set(name, number(key(name), getattr(self, name), positive=True))
        if not isinstance(self.tau, dict):
            fail(key("tau"), self.tau, "must be a mapping {requirement: tau >= 0}")
        for name, value in self.tau.items():
            choice(key("tau"), name, REQUIREMENTS)
            number(f"{key('tau')}.{name}", value, nonneg=True)
        self._set("shared", boolean(key("shared"), self.shared))
        for name, package in fz.NEEDS.items():
            if name in self.methods and not _installed(package):
                fail(key("methods"), list(self.methods),
                     f"method {name!r} needs the {package!r} package: pip install"
                     ' "jaxugv[falsify]" (or leave it out)')  # fmt: skip

    def search(self, requirement: str) -> fz.Search:
        """The search settings of ``requirement`` (its ``tau``; a requirement the mapping does
        not name: the exact sub-gradient)."""
        fields = {f: getattr(self, f) for f in fz.Search._fields if f != "tau"}
        return fz.Search(**fields, tau=float(self.tau.get(requirement, 0.0)))

    def requirement_list(self) -> list[Requirement]:
        """Every requirement instance: each name, each of its thresholds, in config order."""
        out = []
        for name in self.requirements:
            values = self.thresholds[name]
            for v in values if isinstance(values, list | tuple) else [values]:
                settle = 0.0 if name == "safety" else self.settle_time
                out.append(Requirement(name, float(v), settle))
        return out


def _installed(package: str) -> bool:
    import importlib.util

    return importlib.util.find_spec(package) is not None


def validate_falsify(cfg: dict, study: Study) -> FalsifyOptions:
    """The ``falsify`` options of ``cfg``, checked against the study."""
    section(cfg, "falsify", FalsifyOptions.keys(), "falsify.yaml")
    opts = FalsifyOptions.from_config(cfg)
    if "safety" in opts.requirements and study.n_agents < 2:
        fail("falsify.requirements", list(opts.requirements),
             f"safety needs n_agents >= 2 (n_agents = {study.n_agents})")  # fmt: skip
    if opts.settle_time > study.t_stop:
        fail("falsify.settle_time", opts.settle_time, f"must be <= t_stop = {study.t_stop}")
    if opts.intervals > study.n_steps + 1:
        fail("falsify.intervals", opts.intervals,
             f"at most one interval per sample ({study.n_steps + 1} samples)")  # fmt: skip
    return opts


# --------------------------------------------------------------------- the cells
def lane_params(batch: StudyBatch, lane: int) -> jaxugv.ScenarioParams:
    """The parameters of one distinct lane, every field without the lane axis."""
    one = all_lanes(take_lanes(batch.params, np.array([lane])), 1)
    return jax.tree.map(lambda a: np.asarray(a)[0], one)


def cells(batch: StudyBatch, opts: FalsifyOptions) -> list[tuple[Requirement, int, str]]:
    """``(requirement, lane, method)`` of every cell, in the order they are run and stored."""
    lanes = range(len(batch.first))
    return [(r, lane, m) for r in opts.requirement_list() for lane in lanes for m in opts.methods]


def _manifest(batch: StudyBatch, opts: FalsifyOptions) -> dict:
    return {
        "config": {
            "study": dataclasses.asdict(batch.study),
            "falsify": opts.as_dict(),
            "params": params_digest(batch.params),
            "jaxugv": jaxugv.__version__,
            "kind": "falsify",
            "chunk_format": CHUNK_FORMAT,
        },
        "n_lanes": len(cells(batch, opts)),
        "chunk_size": 1,
    }


def _gradient_cost(opts, run_store, box_of, n_cells) -> float:
    """The simulations a gradient counts as: the configured number, a resumed run's, or
    measured now."""
    if opts.gradient_cost != "auto":
        return float(opts.gradient_cost)
    if "gradient" not in opts.methods:
        return float("nan")
    for index in range(n_cells):
        done = run_store.skip(index)
        if done is not None:
            run_store.resumed.remove(index)  # looked at, not yet served
            return float(done["gradient_cost"][0])
    box = box_of(0)
    rows = box.rows_per_call(opts.trials * opts.restarts)  # the gradient method's calls
    cost = fz.measure_gradient_cost(box, rows)
    log.info("a gradient costs %.2f forward simulations (measured, %d rows a call)", cost, rows)
    return cost


def run_cells(batch, opts: FalsifyOptions, run_store, n_devices: int) -> list[dict]:
    """Every cell's :class:`~jaxugv.analysis.falsify.Trials` (as a dict), computed or resumed."""
    todo = cells(batch, opts)
    boxes = {}

    def box_of(index):
        req, lane, _ = todo[index]
        if (req, lane) not in boxes:
            params, search = lane_params(batch, lane), opts.search(req.name)
            boxes[(req, lane)] = fz.BlackBox(batch.problem, params, req, batch.study.Ts, search,
                                             n_devices)  # fmt: skip
        return boxes[(req, lane)]

    cost = _gradient_cost(opts, run_store, box_of, len(todo))
    outs = []
    for index, (req, lane, method) in enumerate(todo):
        done = run_store.skip(index)
        if done is None:
            t0 = time.perf_counter()
            trials = fz.run_trials(box_of(index), method, opts.trials, opts.budget, opts.seed, cost)
            done = {**trials._asdict(), "gradient_cost": np.full(opts.trials, cost)}
            run_store.save(index, np.array([index]), done)
            log.info("%-22s %-20s %-9s falsified %2d/%d  median best %.4g  (%.1f s)",
                     label(req), _controller(batch, lane), method, int(trials.falsified.sum()),
                     opts.trials, np.median(trials.best), time.perf_counter() - t0)  # fmt: skip
        outs.append(done)
    return outs


# --------------------------------------------------------------------- tables and figure
def label(req: Requirement) -> str:
    """``settling 3.8 after 2 s``-like name of a requirement instance."""
    after = f" after {req.settle_time:g} s" if req.name != "safety" else ""
    return f"{req.name} {req.threshold:g}{after}"


def _controller(batch: StudyBatch, lane: int) -> str:
    return batch.points[int(batch.first[lane])].label.rsplit("_p", 1)[0]


def csv_rows(batch: StudyBatch, opts: FalsifyOptions, outs: list[dict]) -> list[dict]:
    """One row per trial of every cell (module docstring)."""
    rows = []
    for (req, lane, method), out in zip(cells(batch, opts), outs):
        point = batch.points[int(batch.first[lane])]
        head = {"requirement": req.name, "threshold": req.threshold,
                "settle_time": req.settle_time,
                **csv_coordinates(point.columns, batch.columns),
                "controller": _controller(batch, lane)}  # fmt: skip
        for t in range(opts.trials):
            at = float(out["simulations_to_falsify"][t])
            rows.append({
                **head, "method": method, "trial": t, "falsified": bool(out["falsified"][t]),
                "simulations_to_falsify": "" if np.isnan(at) else at,
                "best_robustness": float(out["best"][t]), "wall_s": float(out["wall_s"][t]),
                "simulations": float(out["simulations"][t]),
                "diverged": bool(out["diverged"][t]),
                "gradient_cost": float(out["gradient_cost"][t]),
            })  # fmt: skip
    return rows


def csv_columns(batch: StudyBatch) -> tuple[str, ...]:
    return ("requirement", "threshold", "settle_time", *batch.columns, "controller",
            *TRIAL_COLUMNS)  # fmt: skip


def summary(batch: StudyBatch, opts: FalsifyOptions, outs: list[dict]) -> list[dict]:
    """Per cell: requirement, controller, method, falsified count, median simulations to
    falsify (nan: none), median best robustness."""
    out = []
    for (req, lane, method), o in zip(cells(batch, opts), outs):
        at = o["simulations_to_falsify"][o["falsified"]]
        out.append({
            "requirement": label(req), "controller": _controller(batch, lane),
            "method": method, "falsified": int(o["falsified"].sum()), "trials": opts.trials,
            "median_simulations": float(np.median(at)) if at.size else float("nan"),
            "median_best": float(np.median(o["best"])),
        })  # fmt: skip
    return out


def report(batch: StudyBatch, opts: FalsifyOptions, outs: list[dict], wall: float) -> str:
    """The markdown table of :func:`summary`, with the protocol's settings."""
    cost = next((float(o["gradient_cost"][0]) for o in outs), float("nan"))
    lines = [
        "# Falsification (ARCH-COMP protocol)",
        "",
        f"{opts.trials} trials per requirement, controller and method; a budget of"
        f" {opts.budget} simulations per trial; a gradient counts as {cost:.2f} simulations."
        f" Disturbance: {opts.intervals} piecewise-constant intervals,"
        f" {'shared' if opts.shared else 'per agent'}, |w_i| <= w_bar_i."
        f" {len(batch.first)} controller(s), {batch.study.n_agents} agent(s),"
        f" t_stop = {batch.study.t_stop:g} s. Wall time {wall:.0f} s (resumed cells not counted).",
        "",
        "| requirement | controller | method | falsified | median simulations to falsify"
        " | median best robustness |",
        "|---|---|---|---:|---:|---:|",
    ]
    for s in summary(batch, opts, outs):
        sims = "-" if np.isnan(s["median_simulations"]) else f"{s['median_simulations']:.0f}"
        rate = f"{s['falsified']}/{s['trials']}"
        lines.append(f"| {s['requirement']} | {s['controller']} | {s['method']} | {rate} |"
                     f" {sims} | {s['median_best']:.4g} |")  # fmt: skip
    return "\n".join(lines) + "\n"


def figure(batch: StudyBatch, opts: FalsifyOptions, outs: list[dict]):
    """Best robustness found against simulations used: median (line) and range (band) over the
    trials, one line per method, one panel per requirement (rows) and controller (columns)."""
    import matplotlib.pyplot as plt

    reqs, n_lanes = opts.requirement_list(), len(batch.first)
    fig, axes = plt.subplots(len(reqs), n_lanes, figsize=(4.5 * n_lanes, 3.2 * len(reqs)),
                             squeeze=False, sharex=True)  # fmt: skip
    sims = np.arange(1, opts.budget + 1)
    for (req, lane, method), o in zip(cells(batch, opts), outs):
        ax = axes[reqs.index(req), lane]
        curve = np.where(np.isneginf(o["best_so_far"]), np.nan, o["best_so_far"])
        curve = np.where(np.isposinf(curve), np.nan, curve)
        with warnings.catch_warnings():  # a sample where no trial has a value yet: nan
            warnings.simplefilter("ignore", RuntimeWarning)
            med = np.nanmedian(curve, axis=0)
            lo, hi = np.nanmin(curve, axis=0), np.nanmax(curve, axis=0)
        line = ax.plot(sims, med, lw=1.4, label=method)[0]
        ax.fill_between(sims, lo, hi, color=line.get_color(), alpha=0.15, lw=0)
        ax.axhline(0.0, color="k", lw=0.8)
        ax.set_title(f"{label(req)}, {_controller(batch, lane)}", fontsize=9)
        ax.set_xscale("log")
        ax.grid(True, alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("simulations")
    for ax in axes[:, 0]:
        ax.set_ylabel("best robustness")
    axes[0, 0].legend(fontsize=8)
    fig.tight_layout()
    return fig


# --------------------------------------------------------------------- the study
def run(cfg: dict, out_dir: Path) -> dict:
    """Validate ``cfg`` (before anything is compiled), run every cell through the results
    store of ``out_dir`` (resuming finished cells), write the files of the module docstring."""
    study = validate(cfg)
    opts = validate_falsify(cfg, study)
    run_opts = validate_options(cfg)
    prepare_host(run_opts)
    out_dir = Path(out_dir)
    batch = study_batch(study)
    n_devices = device_count(run_opts.devices)
    run_store = store.RunStore(out_dir, _manifest(batch, opts), resume=run_opts.resume)
    log.info("falsification: %d requirement(s) x %d controller(s) x %d method(s), %d trials of"
             " at most %d simulations", len(opts.requirement_list()), len(batch.first),
             len(opts.methods), opts.trials, opts.budget)  # fmt: skip
    t0 = time.perf_counter()
    outs = run_cells(batch, opts, run_store, n_devices)
    wall = time.perf_counter() - t0
    rows = csv_rows(batch, opts, outs)
    store.write_csv(out_dir / TABLE, rows, csv_columns(batch))
    text = report(batch, opts, outs, wall)
    store.atomic_write(out_dir / REPORT, lambda fh: fh.write(text), binary=False)
    log.info("\n%s", text)
    if run_opts.plots:
        from jaxugv.viz import plotting

        plotting.save(figure(batch, opts, outs), out_dir / FIGURE)
    return {"study": study, "batch": batch, "rows": rows, "cells": outs, "wall_s": wall,
            "summary": summary(batch, opts, outs), "resumed": list(run_store.resumed)}  # fmt: skip


KEYS = Keys(
    "falsify.py",
    unread={
        **WORSTCASE_UNREAD,
        **SHARDS_UNREAD,
        **PARQUET_UNREAD,
        **dict.fromkeys(
            ("chunk_size", "record_every", "max_plots", "animate", "max_animations", "progress"),
            "a falsification stores one cell a chunk and draws one figure",
        ),
    },
)


@hydra.main(config_path="../conf", config_name="falsify", version_base="1.3")
def main(cfg: DictConfig) -> None:
    run_job(run, cfg, log, KEYS)
