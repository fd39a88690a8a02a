"""Results do not depend on the device count; decimated recording keeps the exact samples."""

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest
from conftest import ROOT
from scenarios import ROBUST_REF, scenario, stack

import jaxugv
from jaxugv.runtime.chunks import chunk_plan, device_count, device_plan, run_chunked

W = jaxugv.thesis_disturbance(42)

# Runs in a child process: XLA_FLAGS must be set before JAX starts.
CHILD = r"""
import json, sys
sys.path[:0] = [{root!r}, {tests!r}]
import jax, numpy as np
import jaxugv
from jaxugv.runtime.chunks import run_chunked
from scenarios import ROBUST_REF, scenario, stack
W = jaxugv.thesis_disturbance(42)
lanes = [
    scenario(2, w=W, master_ref=ROBUST_REF),
    scenario(2, w=W, inv_gamma=1 / 10, master_ref=ROBUST_REF),
    scenario(2, w=W, inv_gamma=1 / 0.01, master_ref=ROBUST_REF),  # diverges
    scenario(2, w=jaxugv.thesis_disturbance(7), inv_gamma=1 / 25),
    scenario(2),
]
params = stack(lanes)
problem = jaxugv.Problem(n_agents=2, n_steps=60, solver={{"rtol": 0.0}})
out = {{"devices": jax.local_device_count()}}
for name, devices, chunk in [("one", 1, None), ("two", 2, 2)]:
    m, _ = run_chunked(problem, params, devices=devices, chunk_size=chunk)
    out[name] = {{k: np.asarray(v, float).tolist() for k, v in m.items()}}
# one lane of 7 agents (odd: padded to 8) split over the 2 devices, APF on the radius graph
seven = stack([scenario(7, w=W, inv_gamma=1 / 10, master_ref=ROBUST_REF)._replace(
    apf_radius=2.0, apf_intensity=10.0)])
apf = {{"placement": "prediction", "topology": "radius"}}
problem = jaxugv.Problem(n_agents=7, n_steps=40, apf=apf, solver={{"rtol": 0.0}})
for name, shards in [("whole", 1), ("split", 2)]:
    m, traj = run_chunked(problem.replace(agent_shards=shards), seven, metrics_only=False)
    out[name] = {{k: np.asarray(v, float).tolist() for k, v in m.items()}}
    out[name + "_s"] = np.asarray(traj.s).tolist()
    # LAPACK kernels in the program (the split one must have none: jaxugv.ocp.linalg's deadlock)
    shared = jaxugv.sim.problem.shared_fields(seven)
    planned = problem.replace(agent_shards=shards)
    lowered = jaxugv.sim.rollout._simulate_batch.lower(planned, seven, shared)
    out[name + "_lapack"] = "lapack_" in lowered.as_text()
print(json.dumps(out))
"""


@pytest.mark.slow  # a subprocess compiling four programs: 1 and 2 devices, agents whole and split
def test_results_are_identical_across_device_counts():
    code = CHILD.format(root=str(ROOT), tests=str(ROOT / "tests"))
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    proc = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=600
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["devices"] == 2
    stable = [0, 1, 3, 4]  # lane 2 diverges: only its status is comparable
    for name in ("two",):
        for key, ref in out["one"].items():
            got, ref = np.asarray(out[name][key]), np.asarray(ref)
            assert got.shape == ref.shape == (5, 2), key
            if key == "status":
                np.testing.assert_array_equal(got, ref)
            elif not key.startswith("newton_iters"):  # counts may differ at the tolerance
                np.testing.assert_allclose(got[stable], ref[stable], rtol=1e-10, atol=1e-10)
    assert np.all(np.asarray(out["one"]["status"])[2] == jaxugv.DIVERGED)
    # agents split over the devices: the same closed loop (a different batch shape may round
    # differently, so Broyden counts may differ at the tolerance; the rest agrees to 1e-10)
    np.testing.assert_allclose(out["split_s"], out["whole_s"], rtol=1e-10, atol=1e-10)
    for key, ref in out["whole"].items():
        if not key.startswith("newton_iters"):
            np.testing.assert_allclose(out["split"][key], ref, rtol=1e-10, atol=1e-10)
    assert np.all(np.asarray(out["whole"]["status"]) == jaxugv.CONVERGED)
    # the split program calls no LAPACK kernel (its batched LU deadlocked 10,000 split agents);
    # the whole one does (Newton's solve), so the check can fail
    assert out["whole_lapack"] and not out["split_lapack"]


def test_a_lone_big_formation_splits_its_agents_or_runs_on_one_cpu_device():
    big, small = jaxugv.Problem(n_agents=1000, n_steps=1), jaxugv.Problem(n_agents=6, n_steps=1)
    assert device_plan(big, 1, 2) == (big, 1)  # all pairs: no padding copy competing for cores
    listed = big.replace(
        apf={"max_neighbors": 8}
    )  # neighbour lists: the agents split over the devices
    assert device_plan(listed, 1, 2) == (listed.replace(agent_shards=2), 1)
    assert device_plan(listed, 2, 2) == (listed, 2)
    assert device_plan(big, 2, 2) == (big, 2)  # enough lanes: lanes are the unit
    assert device_plan(small, 1, 2) == (small, 2)  # small: a padding lane, as before
    split = big.replace(agent_shards=2)
    assert device_plan(split, 1, 2) == (split, 1)  # agents split by the caller: never nested


def test_chunk_plan_rounds_up_to_the_device_count():
    assert chunk_plan(72, None, 2) == 72
    assert chunk_plan(5, None, 2) == 6
    assert chunk_plan(5, 3, 2) == 4
    assert chunk_plan(3, 100, 1) == 3
    with pytest.raises(ValueError, match="devices = 9"):
        device_count(9)


@pytest.mark.slow
def test_recording_every_k_samples_keeps_exactly_those_samples():
    problem = jaxugv.Problem(n_agents=2, n_steps=60)
    params = stack([scenario(2, w=W, inv_gamma=1 / 10, master_ref=ROBUST_REF), scenario(2, w=W)])
    full_m, full = run_chunked(problem, params, metrics_only=False)
    assert full.s.shape == (2, 61, 2, 3)
    for every in (7,):  # 61 = 8 x 7 + 5: a remainder group too
        m, traj = run_chunked(problem, params, metrics_only=False, record_every=every)
        kept = np.arange(0, 61, every)
        assert traj.s.shape == (2, len(kept), 2, 3)
        for a, b in zip(jax.tree.leaves(traj), jax.tree.leaves(full)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b)[:, kept])
        for key in full_m:  # the metrics still see every sample
            np.testing.assert_array_equal(m[key], full_m[key], err_msg=key)
