"""Scale-out: a Monte-Carlo study split into 4 shards, run as a hydra multirun on the submitit
local launcher (the SLURM recipe with ``hydra/launcher=submitit_local``), merged by the store
with ``--stats``: the same files as the single job."""

import os
import subprocess
import sys

import pytest
from conftest import ROOT

from jaxugv.results.store import read_csv

STUDY = [
    "scenario=[nominal,robust]",
    "gamma=[10,25]",
    "n_agents=1",
    "t_stop=0.2",
    "seeds=3",
    "seed_start=5",
    "apf.radius=[1.0]",
    "apf.intensity=[5.0]",
    "n_boot=200",
    "mc_plots=false",
    "progress=false",
    "chunk_size=2",
]  # 12 points, 9 distinct lanes (nominal x 3 seeds, robust x 2 gammas x 3 seeds)


def _run(args, cwd, env, timeout=500):
    proc = subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


@pytest.mark.slow
def test_four_submitit_shards_merged_with_stats_are_the_single_job(tmp_path):
    montecarlo = [sys.executable, str(ROOT / "experiments" / "montecarlo.py")]
    sweep, single, merged = tmp_path / "sweep", tmp_path / "single", tmp_path / "merged"
    # the jobs unpickle their task in fresh processes: make the repository importable there
    env = dict(
        os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])
    )
    _run([*montecarlo, *STUDY, f"hydra.run.dir={single}"], tmp_path, env)
    shards = ["hydra/launcher=submitit_local", "hydra.launcher.timeout_min=5"]
    shards += ["shard=range(0,4)", "num_shards=4", f"hydra.sweep.dir={sweep}"]
    _run([*montecarlo, "-m", *STUDY, *shards], tmp_path, env)
    assert list((sweep / ".submitit").iterdir())  # the launcher's own job folders
    jobs = [sweep / str(k) for k in range(4)]
    sizes = [len(read_csv(job / "metrics.csv")) for job in jobs]
    # 9 lanes in blocks of 3, 2, 2, 2; job 0's three nominal lanes are also its gamma=25 rows
    assert sizes == [6, 2, 2, 2], sizes
    for job in jobs:
        assert (job / "results.npz").exists() and not (job / "montecarlo.csv").exists()

    merge = [sys.executable, "-m", "jaxugv.studies.merge", str(merged)]
    _run([*merge, str(sweep / "*"), "--stats"], tmp_path, env, timeout=120)
    for name in ("metrics.csv", "montecarlo.csv"):
        assert (merged / name).read_bytes() == (single / name).read_bytes(), name
