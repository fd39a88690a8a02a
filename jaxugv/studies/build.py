"""The one place that knows both the config and the library: :class:`Study` -> pytrees.

The study points are the cross product of the axes of :data:`jaxugv.results.axes.AXES` (in registry
order: ``scenario x gamma x seed x apf.radius x apf.intensity x Tp x ...``; an axis the config
gives as a scalar has one value). Every axis only changes values, so all points are one batch
of one compiled call. A point with ``apf.intensity = null`` has the APF off (intensity 0 in the
batch). Scenario semantics (SPEC §3): *ideal* has no plant disturbance and plain NMPC;
*nominal* has the seed's disturbance in the plant and plain NMPC; *robust* adds the min-max game
with ``1/gamma`` in the prediction. ``gamma`` is only meaningful for robust points; plain points
report it as ``inf`` (:func:`jaxugv.results.axes.normalise`).

Every entry point (run, thesis, montecarlo, tune, the benchmarks) goes through
:func:`study_batch` (or its pieces :func:`study_points`, :func:`point_params`,
:func:`stack_params`, :func:`make_problem`).
"""

from __future__ import annotations

import dataclasses
import itertools
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

import jaxugv
from jaxugv.formation.shapes import start_states
from jaxugv.models.model import get_model
from jaxugv.results import axes as ax
from jaxugv.sim.disturbance import constant_draw
from jaxugv.studies.config import Study


@dataclass(frozen=True)
class StudyPoint:
    """Coordinates of one study point (one row block of ``metrics.csv``).

    ``coords`` holds every axis by config key (normalised: missing values where an axis does not
    apply). Attribute access by column name: ``point.gamma``, ``point.apf_radius``, ``point.Tp``.
    """

    index: int
    coords: dict = field(default_factory=dict)
    study: str = ""  # name of the study the point belongs to (thesis job)

    def __getattr__(self, name):
        axis = ax.BY_COLUMN.get(name)
        if axis is None or name.startswith("_"):
            raise AttributeError(name)
        return self.coords.get(axis.key, axis.missing)

    @property
    def columns(self) -> dict:
        """``{column: value}`` of every axis, plus ``study`` and ``point``."""
        values = {axis.column: self.coords.get(axis.key, axis.missing) for axis in ax.AXES}
        return {**values, "study": self.study, "point": self.index}

    @property
    def label(self) -> str:
        parts = [self.scenario]
        if self.scenario == "robust":
            parts.append(f"gamma{self.gamma:g}")
        if self.seed is not None:
            parts.append(f"seed{self.seed}")
        if self.apf_intensity is not None:
            parts.append(f"r{self.apf_radius:g}_m{self.apf_intensity:g}")
        return "_".join(parts) + f"_p{self.index}"


def make_point(index: int, study: Study, name: str = "", **coords) -> StudyPoint:
    """A point of ``study`` from coordinates by column name (``scenario="robust", gamma=4.0,
    seed=42, apf_radius=1.0``), named ``name`` (the ``study`` column); every axis not given
    takes the study's value (APF off when ``apf_intensity`` is not given), then the point is
    normalised."""
    raw = {axis.key: study.scalar(axis.key) for axis in ax.AXES}
    raw.update({"apf.radius": None, "apf.intensity": None})
    for column, value in coords.items():
        if column not in ax.BY_COLUMN:
            raise KeyError(f"unknown axis {column!r}; axes: {', '.join(ax.BY_COLUMN)}")
        axis = ax.BY_COLUMN[column]
        missing = value is None or (column == "gamma" and value == axis.missing)
        raw[axis.key] = value if missing else axis.parse(axis.key, value)
    return StudyPoint(index, ax.normalise(raw, study.settings), name)


def study_points(study: Study) -> list[StudyPoint]:
    """The cross product of the study axes, in row order."""
    keys = [axis.key for axis in ax.AXES]
    product = itertools.product(*(study.values(k) for k in keys))
    return [
        StudyPoint(i, ax.normalise(dict(zip(keys, values)), study.settings))
        for i, values in enumerate(product)
    ]


def point_key(point: StudyPoint) -> tuple:
    """The coordinates that fix a point's parameters (equal keys: identical lanes)."""
    return tuple(point.coords.get(axis.key, axis.missing) for axis in ax.AXES)


def unique_points(points: list[StudyPoint]) -> tuple[np.ndarray, np.ndarray]:
    """``(first, inverse)``: indices of the first point of each distinct key (in order), and
    for every point the position of its key in ``first`` (``points[i]`` is lane ``inverse[i]``).

    Plain-NMPC points repeat across ``gamma`` (it is ``inf`` for them), ideal points across
    ``seed`` (``None``) and APF-off points across ``apf.radius``: only the distinct ones run.
    """
    lane_of: dict[tuple, int] = {}
    first, inverse = [], []
    for i, point in enumerate(points):
        key = point_key(point)
        if key not in lane_of:
            lane_of[key] = len(first)
            first.append(i)
        inverse.append(lane_of[key])
    return np.asarray(first, dtype=np.int64), np.asarray(inverse, dtype=np.int64)


def coordinate_columns(study: Study) -> tuple[str, ...]:
    """The axis columns of a study's tables: SPEC §9's, then its swept others."""
    return ax.columns(study.swept)


def point_coords(points: list[StudyPoint], columns=ax.SPEC_COLUMNS) -> dict[str, np.ndarray]:
    """Coordinate arrays ``[P]`` of the points (missing values: -1, nan, "")."""
    coords = {}
    for name in columns:
        axis = ax.BY_COLUMN[name]
        coords[name] = axis.to_array([getattr(p, name) for p in points])
    coords["study"] = np.asarray([p.study for p in points], dtype=str)
    coords["point"] = np.asarray([p.index for p in points], dtype=np.int64)
    return coords


def make_problem(study: Study) -> jaxugv.Problem:
    """Static structure (one compile per distinct value): the study's options objects, the APF
    off (``apf.placement`` None) where no point has an intensity."""
    return jaxugv.Problem(
        n_agents=study.n_agents,
        n_steps=study.n_steps,
        model=get_model(study.model),
        solver=study.solver,
        formation=study.formation,
        apf=study.apf if study.apf_on else study.apf.replace(placement=None),
        disturbance=study.disturbance,
        failure=study.failure,
    )


def _value(point: StudyPoint, name: str, default):
    value = getattr(point, name)
    return default if value is None else value


def _start(study: Study, point: StudyPoint, model) -> np.ndarray:
    """The point's initial states from ``start`` / ``start_spacing`` (slots at its scale)."""
    radius = _value(point, "formation_radius", study.values("formation_radius")[0])
    start = study.start
    return start_states(
        model, study.n_agents, start.start, radius, study.formation.shape, start.spacing
    )


def point_params(study: Study, point: StudyPoint, s0=None) -> jaxugv.ScenarioParams:
    """:class:`jaxugv.ScenarioParams` of one study point: the study's settings with the point's
    axis values (``s0``: initial states, default those of the study's ``start``,
    :func:`jaxugv.formation.shapes.start_states`)."""
    model = get_model(study.model)
    n = study.n_agents
    per_agent = lambda v: np.tile(np.asarray(v, dtype=np.float64), (n, 1))
    unused = lambda key: study.values(key)[0]  # a value the point does not depend on
    if point.scenario != "ideal" and point.seed is None:
        raise ValueError(f"point {point.index}: scenario {point.scenario!r} needs a seed")
    if point.apf_intensity is not None and point.apf_radius is None:
        raise ValueError(f"point {point.index}: apf_intensity set without apf_radius")
    disturbed = point.seed is not None
    w_bar = np.asarray(study.w_bar, dtype=np.float64) * _value(point, "w_scale", 1.0)
    if disturbed:
        w = constant_draw(study.disturbance.kind, point.seed, n, w_bar)
    else:
        w, w_bar = np.zeros((n, model.nw)), np.zeros(model.nw)
    w_bound = np.full(model.nw, np.inf) if study.w_bound is None else np.asarray(study.w_bound)
    return jaxugv.ScenarioParams(
        s0=_start(study, point, model) if s0 is None else np.asarray(s0, dtype=np.float64),
        master_ref=np.asarray(study.master_ref, dtype=np.float64),
        Q=per_agent(study.Q),
        R=per_agent(study.R),
        P=per_agent(study.P),
        w=w,
        inv_gamma=np.float64(0.0 if point.scenario != "robust" else 1.0 / point.gamma),
        w_bound=w_bound,
        u_max=np.float64(point.u_max),
        tp=np.float64(point.Tp),
        ts=np.float64(study.Ts),
        formation_radius=np.float64(_value(point, "formation_radius", unused("formation_radius"))),
        apf_radius=np.float64(_value(point, "apf_radius", 1.0)),
        apf_intensity=np.float64(_value(point, "apf_intensity", 0.0)),
        topology_radius=np.float64(_value(point, "topology_radius", unused("topology_radius"))),
        w_bar=w_bar,
        dist_seed=np.int64(0 if point.seed is None else point.seed),
        dist_period=np.float64(_value(point, "disturbance_period", 1.0)),
        dist_tau=np.float64(_value(point, "disturbance_tau", 1.0)),
        w_sequence=np.float64(0.0),
    )


def stack_params(params: list[jaxugv.ScenarioParams]) -> jaxugv.ScenarioParams:
    """Stack per-point params on a leading batch axis ``B`` (``jnp`` arrays, float64 but for
    the integer seed)."""

    def stack(*values):
        integral = np.asarray(values[0]).dtype.kind in "iu"
        return jnp.asarray(np.stack(values), dtype=jnp.int64 if integral else jnp.float64)

    return jaxugv.ScenarioParams(*(stack(*field) for field in zip(*params)))


@dataclass(frozen=True)
class StudyBatch:
    """Everything a study run needs: its points, the distinct lanes and their batched params."""

    study: Study
    problem: jaxugv.Problem
    points: list[StudyPoint]
    first: np.ndarray  # [L] the first point of each distinct lane
    inverse: np.ndarray  # [P] the lane of every point
    params: jaxugv.ScenarioParams  # [L, ...]
    columns: tuple[str, ...]  # coordinate columns of the tables


def shard_lanes(n_lanes: int, shard: int, num_shards: int) -> np.ndarray:
    """The distinct lanes of job ``shard`` of ``num_shards``: the ``shard``-th of
    ``num_shards`` contiguous blocks of ``0..n_lanes-1``, sizes differing by at most one
    (``np.array_split``); the blocks are disjoint and their union is every lane."""
    return np.array_split(np.arange(n_lanes, dtype=np.int64), num_shards)[shard]


def shard_batch(batch: StudyBatch, shard: int, num_shards: int) -> StudyBatch:
    """The share of job ``shard`` of ``num_shards`` of ``batch``: its distinct lanes
    (:func:`shard_lanes`) and the points that are those lanes, in study order, each keeping its
    study-wide ``index`` (so the shards' tables merge back into the unsharded one). A job whose
    block is empty (more jobs than lanes) has no points. ``num_shards = 1``: ``batch`` itself."""
    if num_shards == 1:
        return batch
    lanes = shard_lanes(len(batch.first), shard, num_shards)
    local = np.full(len(batch.first), -1, dtype=np.int64)
    local[lanes] = np.arange(len(lanes))
    keep = np.flatnonzero(local[batch.inverse] >= 0)
    take = lambda a: a[lanes]
    return dataclasses.replace(
        batch,
        points=[batch.points[i] for i in keep],
        first=np.searchsorted(keep, batch.first[lanes]),
        inverse=local[batch.inverse[keep]],
        params=jax.tree.map(take, batch.params),
    )


def study_batch(study: Study) -> StudyBatch:
    """The config-to-batch builder: points, de-duplicated lanes, problem and stacked params."""
    points = study_points(study)
    first, inverse = unique_points(points)
    params = stack_params([point_params(study, points[i]) for i in first])
    columns = coordinate_columns(study)
    return StudyBatch(study, make_problem(study), points, first, inverse, params, columns)
