"""Formation shapes as data: each shape's slots, any N, turned with the master's heading."""

import math

import jax.numpy as jnp
import numpy as np
import pytest

from jaxugv.dynamics import THESIS
from jaxugv.formation import SHAPES, formation_references, slot_offsets, slot_positions
from jaxugv.unicycle import UNICYCLE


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


def test_thesis_polygon_is_spec_section_5_exactly():
    # SPEC §5, the thesis' arithmetic: bitwise, so the thesis results cannot move
    s = jnp.array([[7.3, 0.4, 0.31], [5.1, 0, 0], [5.2, 0, 0], [5.3, 0, 0], [5.4, 0, 0]])
    ref = formation_references(s, jnp.array([10.0, 0.0, 0.5]), jnp.asarray(3.0), THESIS)
    x0, th0 = 7.3, 0.31
    for k in range(1, 5):
        a = th0 + 2 * math.pi * k / 4
        xr = x0 + 3.0 * math.cos(a)
        yr = x0 * math.tan(th0) + 3.0 * math.sin(a)
        np.testing.assert_allclose(np.asarray(ref[k]), [xr, 0.0, math.atan(yr / xr)], rtol=1e-15)
    np.testing.assert_array_equal(np.asarray(ref[0]), [10.0, 0.0, 0.5])
