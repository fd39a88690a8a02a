"""Monte-Carlo statistics across disturbance seeds, per study point and agent (numpy only).

A *group* is the set of points whose coordinates agree except ``seed`` (and the bookkeeping
``point``, ``run``). For every group, agent and metric the values over the group's seeds are
summarised: ``n_total`` seeds, ``n_diverged`` (status ``diverged``: excluded from every statistic
and counted), ``n_used``, mean, sample std (``ddof=1``), quantiles (linear interpolation, as
``numpy.quantile``) and a percentile-bootstrap confidence interval of the mean. The bootstrap draws
``n_boot`` resamples of the ``n_used`` valid values with replacement, all at once, from
``numpy.random.default_rng([boot_seed, group])``: reproducible, and independent of the other
groups. Failure rates: ``failure_rate`` per agent, ``point_failure_rate`` = share of seeds where
any agent diverged.
"""

from __future__ import annotations

import warnings

import numpy as np

from jaxugv._types import DIVERGED
from jaxugv.results.axes import SPEC_COLUMNS, csv_coordinates
from jaxugv.results.store import StudyResults

#: Metrics summarised by default besides every ``err_*`` the results hold (the model's).
STAT_METRICS = ("consumption", "min_distance", "discrepancy")
QUANTILES = (0.05, 0.5, 0.95)
_STAT_COLUMNS = (
    "n_total",
    "n_diverged",
    "n_used",
    "failure_rate",
    "point_failure_rate",
    "mean",
    "std",
    "q05",
    "q50",
    "q95",
    "ci_low",
    "ci_high",
)


def mc_columns(coordinate_columns=SPEC_COLUMNS) -> tuple[str, ...]:
    """Columns of ``montecarlo.csv``: the coordinate columns but ``seed``, then the statistics."""
    coords = [c for c in coordinate_columns if c != "seed"]
    return (*coords, "study", "agent", "metric", *_STAT_COLUMNS)


#: Columns of ``montecarlo.csv`` for the SPEC §9 axes.
MC_COLUMNS = mc_columns()


def stat_metrics(results: StudyResults) -> tuple[str, ...]:
    """The metrics summarised by default: the results' ``err_*`` (the study model's errors,
    in state order) and :data:`STAT_METRICS`."""
    errors = tuple(m for m in results.metrics if m.startswith("err_"))
    return (*errors, *STAT_METRICS)


_NOT_GROUPED = ("seed", "point", "run", "n_agents")


def group_points(coords: dict[str, np.ndarray]) -> list[np.ndarray]:
    """Point indices of each group (coordinates equal but for the seed), first-seen order.

    A group keeps one point per distinct seed: the ideal scenario (no seed) is one sample, not
    one copy per seed of the study.
    """
    names = [k for k in coords if k not in _NOT_GROUPED]
    groups: dict[tuple, dict[int, int]] = {}
    for i in range(len(coords["seed"])):
        # repr: nan == nan for the APF-off coordinate
        key = tuple(repr(coords[k][i].item()) for k in names)
        groups.setdefault(key, {}).setdefault(int(coords["seed"][i]), i)
    return [np.asarray(list(g.values())) for g in groups.values()]


def bootstrap_mean_ci(
    values: np.ndarray, valid: np.ndarray, *, n_boot: int, confidence: float, rng
) -> tuple[np.ndarray, np.ndarray]:
    """Percentile-bootstrap CI ``(low [C], high [C])`` of the mean of each column of ``[S, C]``.

    Column ``c`` resamples its ``k_c`` valid values: indices ``floor(U k_c)`` into the valid
    values packed first, ``U ~ U[0, 1)`` of shape ``[n_boot, S, C]``; draws ``j >= k_c`` are masked.
    """
    S, C = values.shape
    order = np.argsort(~valid, axis=0, kind="stable")  # valid rows first, per column
    packed = np.take_along_axis(values, order, axis=0)
    k = valid.sum(axis=0)
    idx = np.floor(rng.random((n_boot, S, C)) * k).astype(np.int64)
    idx = np.minimum(idx, np.maximum(k - 1, 0))
    draws = packed[idx, np.arange(C)[None, None, :]]  # [n_boot, S, C]
    used = np.arange(S)[None, :, None] < k[None, None, :]
    with np.errstate(invalid="ignore", divide="ignore"):
        means = np.where(used, draws, 0.0).sum(axis=1) / k  # [n_boot, C]
    alpha = (1.0 - confidence) / 2.0
    low, high = np.quantile(means, [alpha, 1.0 - alpha], axis=0)
    none = k == 0
    return np.where(none, np.nan, low), np.where(none, np.nan, high)


def seed_statistics(
    values: np.ndarray,
    valid: np.ndarray,
    *,
    n_boot: int = 2000,
    confidence: float = 0.95,
    rng=None,
) -> dict[str, np.ndarray]:
    """Statistics ``{name: [C]}`` of the valid entries of each column of ``values [S, C]``."""
    values = np.asarray(values, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool)
    rng = np.random.default_rng(0) if rng is None else rng
    masked = np.where(valid, values, np.nan)
    n_used = valid.sum(axis=0)
    with warnings.catch_warnings():  # all-diverged columns: nan; inf values (no neighbour): nan std
        warnings.simplefilter("ignore", RuntimeWarning)
        out = {
            "n_used": n_used,
            "mean": np.nanmean(masked, axis=0),
            "std": np.where(n_used > 1, np.nanstd(masked, axis=0, ddof=1), np.nan),
        }
        q = np.nanquantile(masked, QUANTILES, axis=0)
        out["ci_low"], out["ci_high"] = bootstrap_mean_ci(
            values, valid, n_boot=n_boot, confidence=confidence, rng=rng
        )
    for name, row in zip(("q05", "q50", "q95"), q):
        out[name] = row
    return out


def statistics_table(
    results: StudyResults,
    metrics=None,
    *,
    n_boot: int = 2000,
    confidence: float = 0.95,
    boot_seed: int = 0,
) -> list[dict]:
    """Tidy rows (:func:`mc_columns`): one per group, agent and metric (``metrics``: default
    :func:`stat_metrics`)."""
    metrics = stat_metrics(results) if metrics is None else metrics
    status = np.asarray(results.metrics["status"])
    present = np.arange(status.shape[1])[None, :] < results.agent_counts[:, None]  # not padding
    rows = []
    for g, points in enumerate(group_points(results.coords)):
        diverged = status[points] == DIVERGED  # [S, N]
        n_total = len(points)
        point_failure = float(np.mean(diverged.any(axis=1)))
        rng = np.random.default_rng([boot_seed, g])
        first = results.points[points[0]]
        for metric in metrics:
            stats = seed_statistics(
                results.metrics[metric][points],
                ~diverged & present[points],
                n_boot=n_boot,
                confidence=confidence,
                rng=rng,
            )
            for agent in range(status.shape[1]):
                coords = csv_coordinates(first)
                del coords["seed"]  # the statistics run across the seeds
                row = {
                    **coords,
                    "study": first.get("study", ""),
                    "agent": agent,
                    "metric": metric,
                    "n_total": n_total,
                    "n_diverged": int(diverged[:, agent].sum()),
                    "failure_rate": float(diverged[:, agent].mean()),
                    "point_failure_rate": point_failure,
                }
                for name, value in stats.items():
                    row[name] = int(value[agent]) if name == "n_used" else float(value[agent])
                rows.append(row)
    return rows
