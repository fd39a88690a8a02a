"""The CasADi SQP NMPC baseline (benchmarks/casadi_reference.py) against the JAX closed loop.

The two controllers solve the same optimal control problem but discretise it differently: jaxugv
applies the continuous PMP control u*(t_k), the direct method applies U_0, the optimal constant
control over its first interval h = Tp/N. While the control moves fast in the transient (u1
leaves saturation within the first samples) the two closed loops differ by O(h): measured over
the first 50 samples at N = 20 (h = 5 ms) max |ds| = (0.044, 0.24, 0.008), and it halves when N
doubles. So the test checks that (a) every SQP solve converged, (b) the difference at N = 20 is
within 1.4x its measured size, and (c) it halves from N = 20 to N = 40 (first-order convergence
of the CasADi closed loop to the JAX one), which is what makes the loose bound meaningful.
"""

import sys

import numpy as np
import pytest
from helpers import BENCHMARKS
from scenarios import scenario, simulate

import jaxugv

pytest.importorskip("casadi")
sys.path.insert(0, str(BENCHMARKS))
import casadi_reference  # noqa: E402

N_STEPS = 50
W_NOMINAL = (-0.050183952461055, 0.180285722563966)  # thesis_disturbance(42)
#: measured max |s_casadi - s_jax| per component at N = 20 (see the module docstring), x 1.4
TOL_N20 = 1.4 * np.array([0.0445, 0.2433, 0.0092])


@pytest.mark.parametrize("w", [(0.0, 0.0), W_NOMINAL], ids=["ideal", "nominal"])
def test_casadi_closed_loop_matches_jax_to_first_order(w):
    traj = simulate(jaxugv.Problem(n_agents=1, n_steps=N_STEPS), scenario(1, w=w))
    s_jax = np.asarray(traj.s[:, 0])
    assert (np.asarray(traj.status) == jaxugv.CONVERGED).all()
    diff = {}
    for n in (20, 40):
        out = casadi_reference.simulate_casadi(N_STEPS, w=w, n_intervals=n)
        assert out["s"].shape == (N_STEPS + 1, 3) and out["u"].shape == (N_STEPS + 1, 2)
        assert out["success"].all(), f"SQP failed at samples {np.flatnonzero(~out['success'])}"
        assert out["sqp_iters"].max() <= 10
        assert np.isfinite(out["per_step_us"]) and out["per_step_us"] > 0
        diff[n] = np.abs(out["s"] - s_jax).max(axis=0)
    assert (diff[20] < TOL_N20).all(), diff[20]
    ratio = diff[20] / diff[40]
    assert ((ratio > 1.7) & (ratio < 2.3)).all(), ratio


def test_without_casadi_the_module_raises_the_install_hint(monkeypatch):
    monkeypatch.setattr(casadi_reference, "ca", None)
    with pytest.raises(ImportError, match="pip install"):
        casadi_reference.simulate_casadi(1)
    assert casadi_reference.main() == 0
