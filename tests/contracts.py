"""Properties every study entry point owes, each written once (issue 26).

An entry point's test module subclasses a contract and supplies its case as a fixture of the
module (``sweep_point``, ``finished_study``), so the one test runs there on the module's own
studies and compiled shapes (``--dist loadfile`` keeps a module, and its fixtures, on one
worker): pandas' extension-array base tests are the model. The classes' names do not start
with ``Test``: pytest collects them only where a module subclasses them.

- :class:`SweepPointContract`: a point of a sweep run alone gives the numbers the sweep gave it.
- :class:`ResumeContract`: the rerun of a finished study computes nothing and writes its files
  again byte for byte.
- :class:`InterruptContract`: a study interrupted right after its first chunk reached the disk
  computes, when rerun, exactly the chunks that did not, and writes the uninterrupted files.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from jaxugv.results import store
from jaxugv.runtime import chunks

PHYSICS = ("err_x", "err_v", "err_theta", "consumption", "min_distance", "discrepancy")

#: run_chunked gathers each chunk it computes with this, right before its compiled call
TAKE_LANES = (chunks, "take_lanes")


# ----------------------------------------------------------------- a sweep point, run alone
@dataclass(frozen=True)
class SweepPoint:
    """One point of a finished sweep: its values there (``inside``: name -> array), how to run
    it alone (``solo(out_dir)``, the same names) and the tolerance: ``0`` (bit for bit) where
    the solo run solves the point as the sweep did, whatever the batch width; else the case's
    own, derived where it is set."""

    inside: Mapping[str, np.ndarray]
    solo: Callable[[Path], Mapping[str, np.ndarray]]
    rtol: float = 0.0


def point_metrics(result: dict, index: int, keys=PHYSICS) -> dict[str, np.ndarray]:
    """The physical metrics and the status of study point ``index`` of a ``run()`` result."""
    metrics = result["results"].metrics
    return {k: np.asarray(metrics[k][index]) for k in (*keys, "status")}


class SweepPointContract:
    """A lane's result depends on its own parameters only: a point of a sweep (any axis, any
    entry point) run alone gives the values the sweep gave it, statuses included."""

    def test_a_sweep_point_equals_its_solo_run(self, sweep_point: SweepPoint, tmp_path):
        alone = sweep_point.solo(tmp_path)
        assert set(alone) == set(sweep_point.inside)
        for key, value in sweep_point.inside.items():
            if sweep_point.rtol == 0 or not np.issubdtype(np.asarray(value).dtype, np.floating):
                np.testing.assert_array_equal(alone[key], value, err_msg=key)
            else:
                np.testing.assert_allclose(
                    alone[key], value, rtol=sweep_point.rtol, atol=sweep_point.rtol, err_msg=key
                )


# ----------------------------------------------------------------- a finished study, rerun
@dataclass(frozen=True)
class Finished:
    """A finished study: its directory ``out``, the files it writes there that a rerun must
    write again byte for byte, how to run it into a directory (``run(out_dir)``), and the
    entry point's chunk computation (``(module, name)``), patched to fail on a rerun. ``drop``
    names outputs to delete before the rerun, which it must write again, and ``check(rerun_dir)``
    makes the entry point's own checks of the rerun's other outputs (a report's text but for its
    wall times, say)."""

    out: Path
    files: tuple[str, ...]
    run: Callable[[Path], object]
    compute: tuple[object, str] | None = None
    drop: tuple[str, ...] = ()
    check: Callable[[Path], None] | None = None


def _refuse(*args, **kwargs):
    pytest.fail("a chunk already on disk was computed again")  # not an Exception: not caught


class ResumeContract:
    """The rerun of a finished study (in a copy of its directory, as after a move) reads every
    chunk back: nothing is computed (every computed chunk is saved, and ``RunStore.save`` fails
    the test, as does the entry point's chunk computation) and the files are the same bytes."""

    def test_a_finished_study_rerun_computes_nothing_and_writes_the_same_bytes(
        self, finished_study: Finished, tmp_path, monkeypatch
    ):
        case = finished_study
        again = shutil.copytree(case.out, tmp_path / "again")
        for name in case.drop:
            (again / name).unlink()
        monkeypatch.setattr(store.RunStore, "save", _refuse)
        if case.compute is not None:
            monkeypatch.setattr(*case.compute, _refuse)
        case.run(again)
        for name in case.files:
            assert (again / name).read_bytes() == (case.out / name).read_bytes(), name
        assert all((again / name).exists() for name in case.drop)
        if case.check is not None:
            case.check(again)


class InterruptContract(ResumeContract):
    """Ctrl-C right after the first chunk reached the disk; the rerun computes exactly the
    chunks that did not (the stored ones are read, not rewritten) and writes the files of the
    uninterrupted run byte for byte."""

    def test_an_interrupted_study_computes_only_the_chunks_not_on_disk(
        self, finished_study: Finished, tmp_path, monkeypatch
    ):
        case = finished_study
        save = store.RunStore.save
        saved: list[int] = []
        stores: list[store.RunStore] = []

        def save_then_interrupt(run_store, index, *args, **kwargs):
            save(run_store, index, *args, **kwargs)
            saved.append(index)
            stores.append(run_store)
            raise KeyboardInterrupt

        monkeypatch.setattr(store.RunStore, "save", save_then_interrupt)
        with pytest.raises(KeyboardInterrupt):
            case.run(tmp_path)
        n_chunks = stores[0].n_chunks
        assert n_chunks > 1, "the case must leave a chunk to resume"
        paths = [stores[0].chunk_path(i) for i in saved]
        stamps = [p.stat().st_mtime_ns for p in paths]
        assert not any((tmp_path / name).exists() for name in case.files)

        computed: list[int] = []

        def save_counted(run_store, index, *args, **kwargs):
            computed.append(index)
            save(run_store, index, *args, **kwargs)

        monkeypatch.setattr(store.RunStore, "save", save_counted)
        case.run(tmp_path)
        assert sorted(saved + computed) == list(range(n_chunks))  # each chunk computed once
        assert [p.stat().st_mtime_ns for p in paths] == stamps  # read back, not rewritten
        for name in case.files:
            assert (tmp_path / name).read_bytes() == (case.out / name).read_bytes(), name
