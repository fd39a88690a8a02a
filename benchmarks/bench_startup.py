"""Start-up: a cold and a warm run of a small study against a bare ``import jaxugv, hydra``.

Issue 23's criterion: a cold run (empty compilation cache) at most 7x, a warm one (the same
cache again) at most 2.5x the wall time of ``python -c "import jaxugv, hydra"`` in the same run.
This machine's speed drifts by 2x from hour to hour and a single import's time by 1.5x from call
to call, so each round times the import ``--imports`` times (its median is the round's
baseline), then the cold run, then the warm run, every one a fresh process. The rounds'
ratios are reported with their median. The study is issue 23's ``experiments/run.py
scenario=robust gamma=10 seed=7 plots=false`` (``--overrides`` to change it), each round with
a fresh ``JAXUGV_COMPILATION_CACHE`` (so nothing the user or the suite compiled is read) and
fresh run directories; the warm run's ``metrics.csv`` must equal the cold run's byte for byte.

Usage:  python benchmarks/bench_startup.py [--rounds 3] [--imports 3] [--out startup.json]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
STUDY = ["scenario=robust", "gamma=10", "seed=7", "plots=false"]


def timed(cmd: list[str], env: dict) -> float:
    """Wall seconds of ``cmd`` run to completion (its output discarded; a failure raises)."""
    t0 = time.perf_counter()
    subprocess.run(cmd, env=env, cwd=ROOT, check=True, capture_output=True)
    return time.perf_counter() - t0


def one_round(overrides: list[str], imports: int) -> dict:
    """The import baseline (median of ``imports``), a cold and a warm run of the study."""
    env = dict(os.environ)
    bare = statistics.median(
        timed([sys.executable, "-c", "import jaxugv, hydra"], env) for _ in range(imports)
    )
    with tempfile.TemporaryDirectory() as tmp:
        env["JAXUGV_COMPILATION_CACHE"] = str(Path(tmp, "xla"))
        run = lambda name: timed(
            [sys.executable, "experiments/run.py", *overrides, f"hydra.run.dir={tmp}/{name}"], env
        )
        cold, warm = run("cold"), run("warm")
        same = (
            Path(tmp, "cold/metrics.csv").read_bytes() == Path(tmp, "warm/metrics.csv").read_bytes()
        )
    return dict(
        import_s=bare,
        cold_s=cold,
        warm_s=warm,
        cold_x=cold / bare,
        warm_x=warm / bare,
        same_metrics=same,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--imports", type=int, default=3, help="bare imports timed per round")
    parser.add_argument("--overrides", nargs="*", default=STUDY, help="the study's overrides")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    print(f"study: experiments/run.py {' '.join(args.overrides)}")
    print("| round | import s (median) | cold s | warm s | cold / import | warm / import |")
    print("|---:|---:|---:|---:|---:|---:|")
    rows = []
    for k in range(args.rounds):
        row = one_round(args.overrides, args.imports)
        rows.append(row)
        print(
            f"| {k + 1} | {row['import_s']:.2f} | {row['cold_s']:.2f} | {row['warm_s']:.2f} | "
            f"{row['cold_x']:.1f}x | {row['warm_x']:.1f}x |",
            flush=True,
        )
        if not row["same_metrics"]:
            sys.exit(f"round {k + 1}: the warm run's metrics.csv differs from the cold run's")
    median = lambda key: statistics.median(r[key] for r in rows)
    print(
        f"median: cold {median('cold_x'):.1f}x (target <= 7), warm {median('warm_x'):.1f}x "
        "(target <= 2.5); the warm metrics.csv equal to the cold one in every round"
    )
    if args.out:
        args.out.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
