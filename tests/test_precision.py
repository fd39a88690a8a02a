"""The float64 default and the ``JAXUGV_X64`` opt-out (jaxugv/__init__.py), each in a fresh
interpreter: x64 is decided once, at import."""

import os
import subprocess
import sys

import pytest
from conftest import ROOT

PROBE = "import jax, jaxugv; print(jax.config.jax_enable_x64, jax.numpy.zeros(()).dtype)"


def _import(value):
    env = {k: v for k, v in os.environ.items() if k not in ("JAXUGV_X64", "JAX_ENABLE_X64")}
    if value is not None:
        env["JAXUGV_X64"] = value
    env["PYTHONPATH"] = str(ROOT)
    return subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True)


@pytest.mark.parametrize(
    "value, expected", [(None, "True float64"), ("1", "True float64"), ("0", "False float32")]
)
def test_x64_default_and_opt_out(value, expected):
    out = _import(value)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == expected.split()


def test_x64_bad_value_is_refused():
    out = _import("no")
    assert out.returncode != 0
    assert "JAXUGV_X64 = 'no'" in out.stderr
