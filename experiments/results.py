"""Tidy results: one row per (study point, agent), written atomically (SPEC §9 columns first)."""

from __future__ import annotations

import csv
import math
import os
import tempfile
from pathlib import Path

import numpy as np

from experiments.build import StudyPoint
from jaxugv import STATUS_NAMES

COLUMNS = (
    "scenario",
    "gamma",
    "apf_radius",
    "apf_intensity",
    "seed",
    "agent",
    "err_x",
    "err_v",
    "err_theta",
    "consumption",
    "min_distance",
    "status",
    "study",
    "point",
    "consumption_time",
    "close_samples",
    "discrepancy",
    "newton_iters_max",
    "newton_iters_mean",
    "residual_max",
)
_COORDINATES = (
    "scenario",
    "gamma",
    "apf_radius",
    "apf_intensity",
    "seed",
    "agent",
    "study",
    "point",
    "status",
)
_METRICS = tuple(c for c in COLUMNS if c not in _COORDINATES)  # float columns from summarise


def metrics_rows(points: list[StudyPoint], metrics: dict[str, np.ndarray]) -> list[dict]:
    """Rows from batched metrics ``{name: [B, N]}``; ``gamma`` is ``inf`` for plain NMPC."""
    metrics = {k: np.asarray(v) for k, v in metrics.items()}
    rows = []
    for b, point in enumerate(points):
        for agent in range(metrics["status"].shape[1]):
            row = {
                "scenario": point.scenario,
                "gamma": point.gamma,
                "apf_radius": "" if point.apf_radius is None else point.apf_radius,
                "apf_intensity": "" if point.apf_intensity is None else point.apf_intensity,
                "seed": "" if point.seed is None else point.seed,
                "agent": agent,
                "point": point.index,
                "study": point.study,
                "status": STATUS_NAMES[int(metrics["status"][b, agent])],
            }
            row.update({k: float(metrics[k][b, agent]) for k in _METRICS})
            rows.append(row)
    return rows


def _format(value) -> str:
    if isinstance(value, float):
        return "inf" if math.isinf(value) and value > 0 else repr(value)
    return str(value)


def write_csv(path: Path, rows: list[dict]) -> None:
    """Write ``rows`` to ``path`` atomically (temp file in the same folder, then rename)."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=COLUMNS)
            writer.writeheader()
            for row in rows:
                writer.writerow({k: _format(row[k]) for k in COLUMNS})
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def read_csv(path: Path) -> list[dict]:
    """Read a ``metrics.csv`` back (values as strings)."""
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))
