"""The one place that knows both the config and the library: :class:`Study` -> pytrees.

The study points are the cross product ``scenario x gamma x seed x apf.radius x apf.intensity``
(in that order). Every axis only changes values, so all points are one batch of one compiled
call. A point with ``apf.intensity = null`` has the APF off (intensity 0 in the batch).
Scenario semantics
(SPEC §3): *ideal* has no plant disturbance and plain NMPC; *nominal* has the seed's disturbance
in the plant and plain NMPC; *robust* adds the min-max game with ``1/gamma`` in the prediction.
``gamma`` is only meaningful for robust points; plain points report it as ``inf``.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

import jaxugv
from experiments.config import Study


@dataclass(frozen=True)
class StudyPoint:
    """Coordinates of one study point (one row block of ``metrics.csv``)."""

    index: int
    scenario: str
    gamma: float  # inf for plain NMPC
    seed: int | None  # None in the ideal scenario (no disturbance)
    apf_radius: float | None = None
    apf_intensity: float | None = None  # None: APF off
    study: str = ""  # name of the study the point belongs to (thesis job)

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


def study_points(study: Study) -> list[StudyPoint]:
    """The cross product of the study axes, in row order."""
    points = []
    axes = (study.scenario, study.gamma, study.seed, study.apf_radius, study.apf_intensity)
    for i, (scenario, gamma, seed, radius, intensity) in enumerate(itertools.product(*axes)):
        points.append(
            StudyPoint(
                index=i,
                scenario=scenario,
                gamma=gamma if scenario == "robust" else float("inf"),
                seed=None if scenario == "ideal" else seed,
                apf_radius=None if intensity is None else radius,
                apf_intensity=intensity,
            )
        )
    return points


def point_key(point: StudyPoint) -> tuple:
    """The coordinates that fix a point's parameters (equal keys: identical lanes)."""
    return (point.scenario, point.gamma, point.seed, point.apf_radius, point.apf_intensity)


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


def point_coords(points: list[StudyPoint]) -> dict[str, np.ndarray]:
    """Coordinate arrays ``[P]`` of the points (missing values: seed -1, APF values nan)."""
    nan = float("nan")
    return {
        "scenario": np.asarray([p.scenario for p in points], dtype=str),
        "gamma": np.asarray([p.gamma for p in points], dtype=np.float64),
        "seed": np.asarray([-1 if p.seed is None else p.seed for p in points], dtype=np.int64),
        "apf_radius": np.asarray(
            [nan if p.apf_radius is None else p.apf_radius for p in points], dtype=np.float64
        ),
        "apf_intensity": np.asarray(
            [nan if p.apf_intensity is None else p.apf_intensity for p in points], dtype=np.float64
        ),
        "study": np.asarray([p.study for p in points], dtype=str),
        "point": np.asarray([p.index for p in points], dtype=np.int64),
    }


def initial_states(n_agents: int) -> np.ndarray:
    """Thesis initial states ``(5, 0, 0), (5.1, 0, 0), ...`` [N, 3]."""
    return np.stack([[5.0 + 0.1 * i, 0.0, 0.0] for i in range(n_agents)])


def make_problem(study: Study) -> jaxugv.Problem:
    """Static structure (one compile per distinct value)."""
    return jaxugv.Problem(
        n_agents=study.n_agents,
        n_steps=study.n_steps,
        horizon_steps=study.horizon_steps,
        max_iter=study.max_iter,
        tol=study.tol,
        method=study.method,
        warm_start=study.warm_start,
        line_search=study.line_search,
        apf_placement=study.apf_placement if study.apf_on else None,
        topology=study.topology,
    )


def point_params(study: Study, point: StudyPoint) -> jaxugv.ScenarioParams:
    """:class:`jaxugv.ScenarioParams` of one study point."""
    n = study.n_agents
    per_agent = lambda v: np.tile(np.asarray(v, dtype=np.float64), (n, 1))
    w = np.zeros(2) if point.seed is None else jaxugv.thesis_disturbance(point.seed, study.w_bar)
    w_bound = np.full(2, np.inf) if study.w_bound is None else np.asarray(study.w_bound)
    return jaxugv.ScenarioParams(
        s0=initial_states(n),
        master_ref=np.asarray(study.master_ref),
        Q=per_agent(study.Q),
        R=per_agent(study.R),
        P=per_agent(study.P),
        w=w,
        inv_gamma=np.float64(0.0 if point.scenario != "robust" else 1.0 / point.gamma),
        w_bound=w_bound,
        u_max=np.float64(study.u_max),
        tp=np.float64(study.Tp),
        ts=np.float64(study.Ts),
        formation_radius=np.float64(study.formation_radius),
        apf_radius=np.float64(1.0 if point.apf_radius is None else point.apf_radius),
        apf_intensity=np.float64(0.0 if point.apf_intensity is None else point.apf_intensity),
        topology_radius=np.float64(study.topology_radius),
    )


def stack_params(params: list[jaxugv.ScenarioParams]) -> jaxugv.ScenarioParams:
    """Stack per-point params on a leading batch axis ``B`` (float64 ``jnp`` arrays)."""
    return jaxugv.ScenarioParams(
        *(jnp.asarray(np.stack(field), dtype=jnp.float64) for field in zip(*params))
    )
