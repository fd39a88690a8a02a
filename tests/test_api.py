"""The Python API (jaxugv.api): the README's example runs, ``run_study`` writes what ``run.py``
writes, ``scenario`` + ``simulate`` give the metrics of that study's point, and every key a
user can give is either used or refused by name."""

import os
import re
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

import jaxugv
from jaxugv.options import ConfigError

ROOT = Path(__file__).resolve().parents[1]
# the README's study (its compiled shape is shared by the tests below)
KEYS = {"n_agents": 2, "t_stop": 1.0}
AXES = {"scenario": ["nominal", "robust"], "gamma": [10, 25], "seed": [1, 2]}


def readme_example() -> str:
    """The first ```python block of the README's ``## Python API`` section."""
    text = (ROOT / "README.md").read_text()
    section = text.split("## Python API", 1)[1]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_the_readme_example_runs(capsys):
    exec(compile(readme_example(), "README.md", "exec"), {})
    out = capsys.readouterr().out
    assert "(101, 2, 3)" in out  # T = t_stop / Ts + 1 samples, N = 2, nx = 3
    assert "robust" in out and "nominal" in out


def test_run_study_writes_what_run_py_writes(tmp_path):
    api_dir, cli_dir = tmp_path / "api", tmp_path / "cli"
    # the command line's process would see both cores as devices, this one sees one: the device
    # count changes the program (a sharded chunk), whose results agree to ~1e-16, not bitwise
    # (tests/test_sharding.py holds that to its tolerance); so the command line gets one device,
    # and the property here is exact: the API writes what run.py writes
    exact = {"solver.rtol": 0.0}
    results = jaxugv.run_study(AXES, out_dir=api_dir, plots=False, progress=False, **exact, **KEYS)
    overrides = [f"{k}=[{','.join(map(str, v))}]" for k, v in AXES.items()]
    overrides += [f"{k}={v}" for k, v in {**KEYS, **exact}.items()]
    cmd = [sys.executable, str(ROOT / "experiments" / "run.py"), *overrides, "plots=false"]
    cmd += ["progress=false", f"hydra.run.dir={cli_dir}"]
    env = {**os.environ, "JAXUGV_CPU_DEVICES": "1"}
    subprocess.run(cmd, check=True, cwd=tmp_path, capture_output=True, timeout=600, env=env)
    assert jax.local_device_count() == 1
    assert (api_dir / "metrics.csv").read_text() == (cli_dir / "metrics.csv").read_text()
    frame = results.to_dataframe()
    import pandas as pd

    on_disk = pd.read_csv(cli_dir / "metrics.csv", keep_default_na=False, na_values=[""])
    assert list(frame.columns) == list(on_disk.columns)
    assert len(frame) == 2 * 2 * 2 * 2  # points x agents
    for column in ("err_x", "err_theta", "consumption", "min_distance"):
        np.testing.assert_array_equal(frame[column].to_numpy(float), on_disk[column].to_numpy())
    assert list(frame["status"]) == list(on_disk["status"])


@pytest.fixture(scope="module")
def study():
    """The README's study, without an output directory (metrics only, a temporary store)."""
    return jaxugv.run_study(AXES, progress=False, **KEYS)


def test_scenario_and_simulate_give_the_metrics_of_that_point(study):
    """One point through ``scenario`` + ``simulate`` + ``summarise`` (a stored trajectory,
    one lane, no chunks) against the same point of ``run_study`` (the batched metrics-only
    fold): the same statuses, the metrics to rounding."""
    point = {"scenario": "robust", "gamma": 25, "seed": 2}
    problem, params = jaxugv.scenario(**point, **KEYS)
    traj = jaxugv.simulate(problem, params)
    assert traj.s.shape == (101, 2, 3) and problem.n_agents == 2 and problem.n_steps == 100
    mine = jaxugv.summarise(traj, params, model=problem.model)
    theirs = study.select(**point)
    assert theirs.n_points == 1
    np.testing.assert_array_equal(np.asarray(mine["status"]), theirs.metrics["status"][0])
    for name in ("err_x", "err_v", "err_theta", "consumption", "min_distance"):
        np.testing.assert_allclose(mine[name], theirs.metrics[name][0], rtol=1e-9, atol=1e-12)


def test_keys_dotted_or_nested_are_the_same_and_unknown_keys_are_refused():
    dotted = jaxugv.config(**{"apf.radius": 2.0, "solver.tol": 1e-11})
    nested = jaxugv.config(apf={"radius": 2.0}, solver={"tol": 1e-11})
    assert dotted == nested
    assert dotted["apf"]["radius"] == 2.0 and dotted["apf"]["placement"] == "prediction"
    assert jaxugv.config(model="unicycle")["model"] == "unicycle"
    with pytest.raises(ConfigError, match="'gama'.*did you mean gamma"):
        jaxugv.config(gama=3)
    with pytest.raises(ConfigError, match="'solver.toll'.*did you mean solver.tol"):
        jaxugv.scenario(**{"solver.toll": 1e-9})
    with pytest.raises(ValueError, match="gamma are lists .2 study points.: use run_study"):
        jaxugv.scenario(scenario="robust", gamma=[10, 25])
    with pytest.raises(ConfigError, match="Ts"):  # validated as run.py validates
        jaxugv.scenario(Ts=0.5, t_stop=1.0)


def test_to_xarray_holds_the_rows_of_to_dataframe(study):
    ds = study.to_xarray()
    frame = study.to_dataframe()
    assert dict(ds.sizes) == {"point": 8, "agent": 2}
    assert list(ds["scenario"].values) == list(frame["scenario"][::2])
    np.testing.assert_array_equal(ds["err_x"].values.ravel(), frame["err_x"].to_numpy())
    assert list(ds["status"].values.ravel()) == list(frame["status"])


def test_config_inside_a_hydra_app_leaves_the_apps_hydra_as_it_was():
    """Called where hydra is initialised (a user's own app), ``config`` composes on its own and
    gives the caller's global hydra state back."""
    from hydra import compose, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra

    with initialize_config_module("jaxugv.conf", version_base="1.3"):
        before = compose("thesis")
        assert jaxugv.config(n_agents=3)["n_agents"] == 3
        assert GlobalHydra.instance().is_initialized()
        assert compose("thesis") == before  # the app's loader still composes its configs
    assert not GlobalHydra.instance().is_initialized()
    assert jaxugv.config()["n_agents"] == 6  # and outside any app
