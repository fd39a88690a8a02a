"""Tidy results: one row per (study point, agent), written atomically (SPEC §9 columns first)."""

from __future__ import annotations

import csv
import dataclasses
from pathlib import Path

import numpy as np

from experiments.build import StudyPoint
from jaxugv import STATUS_NAMES, store
from jaxugv.store import CSV_COLUMNS

COLUMNS = CSV_COLUMNS  # SPEC §9's columns first (defined with the results store)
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
                **store.csv_coordinates(dataclasses.asdict(point)),
                "agent": agent,
                "point": point.index,
                "study": point.study,
                "status": STATUS_NAMES[int(metrics["status"][b, agent])],
            }
            row.update({k: float(metrics[k][b, agent]) for k in _METRICS})
            rows.append(row)
    return rows


def write_csv(path: Path, rows: list[dict]) -> None:
    """Write ``rows`` to ``path`` atomically (temp file in the same folder, then rename)."""
    store.write_csv(path, rows, COLUMNS)


def read_csv(path: Path) -> list[dict]:
    """Read a ``metrics.csv`` back (values as strings)."""
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))
