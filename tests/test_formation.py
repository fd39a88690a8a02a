"""Formation shapes as data: each shape's slots, any N, turned with the master's heading."""

import math
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxugv.formation.shapes import SHAPES, formation_references, slot_offsets, slot_positions
from jaxugv.models.dynamics import THESIS
from jaxugv.models.unicycle import UNICYCLE


def _expected_offsets(shape: str, n: int) -> np.ndarray:
    """The shapes of the formation docstring, written out slot by slot."""
    out = []
    for k in range(1, n):
        side, rank = (1 if k % 2 else -1), (k + 1) // 2
        if shape == "polygon":
            a = 2 * math.pi * k / (n - 1)
            out.append((math.cos(a), math.sin(a)))
        elif shape == "line":
            out.append((0.0, side * rank))
        elif shape == "column":
            out.append((-k, 0.0))
        elif shape == "wedge":
            out.append((-rank, side * rank))
        elif shape == "grid":
            c = math.ceil(math.sqrt(n))
            out.append((-(k // c), k % c))
    return np.asarray(out, dtype=float).reshape(-1, 2)


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("n", [2, 3, 6, 10])
def test_slots_of_every_shape_for_any_number_of_agents(shape, n):
    offsets = slot_offsets(shape, n, scale=2.5)
    assert offsets.shape == (n - 1, 2)
    np.testing.assert_allclose(offsets, 2.5 * _expected_offsets(shape, n), atol=1e-12)
    # every slot distinct and away from the master (no two followers told to collide)
    points = np.vstack([[0.0, 0.0], offsets])
    d = np.linalg.norm(points[:, None] - points[None], axis=-1) + np.eye(n) * 1e9
    chord = 2 * 2.5 * math.sin(math.pi / max(n - 1, 2))  # polygon: neighbouring vertices
    nearest = min(2.5, chord) if shape == "polygon" else 2.5  # other shapes: unit spacing
    assert d.min() > 0.99 * nearest


def test_unknown_shape_names_the_value():
    with pytest.raises(ValueError, match="'ring'"):
        slot_offsets("ring", 4)


@pytest.mark.parametrize("shape", SHAPES)
def test_slots_turn_with_the_masters_heading_and_follow_its_position(shape):
    theta = 0.7
    s = jnp.array([[3.0, -1.0, theta, 0.5]] + [[0.0, 0.0, 0.0, 0.0]] * 5)
    got = np.asarray(slot_positions(s, 2.0, UNICYCLE, shape))
    rot = np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])
    expected = np.array([3.0, -1.0]) + slot_offsets(shape, 6, 2.0) @ rot.T
    np.testing.assert_allclose(got, expected, atol=1e-12)


def _spec_polygon(x0: float, th0: float, k: int, n: int, rho: float) -> tuple[float, float]:
    """SPEC §5 slot ``k`` of ``n - 1``, in plain Python floats (libm): ``(xr, thr)``."""
    a = th0 + 2 * math.pi * k / (n - 1)
    xr = x0 + rho * math.cos(a)
    yr = x0 * math.tan(th0) + rho * math.sin(a)
    return xr, math.atan(yr / xr)


def _rounding_bound(x0, th0, k, n, rho) -> tuple[float, float]:
    """A bound on ``|jaxugv - libm|`` for ``(xr, thr)`` from float64 error propagation.

    Both sides round each operation (``+ * /`` correctly, ``sin cos tan atan`` within 1 ulp in
    libm and XLA alike) and XLA may contract ``a + b c`` into one FMA, so their results differ
    by at most ``C = 4`` units of ``eps`` relative per operation, carried through the formula:
    ``d xr <= C eps (|x0| + 2 rho (1 + |a|))`` (the sum, the product and ``cos a`` with its
    argument's rounding ``eps |a|``), ``d yr`` the same with ``|x0 tan th0| (2 + |th0|)``, and
    ``d atan(y/x) = (x dy - y dx) / (x^2 + y^2)`` plus the rounding of the quotient and of atan.
    """
    eps, c = np.finfo(float).eps, 4.0
    a = th0 + 2 * math.pi * k / (n - 1)
    xr = x0 + rho * math.cos(a)
    yr = x0 * math.tan(th0) + rho * math.sin(a)
    dx = c * eps * (abs(x0) + 2 * rho * (1 + abs(a)))
    dy = c * eps * (abs(x0 * math.tan(th0)) * (2 + abs(th0)) + 2 * rho * (1 + abs(a)))
    q = yr / xr
    dth = (abs(xr) * dy + abs(yr) * dx) / (xr * xr + yr * yr)
    dth += c * eps * (abs(q) / (1 + q * q) + abs(math.atan(q)))
    return dx, dth


def test_thesis_polygon_is_spec_section_5_to_rounding():
    # SPEC §5 (the thesis' arithmetic) against its formula in plain Python, for the pentagon of
    # six agents at 200 random master states (xr < 0 included: atan, not atan2, as the thesis)
    # and the square of five at one state. Not bitwise: XLA evaluates sin / cos / atan with its
    # own kernels, vectorised and fused (FMA) differently in a jitted batch than op by op, so
    # both differ from libm by rounding (measured: up to ~1e2 ulp in thr where xr nearly
    # cancels); the bound is the float64 error propagation of _rounding_bound.
    rng = np.random.default_rng(5)
    n, rho = 6, 3.0
    states = np.zeros((200, n, 3))
    states[:, 0, 0] = rng.uniform(-20.0, 20.0, 200)  # x0
    states[:, 0, 1] = rng.uniform(-2.0, 2.0, 200)  # v0 (ignored by the slots)
    states[:, 0, 2] = rng.uniform(-1.4, 1.4, 200)  # theta0
    states[:, 1:] = rng.uniform(-5.0, 5.0, (200, n - 1, 3))  # followers (ignored)
    master_ref = jnp.array([10.0, 0.0, 0.5])
    batched = jax.jit(
        jax.vmap(lambda s: formation_references(s, master_ref, jnp.asarray(rho), THESIS))
    )
    refs = np.asarray(batched(jnp.asarray(states)))
    got, expected, bound = [], [], []
    for b in range(len(states)):
        x0, th0 = states[b, 0, 0], states[b, 0, 2]
        for k in range(1, n):
            xr, thr = _spec_polygon(x0, th0, k, n, rho)
            dx, dth = _rounding_bound(x0, th0, k, n, rho)
            got.append(refs[b, k])
            expected.append([xr, 0.0, thr])
            bound.append([dx, 0.0, dth])
    got, expected, bound = np.asarray(got), np.asarray(expected), np.asarray(bound)
    assert np.any(expected[:, 0] < 0) and np.any(expected[:, 0] > 0)
    excess = np.abs(got - expected) - bound
    assert np.all(excess <= 0), (np.max(excess), got[np.argmax(excess.max(1))])
    # the master's row is its reference, copied: bitwise
    np.testing.assert_array_equal(refs[:, 0], np.broadcast_to(master_ref, (len(states), 3)))

    # eagerly, the thesis' square of five agents
    s = jnp.array([[7.3, 0.4, 0.31], [5.1, 0, 0], [5.2, 0, 0], [5.3, 0, 0], [5.4, 0, 0]])
    ref = np.asarray(formation_references(s, master_ref, jnp.asarray(3.0), THESIS))
    for k in range(1, 5):
        xr, thr = _spec_polygon(7.3, 0.31, k, 5, 3.0)
        dx, dth = _rounding_bound(7.3, 0.31, k, 5, 3.0)
        assert abs(ref[k, 0] - xr) <= dx and ref[k, 1] == 0.0 and abs(ref[k, 2] - thr) <= dth
    np.testing.assert_array_equal(ref[0], [10.0, 0.0, 0.5])


@pytest.mark.parametrize("model", [THESIS, UNICYCLE], ids=lambda m: m.name)
@pytest.mark.parametrize("shape", ["polygon", "grid"])
def test_start_on_the_slots_has_no_formation_error_at_t0(model, shape):
    """``start=slots``: the master at the model's start, each follower on its slot, so its
    reference at ``t_0`` (eq. 3.1 around the master) is its own state."""
    from tests_support import base_config

    from jaxugv.studies.build import point_params, study_points
    from jaxugv.studies.config import validate

    cfg = base_config(model=model.name, n_agents=7, start="slots", formation={"shape": shape})
    cfg.update(scenario="ideal", formation_radius=2.5, master_ref=list(model.master_ref))
    study = validate(cfg)
    s0 = np.asarray(point_params(study, study_points(study)[0]).s0)
    np.testing.assert_array_equal(s0[0], model.initial_states(7)[0])
    ref = formation_references(jnp.asarray(s0), jnp.asarray(model.master_ref), 2.5, model, shape)
    np.testing.assert_allclose(np.asarray(ref[1:]), s0[1:], rtol=0, atol=1e-12)
    moved = np.abs(s0[1:] - model.initial_states(7)[1:]).max()
    assert moved > 0.5  # not the model's start


@pytest.mark.parametrize("model", [THESIS, UNICYCLE], ids=lambda m: m.name)
def test_start_on_a_grid_keeps_every_pair_at_least_the_spacing_apart(model):
    from jaxugv.formation.shapes import start_states

    s0 = start_states(model, 30, "grid", 3.0, "polygon", 1.5)
    p = np.asarray(model.position(jnp.asarray(s0)))
    d = np.linalg.norm(p[:, None] - p[None], axis=-1)[np.triu_indices(30, 1)]
    assert abs(d.min() - 1.5) < 1e-9  # neighbours at the spacing, none closer
    np.testing.assert_array_equal(s0[0], model.initial_states(30)[0])


@pytest.mark.parametrize(
    ("keys", "message"),
    [
        ({"start": "circle"}, "config key 'start' = 'circle'"),
        ({"start": "grid", "start_spacing": 0}, "config key 'start_spacing' = 0.0: must be > 0"),
    ],
)
def test_bad_start_keys_are_refused_by_name(keys, message):
    from tests_support import base_config

    from jaxugv.options import ConfigError
    from jaxugv.studies.config import validate

    with pytest.raises(ConfigError, match=re.escape(message)):
        validate(base_config(**keys))
