"""Tidy results files: ``metrics.csv`` written atomically (SPEC §9 columns first) and read back.

The rows come from :meth:`jaxugv.results.store.StudyResults.to_rows` and the columns from
:attr:`jaxugv.results.store.StudyResults.columns` (the model's ``err_*``, the study's swept axes).
"""

from __future__ import annotations

import csv
from pathlib import Path

from jaxugv.results import store
from jaxugv.results.store import CSV_COLUMNS

COLUMNS = CSV_COLUMNS  # the thesis model's columns with the SPEC §9 axes (jaxugv.results.store)


def write_csv(path: Path, rows: list[dict], columns=COLUMNS) -> None:
    """Write ``rows`` to ``path`` atomically (temp file in the same folder, then rename)."""
    store.write_csv(path, rows, columns)


def read_csv(path: Path) -> list[dict]:
    """Read a ``metrics.csv`` back (values as strings)."""
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))
