"""``python experiments/montecarlo.py [KEY=VALUE ...]``: the study grid over many disturbance seeds.

``seeds=n`` (seeds ``0..n-1``) or ``seed_list=[...]`` becomes the ``seed`` axis of the study of
:mod:`jaxugv.studies.run` (metrics-only, chunked through the results store, so a rerun with
``hydra.run.dir=DIR`` resumes). Writes, besides ``metrics.csv`` and ``results.npz``,
``montecarlo.csv`` (statistics per point, agent and metric across seeds, diverged runs excluded
and counted: :mod:`jaxugv.analysis.montecarlo`) and figures against gamma
(:mod:`jaxugv.viz.mc_plots`).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import hydra
import numpy as np
from omegaconf import DictConfig

from jaxugv import DIVERGED
from jaxugv.analysis.montecarlo import mc_columns, statistics_table
from jaxugv.results import axes as ax
from jaxugv.results import store
from jaxugv.results.store import StudyResults
from jaxugv.runtime.host import run_job
from jaxugv.studies import run as run_study
from jaxugv.studies.config import MonteCarloOptions, validate_montecarlo, validate_options
from jaxugv.studies.overrides import WORSTCASE_UNREAD, Keys

log = logging.getLogger(__name__)


STATISTICS = "montecarlo.json"  # a run's statistics options, read by ``merge --stats``


def statistics_options(mc: MonteCarloOptions) -> dict:
    """The keys the statistics of :func:`write_statistics` depend on."""
    return {"n_boot": mc.n_boot, "confidence": mc.confidence, "boot_seed": mc.boot_seed}


def write_statistics(out_dir: Path, results: StudyResults, options: dict) -> list[dict]:
    """``montecarlo.csv``: :func:`jaxugv.analysis.montecarlo.statistics_table` of ``results``
    with ``options`` (:func:`statistics_options`); returns its rows."""
    table = statistics_table(results, **options)
    columns = [c for c in results.coords if c in ax.BY_COLUMN]
    store.write_csv(Path(out_dir) / "montecarlo.csv", table, mc_columns(columns))
    return table


def run(cfg: dict, out_dir: Path) -> dict:
    """Validate ``cfg``, run the grid over the seeds, write ``montecarlo.csv`` and figures.

    A shard (``num_shards > 1``) writes its per-rollout results and ``montecarlo.json`` (the
    statistics options) only: the statistics are those of the merged shards
    (``jaxugv-merge OUT 'DIR/*' --stats``)."""
    mc = validate_montecarlo(cfg)  # before anything is compiled (the study keys: in run)
    sharded = validate_options(cfg).num_shards > 1
    study_cfg = dict(cfg, seed=list(mc.seeds), plots=False)
    result = run_study.run(study_cfg, out_dir)
    options = statistics_options(mc)
    store.write_json(Path(out_dir) / STATISTICS, options)
    if sharded:
        log.info("shard: statistics after the merge (jaxugv-merge --stats)")
        return {**result, "table": None, "montecarlo": mc}
    start = time.perf_counter()
    table = write_statistics(Path(out_dir), result["results"], options)
    phases = {**result["phases"], "statistics": time.perf_counter() - start}
    columns = [c for c in result["results"].coords if c in ax.BY_COLUMN]
    lanes = result["results"].take(result["lanes"])  # each distinct run once
    diverged = np.any(lanes.metrics["status"] == DIVERGED, axis=1)
    log.info(
        "%d seeds: statistics of %d points x %d agents in montecarlo.csv; %d of %d runs diverged "
        "(excluded from the statistics, counted in n_diverged)",
        len(mc.seeds),
        len({tuple(r[c] for c in columns if c != "seed") + (r["study"],) for r in table}),
        lanes.n_agents,
        int(diverged.sum()),
        lanes.n_points,
    )
    if mc.mc_plots:
        start = time.perf_counter()
        write_figures(Path(out_dir), lanes)
        phases["figures"] = time.perf_counter() - start
    log.info("phases: %s", ", ".join(f"{k} {v:.2f} s" for k, v in phases.items()))
    return {**result, "table": table, "montecarlo": mc, "phases": phases}


def _abs_valid(results: StudyResults, metric: str) -> np.ndarray:
    ok = results.metrics["status"] != DIVERGED
    return (
        np.abs(results.metrics[metric][ok])
        if metric.startswith("err")
        else results.metrics[metric][ok]
    )


def write_figures(out_dir: Path, lanes: StudyResults) -> None:
    """Distributions (pooled over seeds, agents, APF settings) and failure rate against gamma."""
    from jaxugv.viz import mc_plots

    robust = lanes.select(scenario="robust")
    gammas = sorted(set(robust.coords["gamma"].tolist()))
    per_gamma = [robust.select(gamma=g) for g in gammas]
    plain = {s: lanes.select(scenario=s) for s in ("nominal", "ideal")}
    plain = {s: r for s, r in plain.items() if r.n_points}
    errors = [m for m in lanes.metrics if m.startswith("err_")]
    for metric in (*errors, "consumption"):
        name = f"|{metric}|" if metric.startswith("err") else metric
        fig = mc_plots.plot_distribution_vs_gamma(
            gammas,
            [_abs_valid(r, metric) for r in per_gamma],
            name,
            baselines={s: _abs_valid(r, metric) for s, r in plain.items()},
            title=f"{name}: robust NMPC across seeds (diverged runs excluded)",
        )
        mc_plots.save(fig, out_dir / f"mc_{metric}_vs_gamma.png")
    if gammas:
        rates = {"robust": [np.mean(np.any(r.metrics["status"] == DIVERGED, 1)) for r in per_gamma]}
        mc_plots.save(mc_plots.plot_failure_rate(gammas, rates), out_dir / "mc_failure_rate.png")


KEYS = Keys(
    "montecarlo.py",
    unread={
        "seed": "its seeds are seeds=n (0..n-1) or seed_list=[...]",
        **WORSTCASE_UNREAD,
    },
    exclusive=(("seeds", "seed_list"), ("seed_start", "seed_list")),
)


@hydra.main(config_path="../conf", config_name="montecarlo", version_base="1.3")
def main(cfg: DictConfig) -> None:
    run_job(run, cfg, log, KEYS)
