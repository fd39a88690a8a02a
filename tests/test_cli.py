"""The package as installed: console scripts, the scripts of a checkout, the configs in the
wheel, and an import that leaves the JAX backend unstarted (so the entry points can still
expose the host cores as devices)."""

import ast
import os
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

from jaxugv import cli
from jaxugv.runtime.host import HOST_FLAG, OWNER_ENV

ROOT = Path(__file__).resolve().parents[1]


def test_console_scripts_and_experiment_scripts_cover_every_entry_point():
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    names = (*cli.ENTRY_POINTS, *cli.TOOLS)
    assert scripts == {f"jaxugv-{n}": f"jaxugv.cli:{n}" for n in names}
    for name in cli.ENTRY_POINTS:
        assert callable(getattr(cli, name))
        tree = ast.parse((ROOT / "experiments" / f"{name}.py").read_text())
        calls = [n.func.attr for n in ast.walk(tree) if isinstance(n, ast.Call)]
        assert calls == [name], f"experiments/{name}.py must call cli.{name}()"
    with pytest.raises(ValueError, match="'runn'"):
        cli.main("runn")


def test_the_merge_script_prints_its_usage_and_names_a_bad_directory(tmp_path):
    merge = ROOT / "jaxugv" / "studies" / "merge.py"
    usage = subprocess.run([sys.executable, str(merge)], capture_output=True, text=True)
    assert usage.returncode == 2 and "jaxugv-merge OUT_DIR RUN_DIR" in usage.stderr
    bad = subprocess.run(
        [sys.executable, "-m", "jaxugv.studies.merge", str(tmp_path / "o"), str(tmp_path / "x*")],
        capture_output=True,
        text=True,
    )
    assert bad.returncode == 1 and "matches no directory" in bad.stderr


def test_importing_the_package_and_its_pipelines_starts_no_backend():
    """XLA reads ``--xla_force_host_platform_device_count`` when the first backend starts;
    importing jaxugv (or a pipeline) must not start one, or the cores would not be devices."""
    code = (
        "import jaxugv, jaxugv.cli\n"
        + "".join(f"import jaxugv.studies.{n}\n" for n in cli.ENTRY_POINTS)
        + "from jax._src import xla_bridge\n"
        "assert not xla_bridge._backends, xla_bridge._backends\n"
        "from jaxugv.runtime.host import use_host_cores\n"
        "import os; os.environ.pop('XLA_FLAGS', None); os.environ['JAXUGV_CPU_DEVICES'] = '3'\n"
        "use_host_cores()\n"
        "import jax; assert jax.local_device_count() == 3, jax.devices()\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr


@pytest.mark.slow  # pip builds the wheel as `pip install .` does (an isolated build env)
def test_the_wheel_ships_the_configs_and_templates(tmp_path):
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(tmp_path), str(ROOT)],
        check=True,
        capture_output=True,
        timeout=600,
    )
    (wheel,) = tmp_path.glob("jaxugv-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    conf = ROOT / "jaxugv" / "conf"
    for path in [*conf.glob("*.yaml"), *conf.glob("*/*.yaml")]:
        assert f"jaxugv/conf/{path.relative_to(conf)}" in names
    templates = ROOT / "jaxugv" / "studies" / "templates"
    for path in templates.glob("*"):
        assert f"jaxugv/studies/templates/{path.name}" in names
    assert "jaxugv/cli.py" in names and not any(n.startswith("experiments/") for n in names)
    entry = next(n for n in names if n.endswith("entry_points.txt"))
    text = zipfile.ZipFile(wheel).read(entry).decode()
    assert all(f"jaxugv-{n} = jaxugv.cli:{n}" in text for n in cli.ENTRY_POINTS)


@pytest.mark.parametrize(
    ("env", "devices"),
    [
        # a launcher's job: the submitting process set the flag (its pid): the job's own cores
        ({"XLA_FLAGS": f"{HOST_FLAG}=5", OWNER_ENV: "1", "SLURM_CPUS_PER_TASK": "3"}, 3),
        ({"XLA_FLAGS": f"{HOST_FLAG}=5", OWNER_ENV: "1"}, 1),  # pinned to one core (below)
        ({"XLA_FLAGS": f"{HOST_FLAG}=5"}, 5),  # set by the user: it wins
        ({"SLURM_CPUS_PER_TASK": "3", "JAXUGV_CPU_DEVICES": "2"}, 2),  # the explicit count wins
    ],
)
def test_a_job_sizes_its_devices_from_its_own_cores(env, devices):
    code = (
        "from jaxugv.runtime.host import use_host_cores\n"
        "n = use_host_cores()\n"
        "import jax; print(n, jax.local_device_count())\n"
    )
    base = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", OWNER_ENV)}
    base = {k: v for k, v in base.items() if k not in ("SLURM_CPUS_PER_TASK", "JAXUGV_CPU_DEVICES")}
    pin = lambda: os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})  # os.cpu_count(): all
    proc = subprocess.run(
        [sys.executable, "-c", code],
        env={**base, **env},
        capture_output=True,
        text=True,
        preexec_fn=pin,
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == [str(devices), str(devices)]
