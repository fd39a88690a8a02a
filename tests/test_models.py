"""Models as data: the unicycle against its closed forms and a direct method; a model defined in
this file runs through simulation, metrics and the results store without touching the library.
"""

import sys
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import ROOT
from helpers import direct_cost, riccati_S0
from hydra import compose, initialize_config_dir
from scipy.optimize import minimize
from tests_support import base_config

import jaxugv
from jaxugv.models.model import PLUGIN_GROUP, Model, get_model, model_names, register
from jaxugv.models.unicycle import UNICYCLE
from jaxugv.ocp import pmp
from jaxugv.results.store import read_csv
from jaxugv.studies.run import run


def _controller(model: Model, **overrides) -> jaxugv.ControllerParams:
    fields = dict(
        Q=model.Q,
        R=model.R,
        P=model.P,
        u_max=20.0,
        inv_gamma=0.0,
        w_bound=(np.inf,) * model.nw,
        tp=0.5,
    )
    fields.update(overrides)
    return jaxugv.ControllerParams(**{k: jnp.asarray(v, jnp.float64) for k, v in fields.items()})


# ------------------------------------------------------------------ the unicycle (SPEC §10)
def test_registry_holds_both_built_in_models_and_rejects_unknown_names():
    assert {"thesis", "unicycle"} <= set(model_names())
    assert get_model("unicycle") is UNICYCLE and get_model(UNICYCLE) is UNICYCLE
    with pytest.raises(KeyError, match="'hovercraft'"):
        get_model("hovercraft")
    with pytest.raises(ValueError, match="Q"):
        Model(**{**UNICYCLE.__dict__, "name": "broken", "Q": (1.0, 2.0)})


def test_unicycle_costates_and_saddle_point_equal_the_closed_forms():
    rng = np.random.default_rng(5)
    cp = _controller(UNICYCLE, inv_gamma=1 / 7.0)
    Qx, Qy, Qth, Qv = UNICYCLE.Q
    R1, R2 = UNICYCLE.R
    for _ in range(20):
        s = rng.uniform([-20, -20, -3, -5], [20, 20, 3, 5])
        r = rng.uniform([-20, -20, -3, -2], [20, 20, 3, 2])
        u, w, lam = rng.uniform(-5, 5, 2), rng.uniform(-0.3, 0.3, 2), rng.normal(0, 10, 4)
        x, y, th, v = s
        l1, l2, l3, l4 = lam
        d = jnp.zeros(4)
        got = pmp.costate_rhs(*map(jnp.asarray, (s, u, w, lam, r)), d, cp, UNICYCLE)
        expected = [
            -2 * Qx * (x - r[0]),
            -2 * Qy * (y - r[1]),
            -2 * Qth * (th - r[2]) + l1 * v * np.sin(th) - l2 * v * np.cos(th),
            -2 * Qv * (v - r[3]) - l1 * np.cos(th) - l2 * np.sin(th),
        ]
        # fastmath sin/cos agree with libm to ~1 ulp; costates ~1e3: 1e-10 relative is loose
        np.testing.assert_allclose(np.asarray(got), expected, rtol=1e-10, atol=1e-9)
        u_star, w_star = pmp.saddle_point(jnp.asarray(s), jnp.asarray(lam), d, cp, UNICYCLE)
        a = np.clip(-l4 / (2 * R1), -20, 20)
        omega = np.clip(-l3 / (2 * R2), -20, 20)
        np.testing.assert_allclose(np.asarray(u_star), [a, omega], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(np.asarray(w_star), [l4 / 14.0, l3 / 14.0], rtol=1e-12)


def _unicycle_sdot(s, u):
    """SPEC §10 written out with plain ``jnp`` trigonometry (no disturbance)."""
    return jnp.stack([s[3] * jnp.cos(s[2]), s[3] * jnp.sin(s[2]), u[1], u[0]])


def test_unicycle_pmp_matches_a_direct_optimisation():
    H, M = 100, 50  # PMP steps; direct intervals (two PMP steps each)
    cp = _controller(UNICYCLE, tp=0.3)  # single shooting from lam = 0 (Tp = 0.5: issue 10)
    s0, r = jnp.array([0.0, 0.4, 0.3, 1.0]), jnp.array([1.0, 0.0, 0.0, 0.0])
    solve = jax.jit(
        lambda s0, r, cp: pmp.solve_shooting(
            s0, r, jnp.zeros(4), jnp.zeros(4), cp, horizon_steps=H, model=UNICYCLE, tol=1e-10
        )
    )
    sol = solve(s0, r, cp)
    assert int(sol.status) == jaxugv.CONVERGED
    z = pmp.predict(sol.lam0, s0, r, jnp.zeros(4), cp, horizon_steps=H, model=UNICYCLE,
                    keep_path=True)  # fmt: skip
    u = np.asarray(jax.vmap(lambda zi: pmp.optimal_control(zi[:4], zi[4:], jnp.zeros(4), cp,
                                                           UNICYCLE))(z))  # fmt: skip
    z = np.asarray(z)
    assert np.all(np.abs(u) < 10.0)  # unsaturated: the smooth comparison applies
    Q, R, P = (np.asarray(a) for a in (cp.Q, cp.R, cp.P))
    e = z[:, :4] - np.asarray(r)
    L = (Q * e * e).sum(1) + (R * u * u).sum(1)
    h = float(cp.tp) / H
    J_pmp = (
        h / 3 * (L[0] + L[-1] + 4 * L[1:-1:2].sum() + 2 * L[2:-1:2].sum()) + (P * e[-1] ** 2).sum()
    )

    value_and_grad = jax.jit(jax.value_and_grad(partial(direct_cost, sdot=_unicycle_sdot)))

    def fun(x):
        v, g = value_and_grad(jnp.asarray(x).reshape(M, 2), s0, r, cp.Q, cp.R, cp.P, cp.tp)
        return float(v), np.asarray(g, float).ravel()

    res = minimize(fun, np.zeros(2 * M), jac=True, method="L-BFGS-B",
                   options=dict(maxiter=20000, ftol=0.0, gtol=1e-10, maxcor=50))  # fmt: skip
    U, J_dir = res.x.reshape(M, 2), float(res.fun)
    assert np.abs(fun(res.x)[1]).max() < 1e-7  # a stationary point of the direct problem
    # Piecewise-constant controls cost, to leading order, sum_i R_i Delta^2/12 ∫ udot_i^2 more
    # than the continuous optimum (the same estimate as the thesis model's test in test_pmp):
    # a wrong costate would change the gap at first order.
    delta = float(cp.tp) / M
    udot = np.diff(u, axis=0) / h
    gap = float((R * udot**2).sum() * h * delta**2 / 12)
    assert J_dir - J_pmp == pytest.approx(gap, rel=0.05)
    # first control: the direct U0 is the interval mean of u*, within |udot| Delta / 2 + O(D^2)
    tol = np.abs(udot).max(0) * delta / 2 + np.abs(np.diff(u, 2, axis=0)).max(0) / h**2 * delta**2
    assert np.all(np.abs(U[0] - np.asarray(sol.u0)) <= tol)


def test_unicycle_formation_tracks_slots_with_the_masters_heading():
    from jaxugv.formation.shapes import formation_references

    s = jnp.array([[2.0, 1.0, 0.5, 0.3], [0.0, 0.0, 0.0, 0.0], [1.0, 1.0, 0.0, 0.0]])
    ref = formation_references(s, jnp.array([10.0, 5.0, 0.0, 0.0]), 3.0, UNICYCLE)
    for k in (1, 2):  # SPEC §10: (x0 + rho cos(theta0 + 2 pi k/(N-1)), ..., theta0, 0)
        a = 0.5 + 2 * np.pi * k / 2
        expected = [2.0 + 3.0 * np.cos(a), 1.0 + 3.0 * np.sin(a), 0.5, 0.0]
        np.testing.assert_allclose(np.asarray(ref[k]), expected, rtol=1e-14, atol=1e-14)


# ------------------------------------------------------------------ a model in one test file
def double_integrator(s, u, w, d):
    """Planar double integrator: ``(x, y, vx, vy)``, ``u = (ax, ay)``, ``w`` on the velocities."""
    return jnp.stack([s[2], s[3], u[0] + w[0], u[1] + w[1]]) + d


DOUBLE_INTEGRATOR = register(
    Model(
        name="double_integrator_test",
        states=("x", "y", "vx", "vy"),
        controls=("ax", "ay"),
        disturbances=("w1", "w2"),
        vector_field=double_integrator,
        position=lambda s: s[..., :2],
        heading=None,  # no heading: the formation keeps the world axes
        slot_reference=lambda slots, master: jnp.concatenate(
            [slots, jnp.zeros_like(slots)], axis=-1
        ),
        apf_states=(2, 3),  # a planar force accelerates
        consumption_control=0,
        Q=(10.0, 10.0, 1.0, 1.0),
        R=(1.0, 1.0),
        P=(5.0, 5.0, 1.0, 1.0),
        master_ref=(2.0, 1.0, 0.0, 0.0),
        initial_states=lambda n: np.stack([[-float(i), 0.0, 0.0, 0.0] for i in range(n)]),
    )
)


def test_a_linear_model_shoots_to_the_riccati_costate():
    # LQ: lam(0) = 2 S(0) e0 with S from the Riccati equation of (A, B) (helpers, scipy).
    cp = _controller(DOUBLE_INTEGRATOR, tp=0.3)
    s0, r = jnp.array([0.3, -0.2, 0.1, 0.05]), jnp.zeros(4)
    sol = pmp.solve_shooting(
        s0, r, jnp.zeros(4), jnp.zeros(4), cp, horizon_steps=40, model=DOUBLE_INTEGRATOR
    )
    A = np.block([[np.zeros((2, 2)), np.eye(2)], [np.zeros((2, 2)), np.zeros((2, 2))]])
    B = np.vstack([np.zeros((2, 2)), np.eye(2)])
    S0 = riccati_S0(A, B, DOUBLE_INTEGRATOR.Q, DOUBLE_INTEGRATOR.R, DOUBLE_INTEGRATOR.P, 0.3)
    # RK4 with h = 7.5e-3 on a linear flow: relative error ~ h^4 ~ 3e-9
    np.testing.assert_allclose(np.asarray(sol.lam0), 2 * S0 @ np.asarray(s0), rtol=1e-7)


def test_a_model_defined_in_a_test_file_runs_through_the_whole_pipeline(tmp_path):
    cfg = base_config(
        model=DOUBLE_INTEGRATOR.name,
        scenario=["ideal", "nominal"],
        seed=3,
        n_agents=3,
        t_stop=20.0,
        plots=False,
        progress=False,
    )
    cfg["formation"] = {"shape": "line"}
    result = run(cfg, tmp_path)
    rows = read_csv(tmp_path / "metrics.csv")
    header = list(rows[0])
    assert header[6:12] == ["err_x", "err_y", "err_vx", "err_vy", "consumption", "min_distance"]
    ideal = [r for r in rows if r["scenario"] == "ideal"]
    assert len(ideal) == 3 and all(r["status"] == "converged" for r in ideal)
    # LQ tracking without disturbance converges: every error far below the initial ~3 (the
    # 0.1 s horizon makes it slow: ~exp(-t / 2 s), so 20 s leave ~1e-4)
    for r in ideal:
        assert max(abs(float(r[k])) for k in ("err_x", "err_y", "err_vx", "err_vy")) < 1e-2
    loaded = jaxugv.load(tmp_path)
    assert loaded.n_agents == 3 and "err_vy" in loaded.metrics
    assert loaded.select(scenario="nominal").n_points == 1
    assert result["results"].columns[:6] == ("scenario", "gamma", "apf_radius",
                                             "apf_intensity", "seed", "agent")  # fmt: skip


def _plugin_package(root, module_text: str, entries: str) -> None:
    """An installed package as importlib.metadata sees one: a module and its dist-info, whose
    entry points declare ``entries`` in the group jaxugv.models."""
    (root / "my_vehicle.py").write_text(module_text)
    info = root / "my_vehicle-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: my-vehicle\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(f"[{PLUGIN_GROUP}]\n{entries}")


def test_a_users_model_is_a_plugin_loaded_only_when_selected(tmp_path, monkeypatch):
    # a package declares its model as an entry point; model=<name> loads it (and only then)
    _plugin_package(
        tmp_path,
        "import dataclasses\n"
        "from jaxugv.models.unicycle import UNICYCLE\n"
        "LOADED = True\n"
        "MODEL = dataclasses.replace(UNICYCLE, name='my_vehicle')\n"
        "def other():\n"
        "    return dataclasses.replace(UNICYCLE, name='my_other')\n",
        "my_vehicle = my_vehicle:MODEL\nmy_other = my_vehicle:other\n"
        "misnamed = my_vehicle:MODEL\nbroken = no_such_module:MODEL\n",
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "my_vehicle", raising=False)
    from jaxugv.studies.config import ConfigError, validate

    assert {"my_vehicle", "my_other", "broken"} <= set(model_names())
    assert "my_vehicle" not in sys.modules  # listed, not imported
    study = validate(base_config(model="my_vehicle"))
    assert study.model == "my_vehicle" and len(study.Q) == 4 and "my_vehicle" in sys.modules
    assert get_model("my_other").name == "my_other"  # a factory of no arguments
    with pytest.raises(ConfigError, match="'model' = 'misnamed'.*named 'misnamed'"):
        validate(base_config(model="misnamed"))
    with pytest.raises(ConfigError, match="'model' = 'broken'.*no_such_module"):
        validate(base_config(model="broken"))
    # hydra's model group offers every plugin, as conf/model/<name>.yaml does the built-ins
    from jaxugv.studies.config import register_model_configs

    register_model_configs()
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        assert compose(config_name="config", overrides=["model=my_other"]).model == "my_other"


def test_no_module_is_imported_because_the_config_names_it(monkeypatch):
    monkeypatch.delitem(sys.modules, "this", raising=False)
    from jaxugv.studies.config import ConfigError, validate

    with pytest.raises(ConfigError, match="'model_module' = 'this': removed.*jaxugv.models"):
        validate(base_config(model_module="this"))
    with pytest.raises(ConfigError, match="'model' = 'this': unknown model"):
        validate(base_config(model="this"))
    assert "this" not in sys.modules
