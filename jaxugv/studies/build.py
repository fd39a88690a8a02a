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
from collections.abc import Sequence
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

import jaxugv
from jaxugv.formation.shapes import start_states
from jaxugv.models.model import get_model
from jaxugv.results import axes as ax
from jaxugv.sim.disturbance import constant_draws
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


class PointTable(Sequence):
    """Study points as columns: ``arrays {axis key: [P]}`` (normalised, missing values as
    :meth:`jaxugv.results.axes.Axis.to_array` writes them), their study-wide ``index [P]`` and
    ``study [P]`` names. A sequence of :class:`StudyPoint` (made on access), so a study of 10^6
    points holds a few arrays, not 10^6 objects."""

    def __init__(self, arrays: dict[str, np.ndarray], index=None, study=None):
        n = len(next(iter(arrays.values())))
        self.arrays = arrays
        self.index = np.arange(n, dtype=np.int64) if index is None else np.asarray(index)
        self.study = np.full(n, "", dtype=str) if study is None else np.asarray(study, dtype=str)

    @classmethod
    def of(cls, points) -> PointTable:
        """The table of ``points`` (a table, or a sequence of :class:`StudyPoint`)."""
        if isinstance(points, PointTable):
            return points
        arrays = {
            a.key: a.to_array([p.coords.get(a.key, a.missing) for p in points]) for a in ax.AXES
        }
        index = np.asarray([p.index for p in points], dtype=np.int64)
        return cls(arrays, index, [p.study for p in points])

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, i):
        if isinstance(i, slice | np.ndarray | list):
            return self.take(np.arange(len(self))[i] if isinstance(i, slice) else i)
        coords = {a.key: a.from_array(self.arrays[a.key][i]) for a in ax.AXES}
        return StudyPoint(int(self.index[i]), coords, str(self.study[i]))

    def take(self, indices) -> PointTable:
        """The points ``indices`` (an index array or a boolean mask)."""
        arrays = {k: v[indices] for k, v in self.arrays.items()}
        return PointTable(arrays, self.index[indices], self.study[indices])

    def named(self, study: str) -> PointTable:
        """The points, of study ``study``."""
        return PointTable(self.arrays, self.index, np.full(len(self), study, dtype=str))

    def column(self, name: str) -> np.ndarray:
        """The coordinate array ``[P]`` of column ``name`` (``point``: the index)."""
        if name == "point":
            return self.index
        if name == "study":
            return self.study
        return self.arrays[ax.BY_COLUMN[name].key]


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


def study_points(study: Study) -> PointTable:
    """The cross product of the study axes, in row order
    (:func:`jaxugv.results.axes.product_arrays`)."""
    return PointTable(ax.product_arrays(study.axes, study.settings))


def unique_points(points) -> tuple[np.ndarray, np.ndarray]:
    """``(first, inverse)``: indices of the first point of each distinct key (in order), and
    for every point the position of its key in ``first`` (``points[i]`` is lane ``inverse[i]``).

    Plain-NMPC points repeat across ``gamma`` (it is ``inf`` for them), ideal points across
    ``seed`` (``None``) and APF-off points across ``apf.radius``: only the distinct ones run.
    Vectorised (:func:`jaxugv.results.axes.unique_rows` of the axis columns).
    """
    table = PointTable.of(points)
    return ax.unique_rows([table.arrays[axis.key] for axis in ax.AXES])


def coordinate_columns(study: Study) -> tuple[str, ...]:
    """The axis columns of a study's tables: SPEC §9's, then its swept others."""
    return ax.columns(study.swept)


def point_coords(points, columns=ax.SPEC_COLUMNS) -> dict[str, np.ndarray]:
    """Coordinate arrays ``[P]`` of the points (missing values: -1, nan, "")."""
    table = PointTable.of(points)
    return {name: table.column(name) for name in (*columns, "study", "point")}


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


def _start(study: Study, radius: np.ndarray, model) -> np.ndarray:
    """Initial states ``[L, N, nx]`` from ``start`` / ``start_spacing``, for the formation
    radius of every lane (``nan``: the study's first; one computation per distinct radius)."""
    radius = np.where(np.isnan(radius), study.values("formation_radius")[0], radius)
    distinct, which = np.unique(radius, return_inverse=True)
    start = study.start
    states = [
        start_states(model, study.n_agents, start.start, r, study.formation.shape, start.spacing)
        for r in distinct
    ]
    return np.stack(states)[which.ravel()]


def _check_points(points: PointTable) -> None:
    """A disturbed point needs a seed, an APF intensity a radius (the first offender named)."""
    a = points.arrays
    bad = (a["scenario"] != "ideal") & (a["seed"] == -1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        scenario = str(a["scenario"][i])
        raise ValueError(f"point {points.index[i]}: scenario {scenario!r} needs a seed")
    bad = ~np.isnan(a["apf.intensity"]) & np.isnan(a["apf.radius"])
    if bad.any():
        raise ValueError(
            f"point {points.index[np.flatnonzero(bad)[0]]}: apf_intensity set without apf_radius"
        )


def lane_params(study: Study, points, s0=None) -> jaxugv.ScenarioParams:
    """:class:`jaxugv.ScenarioParams` ``[L, ...]`` (numpy) of study points: the study's
    settings with each point's axis values (``s0 [L, N, nx]``: initial states, default those
    of the study's ``start``, :func:`jaxugv.formation.shapes.start_states`). Vectorised over
    the points: the same values, bit for bit, as one point at a time."""
    points = PointTable.of(points)
    _check_points(points)
    a, L = points.arrays, len(points)
    model = get_model(study.model)
    n, nw = study.n_agents, model.nw
    value = lambda key, default: np.where(np.isnan(a[key]), default, a[key])  # noqa: E731
    unused = lambda key: value(key, study.values(key)[0])  # noqa: E731  (not depended on)
    per_agent = lambda v: np.broadcast_to(np.asarray(v, np.float64), (L, n, len(v))).copy()  # noqa: E731
    disturbed = a["seed"] != -1
    scale = value("w_scale", 1.0)[:, None]
    w_bar = np.where(disturbed[:, None], np.asarray(study.w_bar, np.float64) * scale, 0.0)
    w = np.zeros((L, n, nw))
    w[disturbed] = constant_draws(study.disturbance.kind, a["seed"][disturbed], n, w_bar[disturbed])
    w_bound = np.full(nw, np.inf) if study.w_bound is None else np.asarray(study.w_bound)
    robust = a["scenario"] == "robust"
    with np.errstate(divide="ignore"):
        inv_gamma = np.where(robust, 1.0 / a["gamma"], 0.0)
    scalar = lambda v: np.full(L, v, dtype=np.float64)  # noqa: E731
    start = (
        _start(study, a["formation_radius"], model) if s0 is None else np.asarray(s0, np.float64)
    )
    return jaxugv.ScenarioParams(
        s0=start,
        master_ref=np.broadcast_to(
            np.asarray(study.master_ref, np.float64), (L, len(study.master_ref))
        ),
        Q=per_agent(study.Q),
        R=per_agent(study.R),
        P=per_agent(study.P),
        w=w,
        inv_gamma=inv_gamma,
        w_bound=np.broadcast_to(w_bound, (L, nw)),
        u_max=a["u_max"].astype(np.float64),
        tp=a["Tp"].astype(np.float64),
        ts=scalar(study.Ts),
        formation_radius=unused("formation_radius"),
        apf_radius=value("apf.radius", 1.0),
        apf_intensity=value("apf.intensity", 0.0),
        topology_radius=unused("topology_radius"),
        w_bar=w_bar,
        dist_seed=np.where(disturbed, a["seed"], 0).astype(np.int64),
        dist_period=value("disturbance.period", 1.0),
        dist_tau=value("disturbance.tau", 1.0),
        w_sequence=scalar(0.0),
    )


def point_params(study: Study, point: StudyPoint, s0=None) -> jaxugv.ScenarioParams:
    """:class:`jaxugv.ScenarioParams` of one study point (:func:`lane_params` of it alone)."""
    s0 = None if s0 is None else np.asarray(s0, dtype=np.float64)[None]
    return jax.tree.map(lambda v: v[0], lane_params(study, [point], s0))


def as_batch(params: jaxugv.ScenarioParams) -> jaxugv.ScenarioParams:
    """Stacked numpy params as the ``jnp`` batch of the closed loop (float64 but for the
    integer seed)."""

    def convert(v):
        integral = np.asarray(v).dtype.kind in "iu"
        return jnp.asarray(v, dtype=jnp.int64 if integral else jnp.float64)

    return jax.tree.map(convert, params)


def stack_params(params: list[jaxugv.ScenarioParams]) -> jaxugv.ScenarioParams:
    """Stack per-point params on a leading batch axis ``B`` (:func:`as_batch` of them)."""
    stacked = (np.stack([np.asarray(v) for v in field]) for field in zip(*params))
    return as_batch(jaxugv.ScenarioParams(*stacked))


@dataclass(frozen=True)
class StudyBatch:
    """Everything a study run needs: its points, the distinct lanes and their batched params."""

    study: Study
    problem: jaxugv.Problem
    points: PointTable | list[StudyPoint]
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
        points=PointTable.of(batch.points).take(keep),
        first=np.searchsorted(keep, batch.first[lanes]),
        inverse=local[batch.inverse[keep]],
        params=jax.tree.map(take, batch.params),
    )


def study_batch(study: Study) -> StudyBatch:
    """The config-to-batch builder: points, de-duplicated lanes, problem and stacked params."""
    points = study_points(study)
    first, inverse = unique_points(points)
    params = as_batch(lane_params(study, points.take(first)))
    columns = coordinate_columns(study)
    return StudyBatch(study, make_problem(study), points, first, inverse, params, columns)
