"""Study axes as data: one :class:`Axis` per sweepable parameter (SPEC §9, §14).

Each axis is defined once, here: its config key, how one value is parsed and checked, when it
applies to a study point and what it reads when it does not (its "missing" value), and its
coordinate column (the key with dots as underscores). Everything else derives from
:data:`AXES`: config validation, the cross product of a study, de-duplication of equal points,
the manifest and fingerprint, the columns of ``metrics.csv`` / ``results.npz`` /
``montecarlo.csv``, and :func:`jaxugv.load`. Every axis only changes values of
:class:`jaxugv.ScenarioParams` (``experiments/build.py`` maps a point's settings to them), so
new values of any axis never recompile.

The SPEC §9 axes (``scenario, gamma, apf.radius, apf.intensity, seed``) are always columns;
the others become columns when a study sweeps them (a list value in the config).

Missing values: ``gamma`` is ``inf`` for plain NMPC (ideal, nominal), ``seed`` is ``None`` in
the ideal scenario (no disturbance), the APF radius is ``None`` when the APF is off, and the
disturbance axes are ``None`` where the scenario or the disturbance kind does not use them. In
arrays ``None`` is ``-1`` (integers), ``nan`` (floats) or ``""`` (strings); in csv a blank.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from jaxugv.options import fail, integer, number

SCENARIOS = ("ideal", "nominal", "robust")
MAX_SEED = 2**32 - 1  # numpy's RandomState (MATLAB-compatible draw) takes 32-bit seeds


def _scenario(key, value):
    if value not in SCENARIOS:
        fail(key, value, f"unknown scenario; expected one of {', '.join(SCENARIOS)}")
    return value


def _positive(key, value):
    return number(key, value, positive=True)


def _nonneg(key, value):
    return number(key, value, nonneg=True)


def _seed(key, value):
    return integer(key, value, minimum=0, maximum=MAX_SEED)


def _intensity(key, value):
    return None if value is None else number(key, value, nonneg=True)


def _radius(key, value):
    return None if value is None else number(key, value, positive=True)


def _always(point: dict, settings: dict) -> bool:
    return True


def _robust(point, settings):
    return point["scenario"] == "robust"


def _disturbed(point, settings):
    return point["scenario"] != "ideal"


def _apf_on(point, settings):
    return point["apf.intensity"] is not None


def _formation(point, settings):
    return settings.get("n_agents", 2) > 1  # a single vehicle has no formation


def _radius_links(point, settings):
    # the link radius decides which pairs the APF acts between (radius topology only)
    return settings.get("topology") == "radius" and _apf_on(point, settings)


def _kind_is(kind: str):
    return lambda point, settings: (
        _disturbed(point, settings) and (settings.get("disturbance.kind") == kind)
    )


@dataclass(frozen=True)
class Axis:
    """One sweepable parameter (see the module docstring)."""

    key: str  # config key, e.g. "apf.radius"
    dtype: str  # "str" | "float" | "int": the coordinate array's type
    parse: Callable[[str, Any], Any]  # (key, one value) -> canonical value or ConfigError
    applies: Callable[[dict, dict], bool] = _always  # (point, study settings) -> bool
    missing: Any = None  # the point's value where the axis does not apply
    reads: tuple[str, ...] = ()  # the point keys ``applies`` reads (:func:`normalise_arrays`)

    @property
    def column(self) -> str:
        """Coordinate / csv column name: the key with dots as underscores."""
        return self.key.replace(".", "_")

    def to_array(self, values) -> np.ndarray:
        """Coordinates ``[P]`` of values (``None``: -1, nan or "")."""
        if self.dtype == "str":
            return np.asarray(["" if v is None else v for v in values], dtype=str)
        if self.dtype == "int":
            return np.asarray([-1 if v is None else v for v in values], dtype=np.int64)
        return np.asarray([np.nan if v is None else v for v in values], dtype=np.float64)

    def from_array(self, value):
        """The plain value of one coordinate (inverse of :meth:`to_array`)."""
        if self.dtype == "str":
            return str(value) or None
        if self.dtype == "int":
            return None if int(value) == -1 else int(value)
        value = float(value)
        return None if math.isnan(value) else value


#: The registry, in cross-product (row) order.
AXES: tuple[Axis, ...] = (
    Axis("scenario", "str", _scenario),
    Axis("gamma", "float", _positive, _robust, math.inf, ("scenario",)),
    Axis("seed", "int", _seed, _disturbed, None, ("scenario",)),
    Axis("apf.radius", "float", _radius, _apf_on, None, ("apf.intensity",)),
    Axis("apf.intensity", "float", _intensity),
    Axis("Tp", "float", _positive),
    Axis("u_max", "float", _positive),
    Axis("formation_radius", "float", _positive, _formation, None),
    Axis("topology_radius", "float", _positive, _radius_links, None, ("apf.intensity",)),
    Axis("w_scale", "float", _nonneg, _disturbed, None, ("scenario",)),
    Axis("disturbance.period", "float", _positive, _kind_is("piecewise"), None, ("scenario",)),
    Axis("disturbance.tau", "float", _positive, _kind_is("gauss_markov"), None, ("scenario",)),
)
BY_KEY = {axis.key: axis for axis in AXES}
BY_COLUMN = {axis.column: axis for axis in AXES}
#: Columns of the SPEC §9 axes, in ``metrics.csv`` order: always columns, swept or not.
SPEC_COLUMNS = ("scenario", "gamma", "apf_radius", "apf_intensity", "seed")


def lookup(cfg: dict, key: str):
    """``cfg[key]`` for a dotted key (``"apf.radius"`` -> ``cfg["apf"]["radius"]``)."""
    node = cfg
    for part in key.split("."):
        node = (node or {}).get(part) if isinstance(node, dict) else None
    return node


def parse_axes(cfg: dict) -> tuple[dict[str, tuple], tuple[str, ...]]:
    """``({key: values}, swept keys)`` of every axis in ``cfg``: a list value is swept (one
    compiled run over its values), a scalar is a one-value axis. Values are checked by the
    axis' parser (:class:`ConfigError` naming key and value)."""
    values, swept = {}, []
    for axis in AXES:
        raw = lookup(cfg, axis.key)
        if isinstance(raw, list | tuple):
            if not raw:
                fail(axis.key, raw, "a list axis must not be empty")
            swept.append(axis.key)
            values[axis.key] = tuple(axis.parse(axis.key, v) for v in raw)
        else:
            values[axis.key] = (axis.parse(axis.key, raw),)
    return values, tuple(swept)


def normalise(point: dict, settings: dict) -> dict:
    """The point with every axis that does not apply set to its missing value."""
    return {
        axis.key: point[axis.key] if axis.applies(point, settings) else axis.missing
        for axis in AXES
    }


def product_arrays(values: dict[str, tuple], settings: dict) -> dict[str, np.ndarray]:
    """The cross product of ``values`` (``{key: values}`` of every axis, registry order: the
    last axis varies fastest), normalised, as coordinate arrays ``{key: [P]}`` (missing values
    as :meth:`Axis.to_array` writes them): :func:`normalise` of every point, without a Python
    loop over the points. An axis' ``applies`` is evaluated once per combination of the values
    of the keys it ``reads`` (a few), then broadcast to the points."""
    shape = tuple(len(values[axis.key]) for axis in AXES)
    index = {  # the position of every point's value along each axis, [P]
        axis.key: np.broadcast_to(
            np.arange(n).reshape([n if j == i else 1 for j in range(len(shape))]), shape
        ).ravel()
        for i, (axis, n) in enumerate(zip(AXES, shape))
    }
    out = {}
    for axis in AXES:
        raw = axis.to_array(values[axis.key])[index[axis.key]]
        if axis.applies is _always:
            out[axis.key] = raw
            continue
        read = [BY_KEY[k] for k in axis.reads]
        combos = itertools.product(*(values[r.key] for r in read))
        table = np.asarray(
            [axis.applies(dict(zip(axis.reads, c)), settings) for c in combos], dtype=bool
        ).reshape([len(values[r.key]) for r in read])
        applies = table[tuple(index[r.key] for r in read)]
        out[axis.key] = np.where(applies, raw, axis.to_array([axis.missing]))
    return out


def unique_rows(columns: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """``(first, inverse)`` of the rows of equal-length ``columns`` in first-seen order: the
    first row of each distinct row, and every row's position among them (``nan == nan``)."""
    codes, sizes = [], []
    for column in columns:
        distinct, code = np.unique(column, return_inverse=True)  # equal_nan: one nan
        codes.append(code.ravel())
        sizes.append(len(distinct))
    if math.prod(sizes) < 2**62:
        key = np.ravel_multi_index(codes, sizes) if codes else np.zeros(0, dtype=np.int64)
    else:  # too many combinations for one int64: distinct rows of the code matrix
        key = np.unique(np.stack(codes, axis=1), axis=0, return_inverse=True)[1].ravel()
    _, first, inverse = np.unique(key, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")  # the distinct rows in first-seen order
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return first[order].astype(np.int64), rank[inverse.ravel()].astype(np.int64)


def columns(swept: tuple[str, ...] | list[str]) -> tuple[str, ...]:
    """Coordinate columns of a study: the SPEC §9 ones, then its swept others (registry order)."""
    extra = [a.column for a in AXES if a.key in swept and a.column not in SPEC_COLUMNS]
    return (*SPEC_COLUMNS, *extra)


def csv_coordinates(point: dict, names=None) -> dict:
    """A point's coordinates (``{column: plain value}``) as ``metrics.csv`` writes them
    (missing: blank). ``names``: the columns to write (default: those in ``point``)."""
    names = [c for c in BY_COLUMN if c in point] if names is None else names
    return {c: "" if point.get(c) is None else point[c] for c in names}
