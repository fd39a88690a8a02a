"""The CasADi SQP NMPC baseline (benchmarks/casadi_reference.py) against the JAX closed loop.

Only the tests that run CasADi need it (the ``casadi`` fixture skips them without it); the
behaviour without CasADi is checked on a copy of the module imported with ``casadi`` hidden.

**What bounds the difference.** The two controllers solve the same optimal control problem but
apply different controls: jaxugv the continuous PMP control u*(t_k), the direct method U_0, the
optimal constant control over its first interval of h = Tp/N. To first order in h, U_0 is the
mean of the continuous optimum over that interval, ``u*(t_k) + (h/2) du*/dt + O(h^2)``: the
first-order term of the difference is the *interval-mean loop* below, the PMP closed loop that
applies the mean of jaxugv's own open-loop u*(t) over [t_k, t_k + h] (its predicted path,
Simpson's rule), computed without CasADi. What remains is

- the O(h^2) remainder: relative to the first-order term it is O(h / tau), tau the time over
  which u* changes by its own size. u* is the optimum of a horizon-Tp problem, and in the
  transient u1 falls by about 6 % per sample (tau ~ 0.17 s > Tp), so tau >= Tp and the remainder
  is at most ``h / Tp`` (5 % at N = 20, 2.5 % at N = 40) of the first-order term; that includes
  the one sample where u1 leaves saturation, whose switch the direct method places on its h-grid;
- the solver tolerances: SQP ``tol_pr = tol_du = 1e-8`` and Newton ``|F| <= 1e-10`` (costate
  units, |lam| ~ 1e3), the CasADi RK4 at h (O(h^4)), and jaxugv's 20-step costate RK4 (1e-5
  relative on lam, SPEC §2, common to both JAX loops): all orders of magnitude below the 1e-4
  to 1e-2 of the first-order term.

So the test checks that (a) every SQP solve converged, (b) the CasADi loop differs from the
interval-mean loop by at most ``h / Tp`` times the first-order term, per state component, at
N = 20 and 40, and (c) the difference to the JAX loop halves from N = 20 to N = 40 within the
window that the same ``h / Tp`` bound allows. Measured: (b) 2.2 % at N = 20, 0.8 % at N = 40.
"""

import importlib.util
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import BENCHMARKS
from scenarios import scenario, simulate

import jaxugv
from jaxugv.ocp.pmp import predict, saddle_point, solve_shooting
from jaxugv.sim.problem import controller_params

sys.path.insert(0, str(BENCHMARKS))
import casadi_reference  # noqa: E402  (imports without casadi; its functions then raise)

from jaxugv.models.dynamics import THESIS

N_STEPS = 50
W_NOMINAL = (-0.050183952461055, 0.180285722563966)  # thesis_disturbance(42)
TP, TS = 0.1, 0.01
SIMPSON = 8  # sub-steps of the interval mean (Simpson's rule on jaxugv's RK4 path)


@pytest.fixture(scope="module")
def casadi():
    return pytest.importorskip("casadi")


@jax.jit
def _interval_mean_control(s, lam_guess, params, h):
    """PMP solve at ``s``; ``(lam(t_k), mean of u*(t) over [t_k, t_k + h], status)``."""
    cp = jax.tree.map(lambda a: a[0], controller_params(params))
    r, d = params.master_ref, jnp.zeros(3)
    sol = solve_shooting(s, r, lam_guess, d, cp, max_iter=40, model=THESIS)
    path = predict(
        sol.lam0, s, r, d, cp._replace(tp=h), horizon_steps=SIMPSON, keep_path=True, model=THESIS
    )
    u = jax.vmap(lambda z: saddle_point(z[:3], z[3:], d, cp, model=THESIS)[0])(
        path
    )  # [SIMPSON + 1, 2]
    weights = np.ones(SIMPSON + 1)
    weights[1:-1:2], weights[2:-1:2] = 4.0, 2.0
    return sol.lam0, jnp.asarray(weights / weights.sum()) @ u, sol.status


def interval_mean_loop(params, h):
    """The PMP closed loop applying the interval mean of u* (``h = 0``: u*(t_k) itself), with the
    CasADi module's plant step (the same RK4 as its own loop)."""
    s, lam, states = np.asarray(params.s0[0]), jnp.zeros(3), []
    for _ in range(N_STEPS + 1):
        lam, u, status = _interval_mean_control(jnp.asarray(s), lam, params, jnp.asarray(h))
        assert int(status) == jaxugv.CONVERGED
        states.append(s)
        s = casadi_reference._plant_rk4(s, np.asarray(u), np.asarray(params.w), TS)
    return np.array(states)


@pytest.mark.parametrize("w", [(0.0, 0.0), W_NOMINAL], ids=["ideal", "nominal"])
def test_casadi_closed_loop_matches_jax_to_first_order(casadi, w):
    params = scenario(1, w=w)
    traj = simulate(jaxugv.Problem(n_agents=1, n_steps=N_STEPS), params)
    s_jax = np.asarray(traj.s[:, 0])
    assert (np.asarray(traj.status) == jaxugv.CONVERGED).all()
    # the loop below with h = 0 is the library's closed loop (warm starts differ: rounding)
    np.testing.assert_allclose(interval_mean_loop(params, 0.0), s_jax, rtol=0, atol=1e-10)
    diff, bound = {}, {}
    for n in (20, 40):
        h = TP / n
        out = casadi_reference.simulate_casadi(N_STEPS, w=w, n_intervals=n)
        assert out["s"].shape == (N_STEPS + 1, 3) and out["u"].shape == (N_STEPS + 1, 2)
        assert out["success"].all(), f"SQP failed at samples {np.flatnonzero(~out['success'])}"
        assert out["sqp_iters"].max() <= 10  # exact-Hessian SQP, warm started: 2-4 per sample
        assert np.isfinite(out["per_step_us"]) and out["per_step_us"] > 0
        s_mean = interval_mean_loop(params, h)
        first_order = np.abs(s_mean - s_jax).max(axis=0)
        remainder = np.abs(out["s"] - s_mean).max(axis=0)
        assert (remainder <= h / TP * first_order).all(), (n, remainder, first_order)
        diff[n], bound[n] = np.abs(out["s"] - s_jax).max(axis=0), h / TP
    # |d_N| = a h_N (1 + e_N) with |e_N| <= h_N / Tp: the ratio's window
    lo = 2 * (1 - bound[20]) / (1 + bound[40])
    hi = 2 * (1 + bound[20]) / (1 - bound[40])
    ratio = diff[20] / diff[40]
    assert ((ratio > lo) & (ratio < hi)).all(), (ratio, lo, hi)


def test_without_casadi_the_module_raises_the_install_hint(monkeypatch, capsys):
    """A copy of the module imported with ``casadi`` hidden (``import casadi`` raises
    ImportError, installed or not): it imports, its solver raises the install hint, and its
    benchmark prints the hint and exits 0."""
    monkeypatch.setitem(sys.modules, "casadi", None)
    spec = importlib.util.spec_from_file_location(
        "casadi_reference_without", BENCHMARKS / "casadi_reference.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.ca is None
    with pytest.raises(ImportError, match="pip install"):
        module.simulate_casadi(1)
    with pytest.raises(ImportError, match="pip install"):
        module.build_nlp()
    assert module.main() == 0
    assert module.INSTALL_HINT in capsys.readouterr().out
