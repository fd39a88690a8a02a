"""``jaxugv-merge OUT DIR...``: the run directories of one study (its shards, or the jobs of a
multirun) merged into one, with ``--stats`` its Monte-Carlo statistics; the shards of a worst-case
study into its tables.

The results layer (:func:`jaxugv.results.store.merge`) joins the stores; this command line adds
the statistics of :mod:`jaxugv.studies.montecarlo`, which is why it lives with the studies.
"""

from __future__ import annotations

import csv
import glob
import json
import sys
from pathlib import Path

import numpy as np

from jaxugv.results.store import (
    CSV_NAME,
    StoreError,
    StudyResults,
    atomic_write,
    make_dir,
    merge,
    read_manifest,
    shard_groups,
    write_csv,
    write_metrics_csv,
    write_results,
)
from jaxugv.studies import montecarlo, worstcase


def _run_dirs(patterns: list[str]) -> list[Path]:
    """The run directories of the command line: each argument a directory or a glob
    (``'DIR/*'``, expanded here, sorted, so a shell that passes it quoted gets the same)."""
    dirs: list[Path] = []
    for pattern in patterns:
        if glob.has_magic(pattern):
            found = sorted(Path(p) for p in glob.glob(pattern) if Path(p).is_dir())
            if not found:
                raise StoreError(f"{pattern!r} matches no directory")
            dirs += found
        else:
            dirs.append(Path(pattern))
    return dirs


def _statistics(out: Path, merged: StudyResults, run_dirs: list[Path]) -> str:
    """``--stats``: the Monte-Carlo statistics of the merged runs (``montecarlo.csv``), with
    the options every run recorded (``montecarlo.json``; they must agree)."""
    options = []
    for d in run_dirs:
        path = d / montecarlo.STATISTICS
        if not path.exists():
            raise StoreError(f"--stats: {d} is not a Monte-Carlo run (no {path.name})")
        options.append((d, json.loads(path.read_text())))
    for d, opts in options[1:]:
        if opts != options[0][1]:
            raise StoreError(
                f"--stats: {d} has statistics options {opts}, {options[0][0]} {options[0][1]}"
            )
    montecarlo.write_statistics(out, merged, options[0][1])
    return str(out / "montecarlo.csv")


def _worst_case_runs(run_dirs: list[Path]) -> bool:
    """Whether the runs are worst-case searches (all of them; a mix is refused)."""
    kinds = {d: (read_manifest(d) or {}).get("config", {}).get("kind") for d in run_dirs}
    worst = [d for d, kind in kinds.items() if kind == "worstcase"]
    if worst and len(worst) != len(run_dirs):
        other = next(d for d in run_dirs if d not in worst)
        raise StoreError(f"merge: {worst[0]} is a worst-case search, {other} is not")
    return bool(worst)


def merge_worst_case(out: Path, run_dirs: list[Path]) -> int:
    """The shards of one worst-case study joined into its ``worstcase.csv`` and
    ``worst_disturbance.npz``, as the single job writes them: the rows and the per-point arrays
    of every shard in study order (by ``point``, then ``agent``). Returns the points."""
    groups = shard_groups(run_dirs)
    if len(groups) != 1 or groups[0][1] is None:
        raise StoreError(
            "merge: worst-case runs merge as the shards of one study (shard=k num_shards=K); "
            f"given {len(groups)} run(s) or studies: {', '.join(str(g[0]) for g in groups)}"
        )
    shards = groups[0][1]
    header, rows = None, []
    for d in shards:
        with open(d / worstcase.TABLE, newline="") as fh:
            reader = csv.reader(fh)
            header = next(reader)
            rows += list(reader)
    point, agent = header.index("point"), header.index("agent")
    rows.sort(key=lambda r: (int(r[point]), int(r[agent])))
    make_dir(out)
    write_csv(out / worstcase.TABLE, [dict(zip(header, r)) for r in rows], header)
    parts = []
    for d in shards:
        with np.load(d / worstcase.PROFILES, allow_pickle=False) as data:
            parts.append({k: data[k] for k in data.files})
    arrays = {
        k: parts[0][k] if k in worstcase.PROFILES_SHARED else np.concatenate([p[k] for p in parts])
        for k in parts[0]
    }
    order = np.argsort(arrays["coord__point"], kind="stable")
    arrays = {k: v if k in worstcase.PROFILES_SHARED else v[order] for k, v in arrays.items()}
    atomic_write(out / worstcase.PROFILES, lambda fh: np.savez(fh, **arrays))
    return len(order)


def main(argv: list[str] | None = None) -> int:
    """``jaxugv-merge OUT_DIR RUN_DIR... [--stats]`` (in a checkout: ``python -m
    jaxugv.studies.merge ...``): merged ``results.npz`` and ``metrics.csv``. A RUN_DIR may be a
    glob (``'outputs/mc/*'``); the shards of a sharded study (``shard=k num_shards=K``) are joined
    into it. ``--stats``: also the Monte-Carlo statistics, ``montecarlo.csv``, as the single job
    writes them. The shards of a worst-case study merge into its ``worstcase.csv`` and
    ``worst_disturbance.npz`` (:func:`merge_worst_case`). A :class:`StoreError` prints its
    message, exit status 1."""
    argv = sys.argv[1:] if argv is None else list(argv)
    stats = "--stats" in argv
    argv = [a for a in argv if a != "--stats"]
    if argv[:1] == ["merge"]:  # the subcommand of the store's former command line
        argv = argv[1:]
    if len(argv) < 2:
        print(main.__doc__, file=sys.stderr)
        return 2
    out = Path(argv[0])
    try:
        run_dirs = _run_dirs(argv[1:])
        if _worst_case_runs(run_dirs):
            points = merge_worst_case(out, run_dirs)
            print(f"merged {len(run_dirs)} worst-case shards: {points} points -> {out}")
            return 0
        merged = merge(run_dirs)
        make_dir(out)
        write_results(out, merged)
        write_metrics_csv(out / CSV_NAME, merged)
        extra = f", {_statistics(out, merged, run_dirs)}" if stats else ""
    except StoreError as err:
        message = str(err)
        print(message if message.startswith("merge:") else f"merge: {message}", file=sys.stderr)
        return 1
    print(
        f"merged {len(run_dirs)} runs: {merged.n_points} points x {merged.n_agents} agents -> "
        f"{out}{extra}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
