"""Tidy results: one row per (study point, agent), written atomically (SPEC §9 columns first)."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from experiments.build import StudyPoint
from jaxugv import STATUS_NAMES, store
from jaxugv.axes import SPEC_COLUMNS, csv_coordinates
from jaxugv.store import CSV_COLUMNS, csv_columns

COLUMNS = CSV_COLUMNS  # the thesis model's columns with the SPEC §9 axes (jaxugv.store)


def metrics_rows(
    points: list[StudyPoint], metrics: dict[str, np.ndarray], columns=SPEC_COLUMNS
) -> list[dict]:
    """Rows from batched metrics ``{name: [B, N]}`` with the coordinate ``columns``; ``gamma`` is
    ``inf`` for plain NMPC, a missing coordinate blank."""
    metrics = {k: np.asarray(v) for k, v in metrics.items()}
    rows = []
    for b, point in enumerate(points):
        coords = csv_coordinates(point.columns, columns)
        for agent in range(metrics["status"].shape[1]):
            row = {
                **coords,
                "agent": agent,
                "point": point.index,
                "study": point.study,
                "status": STATUS_NAMES[int(metrics["status"][b, agent])],
            }
            row.update({k: float(v[b, agent]) for k, v in metrics.items() if k != "status"})
            rows.append(row)
    return rows


def table_columns(metrics: dict, columns=SPEC_COLUMNS) -> tuple[str, ...]:
    """The ``metrics.csv`` columns of ``metrics`` with the coordinate ``columns``."""
    return csv_columns(list(metrics), columns)


def write_csv(path: Path, rows: list[dict], columns=COLUMNS) -> None:
    """Write ``rows`` to ``path`` atomically (temp file in the same folder, then rename)."""
    store.write_csv(path, rows, columns)


def read_csv(path: Path) -> list[dict]:
    """Read a ``metrics.csv`` back (values as strings)."""
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))
