"""Scale-out: a two-job hydra multirun on the submitit local launcher, merged by the store."""

import os
import subprocess
import sys

from conftest import ROOT

from jaxugv.results.store import read_csv


def test_submitit_local_two_job_sweep_and_merge(tmp_path):
    sweep = tmp_path / "sweep"
    cmd = [
        sys.executable,
        str(ROOT / "experiments" / "run.py"),
        "-m",
        "hydra/launcher=submitit_local",
        "hydra.launcher.timeout_min=5",
        "gamma=[2,4],[10,25]",  # two jobs, each one vectorised sub-grid of two gammas
        "scenario=robust",
        "n_agents=1",
        "t_stop=0.2",
        "plots=false",
        f"hydra.sweep.dir={sweep}",
    ]
    # the jobs unpickle their task in fresh processes: make the repository importable there
    env = dict(
        os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])
    )
    proc = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=500)
    assert proc.returncode == 0, proc.stderr[-3000:]
    jobs = [sweep / "0", sweep / "1"]
    gammas = []
    for job in jobs:
        rows = read_csv(job / "metrics.csv")
        assert len(rows) == 2 and {r["status"] for r in rows} <= {"converged", "not_converged"}
        gammas.append([float(r["gamma"]) for r in rows])
        assert (job / "results.npz").exists() and (job / "study.json").exists()
    assert gammas == [[2.0, 4.0], [10.0, 25.0]]
    assert list((sweep / ".submitit").iterdir())  # the launcher's own job folders

    merged = tmp_path / "merged"
    proc = subprocess.run(
        [sys.executable, "-m", "jaxugv.results.store", "merge", str(merged), *map(str, jobs)],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = read_csv(merged / "metrics.csv")
    assert [float(r["gamma"]) for r in rows] == [2.0, 4.0, 10.0, 25.0]
    assert [r["point"] for r in rows] == ["0", "1", "2", "3"]
    for i, (job, part) in enumerate(zip(jobs, (rows[:2], rows[2:]))):
        for a, b in zip(read_csv(job / "metrics.csv"), part):
            assert {**a, "point": b["point"], "run": str(i)} == b  # `run`: which job
