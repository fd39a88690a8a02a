"""Monte-Carlo statistics across disturbance seeds, per study point and agent (numpy only).

A *group* is the set of points whose coordinates agree except ``seed`` (and the bookkeeping
``point``, ``run``). For every group, agent and metric the values over the group's seeds are
summarised: ``n_total`` seeds, ``n_diverged`` (status ``diverged``: excluded from every statistic
and counted), ``n_used``, mean, sample std (``ddof=1``), quantiles (linear interpolation, as
``numpy.quantile``) and a percentile-bootstrap confidence interval of the mean
(:func:`bootstrap_mean_ci`). The bootstrap of a group draws ``n_boot`` resamples with replacement
from ``numpy.random.default_rng([boot_seed, group])``, one set of uniform draws shared by all the
group's metrics and agents (each resamples its own valid values): reproducible, independent of
the other groups, and in batches whose memory does not grow with the seeds. Failure rates:
``failure_rate`` per agent, ``point_failure_rate`` = share of seeds where any agent diverged.

Everything is grouped by index arrays (:func:`jaxugv.results.axes.unique_rows`): the cost is
that of the arrays, with a Python loop over groups only, never over points.
"""

from __future__ import annotations

import warnings

import numpy as np

from jaxugv._types import DIVERGED
from jaxugv.results.axes import SPEC_COLUMNS, csv_coordinates, unique_rows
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

    A group keeps one point per distinct seed (its first): the ideal scenario (no seed) is one
    sample, not one copy per seed of the study.
    """
    names = [k for k in coords if k not in _NOT_GROUPED]
    _, group = unique_rows([coords[k] for k in names])  # every point's group, first-seen order
    kept, _ = unique_rows([group, coords["seed"]])  # the first point of each (group, seed)
    kept = kept[np.argsort(group[kept], kind="stable")]  # by group, first-seen within it
    return np.split(kept, np.flatnonzero(np.diff(group[kept])) + 1)


#: Most uniform draws held at once by :func:`bootstrap_mean_ci` (8 bytes each: 128 MiB).
BOOT_BATCH = 2**24


def bootstrap_mean_ci(
    values: np.ndarray,
    valid: np.ndarray,
    *,
    n_boot: int,
    confidence: float,
    rng,
    max_draws: int = BOOT_BATCH,
) -> tuple[np.ndarray, np.ndarray]:
    """Percentile-bootstrap CI ``(low [C], high [C])`` of the mean of each column of ``[S, C]``.

    Resample ``b`` uses the uniform draws ``U_b [S]`` (``rng.random``, row ``b`` of
    ``[n_boot, S]``), shared by the columns: column ``c`` with ``k_c`` valid values (packed
    first) takes the values ``floor(U_bj k_c)``, ``j < k_c``, and its resample mean is
    ``counts_b @ packed_c / k_c``. The rows are drawn ``max_draws // S`` at a time (the same
    stream as one draw), so the memory is bounded whatever ``S`` and ``n_boot``.
    """
    S, C = values.shape
    order = np.argsort(~valid, axis=0, kind="stable")  # valid rows first, per column
    packed = np.take_along_axis(np.where(valid, values, 0.0), order, axis=0)
    k = valid.sum(axis=0)
    means = np.empty((n_boot, C))
    rows = max(1, max_draws // max(S, 1))
    for start in range(0, n_boot, rows):
        u = rng.random((min(rows, n_boot - start), S))
        for size in np.unique(k[k > 0]):
            cols = np.flatnonzero(k == size)
            idx = np.minimum((u[:, :size] * size).astype(np.int64), size - 1)
            offset = np.arange(len(u))[:, None] * size
            counts = np.bincount((idx + offset).ravel(), minlength=len(u) * size)
            counts = counts.reshape(len(u), size).astype(np.float64)
            means[start : start + len(u), cols] = counts @ packed[:size, cols] / size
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
    metrics = stat_metrics(results) if metrics is None else tuple(metrics)
    status = np.asarray(results.metrics["status"])
    N, M = status.shape[1], len(metrics)
    present = np.arange(N)[None, :] < results.agent_counts[:, None]  # not padding
    rows = []
    for g, points in enumerate(group_points(results.coords)):
        diverged = status[points] == DIVERGED  # [S, N]
        n_total = len(points)
        point_failure = float(np.mean(diverged.any(axis=1)))
        values = np.stack([results.metrics[m][points] for m in metrics], axis=1)  # [S, M, N]
        valid = np.broadcast_to((~diverged & present[points])[:, None, :], values.shape)
        stats = seed_statistics(
            values.reshape(n_total, M * N),
            valid.reshape(n_total, M * N),
            n_boot=n_boot,
            confidence=confidence,
            rng=np.random.default_rng([boot_seed, g]),
        )
        first = results.take(points[:1]).points[0]
        coords = {**csv_coordinates(first), "study": first.get("study", "")}
        del coords["seed"]  # the statistics run across the seeds
        for m, metric in enumerate(metrics):
            for agent in range(N):
                row = {
                    **coords,
                    "agent": agent,
                    "metric": metric,
                    "n_total": n_total,
                    "n_diverged": int(diverged[:, agent].sum()),
                    "failure_rate": float(diverged[:, agent].mean()),
                    "point_failure_rate": point_failure,
                }
                for name, value in stats.items():
                    v = value[m * N + agent]
                    row[name] = int(v) if name == "n_used" else float(v)
                rows.append(row)
    return rows
