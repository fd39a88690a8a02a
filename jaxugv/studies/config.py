"""Validation of a study config (SPEC §9) before anything is compiled.

:func:`validate` takes the plain dict of a composed hydra config and returns a :class:`Study`, or
raises :class:`ConfigError` whose message names the offending key and value. Every axis of the
registry :data:`jaxugv.results.axes.AXES` (``scenario``, ``gamma``, ``seed``, ``apf.radius``,
``apf.intensity``, ``Tp``, ``u_max``, ``formation_radius``, ``topology_radius``, ``w_scale``,
``disturbance.period``, ``disturbance.tau``) may be a list: the lists are the vectorised axes of
the study. The model (``model=<name>``, :mod:`jaxugv.models.model`) fixes the lengths of ``Q, R, P,
master_ref`` and supplies their defaults where the config leaves them ``null``.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from jaxugv.analysis.worstcase import DAMAGES, Attack
from jaxugv.formation.apf import PLACEMENTS
from jaxugv.formation.shapes import SHAPES
from jaxugv.formation.topology import TOPOLOGIES
from jaxugv.models.model import (
    PLUGIN_GROUP,
    Model,
    PluginError,
    get_model,
    model_names,
    plugin_names,
)
from jaxugv.ocp.pmp import reachable_tolerance
from jaxugv.results import axes as ax
from jaxugv.results.axes import MAX_SEED, SCENARIOS, ConfigError
from jaxugv.sim.disturbance import KINDS as DISTURBANCE_KINDS
from jaxugv.sim.rollout import WARM_STARTS, Problem

METHODS = ("broyden", "newton")
log = logging.getLogger(__name__)
__all__ = ["ConfigError", "MAX_SEED", "SCENARIOS", "Study", "validate"]


def register_model_configs() -> None:
    """``model=<name>`` selects every installed model plugin: one entry of hydra's ``model``
    config group per plugin (``model: <name>``), as ``conf/model/<name>.yaml`` is for the
    built-in models. Reads the plugins' names only; none is imported."""
    from hydra.core.config_store import ConfigStore

    store = ConfigStore.instance()
    for name in plugin_names():
        store.store(group="model", name=name, node={"model": name}, package="_global_")


register_model_configs()  # every entry point imports this module before hydra composes


@dataclass(frozen=True)
class Study:
    """A validated study: the values of every axis, and the settings shared by every point."""

    model: str
    axes: dict[str, tuple]  # every registered axis (jaxugv.results.axes.AXES): its values
    swept: tuple[str, ...]  # the axes given as lists (coordinate columns of their own)
    n_agents: int
    master_ref: tuple[float, ...]
    t_stop: float
    Ts: float
    horizon_steps: int
    w_bar: tuple[float, ...]
    w_bound: tuple[float, ...] | None
    Q: tuple[float, ...]
    R: tuple[float, ...]
    P: tuple[float, ...]
    apf_placement: str
    topology: str
    safety_radius: float
    method: str
    max_iter: int
    tol: float
    rtol: float = Problem._field_defaults["rtol"]  # solver.rtol
    warm_start: str = "quadratic"
    line_search: int = 0
    formation_shape: str = "polygon"
    disturbance_kind: str = "constant"
    disturbance_shared: bool = True
    segments: int = 1
    continuation: int | None = None
    max_neighbors: int | None = None  # topology_max_neighbors (None: all pairs)
    cell_capacity: int = Problem._field_defaults["cell_capacity"]  # topology_cell_capacity
    lanes_last: bool = Problem._field_defaults["lanes_last"]  # solver.lanes_last

    def values(self, key: str) -> tuple:
        """The values of axis ``key``."""
        return self.axes[key]

    def scalar(self, key: str):
        """The value of an axis that is not swept over several values."""
        values = self.axes[key]
        if len(values) != 1:
            ax.fail(key, list(values), "this use takes one value, not a list")
        return values[0]

    def with_axis(self, key: str, values) -> Study:
        """This study with axis ``key`` set to ``values`` (a tuple; checked by the axis)."""
        parse = ax.BY_KEY[key].parse
        return dataclasses.replace(
            self, axes={**self.axes, key: tuple(parse(key, v) for v in values)}
        )

    @property
    def settings(self) -> dict[str, Any]:
        """The study-level settings the axes' applicability depends on."""
        return {
            "disturbance.kind": self.disturbance_kind,
            "topology": self.topology,
            "n_agents": self.n_agents,
        }

    scenario = property(lambda self: self.axes["scenario"])
    gamma = property(lambda self: self.axes["gamma"])
    seed = property(lambda self: self.axes["seed"])
    apf_radius = property(lambda self: self.axes["apf.radius"])
    apf_intensity = property(lambda self: self.axes["apf.intensity"])
    Tp = property(lambda self: self.scalar("Tp"))
    u_max = property(lambda self: self.scalar("u_max"))
    formation_radius = property(lambda self: self.scalar("formation_radius"))
    topology_radius = property(lambda self: self.scalar("topology_radius"))

    @property
    def n_steps(self) -> int:
        return round(self.t_stop / self.Ts)

    @property
    def apf_on(self) -> bool:
        return any(m is not None for m in self.apf_intensity)


_fail = ax.fail
_number = ax.number
_integer = ax.integer


def _as_list(value) -> list:
    return list(value) if isinstance(value, list | tuple) else [value]


def _vector(key: str, value, length: int, **checks) -> tuple[float, ...]:
    if not isinstance(value, list | tuple) or len(value) != length:
        _fail(key, value, f"must be a list of {length} numbers")
    return tuple(_number(f"{key}[{i}]", v, **checks) for i, v in enumerate(value))


def _choice(key: str, value, allowed) -> str:
    if value not in allowed:
        _fail(key, value, f"expected one of {', '.join(map(str, allowed))}")
    return value


def _rtol(value) -> float:
    """``solver.rtol``: the relative part of the stopping threshold, in ``[0, 1)``."""
    value = _number("solver.rtol", value, nonneg=True)
    if value >= 1:
        _fail("solver.rtol", value, "must be < 1 (a relative tolerance, e.g. 1e-12)")
    return value


def _model_vector(cfg: dict, key: str, default: tuple, model: str, **checks) -> tuple:
    """``cfg[key]`` checked against the model's length; ``null``: the model's default."""
    value = cfg.get(key)
    if value is None:
        return tuple(float(v) for v in default)
    if not isinstance(value, list | tuple) or len(value) != len(default):
        _fail(key, value, f"model {model!r} takes a list of {len(default)} numbers")
    return tuple(_number(f"{key}[{i}]", v, **checks) for i, v in enumerate(value))


def _model(cfg: dict) -> Model:
    """The study's model: registered, or an installed plugin
    (:data:`jaxugv.models.model.PLUGIN_GROUP`);
    no module is imported because the config names it."""
    if "model_module" in cfg:
        _fail(
            "model_module",
            cfg["model_module"],
            f"removed: a model of your own is a plugin, an entry point of the group "
            f"{PLUGIN_GROUP!r} that your package declares (README: adding a vehicle)",
        )
    name = cfg.get("model", "thesis")
    if not isinstance(name, str) or name not in model_names():
        _fail("model", name, f"unknown model; registered: {', '.join(model_names())}")
    try:
        return get_model(name)
    except PluginError as err:
        _fail("model", name, str(err))


def validate(cfg: dict) -> Study:
    """Check a study config; return a :class:`Study` or raise :class:`ConfigError`."""
    model, name = _model(cfg), cfg.get("model", "thesis")
    axes, swept = ax.parse_axes(cfg)
    apf = cfg.get("apf") or {}
    if any(m is not None for m in axes["apf.intensity"]) and None in axes["apf.radius"]:
        _fail("apf.radius", apf.get("radius"), "must be > 0 when apf.intensity is set")
    Ts = _number("Ts", cfg.get("Ts"), positive=True)
    t_stop = _number("t_stop", cfg.get("t_stop"), positive=True)
    if abs(t_stop / Ts - round(t_stop / Ts)) > 1e-9 * max(1.0, t_stop / Ts):
        _fail("t_stop", t_stop, f"must be a multiple of Ts = {Ts}")
    solver = cfg.get("solver") or {}
    disturbance = cfg.get("disturbance") or {}
    kind = _choice("disturbance.kind", disturbance.get("kind", "constant"), DISTURBANCE_KINDS)
    if kind == "sequence":
        _fail("disturbance.kind", kind, "a sequence is an array given in Python (see README)")
    shared = disturbance.get("shared", True)
    if not isinstance(shared, bool):
        _fail("disturbance.shared", shared, "must be true or false")
    formation = cfg.get("formation") or {}
    w_bound = cfg.get("w_bound")
    horizon_steps = _integer("horizon_steps", cfg.get("horizon_steps"), minimum=1)
    segments = _integer("solver.segments", solver.get("segments", 1), minimum=1)
    if horizon_steps % segments:
        _fail("solver.segments", segments, f"must divide horizon_steps = {horizon_steps}")
    continuation = solver.get("continuation")
    if continuation is not None:
        continuation = _integer("solver.continuation", continuation, minimum=1)
    lanes_last = _flag(
        solver, "lanes_last", Problem._field_defaults["lanes_last"], "solver.lanes_last"
    )
    if lanes_last and not model.lanes_last:
        _fail("solver.lanes_last", lanes_last, f"model {name!r} does not declare lanes_last")
    max_neighbors = cfg.get("topology_max_neighbors")
    if max_neighbors is not None:
        max_neighbors = _integer("topology_max_neighbors", max_neighbors, minimum=1)
    study = Study(
        model=name,
        axes=axes,
        swept=swept,
        n_agents=_integer("n_agents", cfg.get("n_agents"), minimum=1),
        master_ref=_model_vector(cfg, "master_ref", model.master_ref, name),
        t_stop=t_stop,
        Ts=Ts,
        horizon_steps=horizon_steps,
        w_bar=_vector("w_bar", cfg.get("w_bar"), model.nw, nonneg=True),
        w_bound=None if w_bound is None else _vector("w_bound", w_bound, model.nw, nonneg=True),
        Q=_model_vector(cfg, "Q", model.Q, name, positive=True),
        R=_model_vector(cfg, "R", model.R, name, positive=True),
        P=_model_vector(cfg, "P", model.P, name, positive=True),
        apf_placement=_choice("apf.placement", apf.get("placement"), PLACEMENTS),
        topology=_choice("topology", cfg.get("topology"), TOPOLOGIES),
        safety_radius=_number("safety_radius", cfg.get("safety_radius"), positive=True),
        method=_choice("solver.method", solver.get("method"), METHODS),
        max_iter=_integer("solver.max_iter", solver.get("max_iter"), minimum=1),
        tol=_number("solver.tol", solver.get("tol"), positive=True),
        rtol=_rtol(solver.get("rtol", Problem._field_defaults["rtol"])),
        warm_start=_choice("solver.warm_start", solver.get("warm_start", "quadratic"), WARM_STARTS),
        line_search=_integer("solver.line_search", solver.get("line_search", 0), minimum=0),
        segments=segments,
        continuation=continuation,
        lanes_last=lanes_last,
        formation_shape=_choice("formation.shape", formation.get("shape", "polygon"), SHAPES),
        disturbance_kind=kind,
        disturbance_shared=shared,
        max_neighbors=max_neighbors,
        cell_capacity=_integer(
            "topology_cell_capacity",
            cfg.get("topology_cell_capacity", Problem._field_defaults["cell_capacity"]),
            minimum=1,
        ),
    )
    _check_solvable(study, model)
    return study


#: Single shooting diverges from this horizon on (s) with the thesis weights (SPEC §11).
SINGLE_SHOOTING_MAX_TP = 0.5
#: The longest multiple-shooting segment that converges from the thesis' starts (s, issue 10).
SEGMENT_MAX = 0.1


def _check_solvable(study: Study, model: Model) -> None:
    """Refuse what cannot give the model's answer, warn about what is known to fail (before
    anything compiles): a sample ``Ts`` longer than the horizon ``Tp`` (the plant would run past
    the prediction), a ``solver.tol`` below one rounding unit of the start's terminal costate
    (:func:`jaxugv.ocp.pmp.reachable_tolerance`; ``solver.rtol`` lifts the threshold with
    ``|lam|``), single shooting from ``Tp`` = :data:`SINGLE_SHOOTING_MAX_TP`."""
    for tp in study.axes["Tp"]:
        if study.Ts > tp * (1 + 1e-12):
            _fail("Ts", study.Ts, f"must be <= the prediction horizon Tp = {tp}")
    error = np.asarray(study.master_ref) - np.asarray(model.initial_states(study.n_agents))[0]
    floor = reachable_tolerance(study.P, error)
    scale = floor / np.finfo(np.float64).eps
    if study.tol + study.rtol * scale < floor:
        _fail(
            "solver.tol",
            study.tol,
            f"float64 cannot meet it: the start's terminal costate (~{scale:.3g}) resolves to "
            f"{floor:.2g}; use solver.tol >= {floor:.2g} or solver.rtol",
        )
    long = [tp for tp in study.axes["Tp"] if tp >= SINGLE_SHOOTING_MAX_TP]
    if long and study.segments == 1:
        segments = math.ceil(max(long) / SEGMENT_MAX)
        log.warning(
            "Tp = %s with single shooting (solver.segments=1): it diverges from Tp = %g s with "
            "the thesis weights (SPEC §11); set solver.segments so that Tp / segments <= %g s "
            "(e.g. solver.segments=%d, a divisor of horizon_steps)",
            ", ".join(map(str, long)), SINGLE_SHOOTING_MAX_TP, SEGMENT_MAX, segments,
        )  # fmt: skip


@dataclass(frozen=True)
class RunOptions:
    """How a study runs (not what it computes): chunking, figures, progress, resume."""

    chunk_size: int | None
    plots: bool
    max_plots: int
    progress: bool
    resume: bool
    record_every: int = 1  # trajectory samples kept for the figures (every k-th)
    devices: int | None = None  # local devices a chunk is sharded over (None: all)
    compilation_cache: str | None = None  # persistent XLA cache directory (None: off)
    animate: bool = False  # GIF of the formation for the first points (jaxugv.viz.animation)
    max_animations: int = 4  # at most this many points get a GIF


def _flag(cfg: dict, key: str, default: bool, name: str | None = None) -> bool:
    value = cfg.get(key, default)
    if not isinstance(value, bool):
        _fail(name or key, value, "must be true or false")
    return value


def validate_options(cfg: dict) -> RunOptions:
    """The run options of ``cfg`` (``progress``, ``resume``, ``chunk_size``, ``plots``, ...)."""
    chunk = cfg.get("chunk_size")
    devices = cfg.get("devices")
    cache = cfg.get("compilation_cache")
    if cache is not None and (not isinstance(cache, str) or not cache.strip()):
        _fail("compilation_cache", cache, "must be a directory path or null")
    return RunOptions(
        chunk_size=None if chunk is None else _integer("chunk_size", chunk, minimum=1),
        plots=_flag(cfg, "plots", True),
        max_plots=_integer("max_plots", cfg.get("max_plots", 12), minimum=0),
        progress=_flag(cfg, "progress", True),
        resume=_flag(cfg, "resume", True),
        record_every=_integer("record_every", cfg.get("record_every", 1), minimum=1),
        devices=None if devices is None else _integer("devices", devices, minimum=1),
        compilation_cache=cache,
        animate=_flag(cfg, "animate", False),
        max_animations=_integer("max_animations", cfg.get("max_animations", 4), minimum=1),
    )


@dataclass(frozen=True)
class MonteCarloOptions:
    """Seeds and statistics of ``experiments/montecarlo.py``."""

    seeds: tuple[int, ...]
    n_boot: int
    boot_seed: int
    confidence: float
    mc_plots: bool


def validate_montecarlo(cfg: dict) -> MonteCarloOptions:
    """``seed_list`` (explicit seeds) or ``seeds`` (a count: seeds 0..n-1), bootstrap keys."""
    seed_list = cfg.get("seed_list")
    if seed_list is not None:
        if not isinstance(seed_list, list | tuple) or not seed_list:
            _fail("seed_list", seed_list, "must be a non-empty list of seeds (or null)")
        seeds = tuple(_integer("seed_list", s, minimum=0) for s in seed_list)
        if len(set(seeds)) != len(seeds):
            _fail("seed_list", seed_list, "must not repeat a seed")
    else:
        seeds = tuple(range(_integer("seeds", cfg.get("seeds"), minimum=1)))
    for s in seeds:
        if s > MAX_SEED:
            _fail("seed_list" if seed_list is not None else "seeds", s, f"must be <= {MAX_SEED}")
    confidence = _number("confidence", cfg.get("confidence", 0.95), positive=True)
    if confidence >= 1:
        _fail("confidence", confidence, "must be in (0, 1)")
    return MonteCarloOptions(
        seeds=seeds,
        n_boot=_integer("n_boot", cfg.get("n_boot", 2000), minimum=1),
        boot_seed=_integer("boot_seed", cfg.get("boot_seed", 0), minimum=0),
        confidence=confidence,
        mc_plots=_flag(cfg, "mc_plots", True),
    )


@dataclass(frozen=True)
class WorstCaseOptions:
    """The ``worstcase`` keys of ``experiments/worstcase.py`` and ``tune.py worst_case=true``."""

    attack: Attack = Attack()  # the static ascent options (jaxugv.analysis.worstcase)
    restarts: int = 4  # random restarts batched by vmap
    mc_samples: int = 64  # Monte-Carlo constant draws scored for comparison (seeds 0..n-1)
    seed: int = 0  # of the random restarts (jaxugv.analysis.worstcase.random_starts)
    init_from_mc: bool = True  # restart 0 starts from the point's worst Monte-Carlo draw
    eval_batch: int = 32  # (point, disturbance) pairs per compiled evaluation call


def validate_worstcase(cfg: dict, study: Study) -> WorstCaseOptions:
    """Check the ``worstcase`` mapping of ``cfg`` against the validated ``study``."""
    wc = cfg.get("worstcase")
    if not isinstance(wc, dict):
        _fail("worstcase", wc, "must be a mapping (see conf/worstcase.yaml)")
    known = {
        "intervals", "shared", "iterations", "learning_rate", "damage", "state_weight",
        "restarts", "mc_samples", "seed", "init_from_mc", "eval_batch",
    }  # fmt: skip
    for key in wc:
        if key not in known:
            _fail(f"worstcase.{key}", wc[key], f"unknown key; expected some of {sorted(known)}")
    damage = _choice("worstcase.damage", wc.get("damage", Attack().damage), DAMAGES)
    if damage == "min_distance" and study.n_agents < 2:
        _fail("worstcase.damage", damage, f"needs n_agents >= 2 (n_agents = {study.n_agents})")
    if study.disturbance_kind not in ("constant", "per_agent"):
        _fail(
            "disturbance.kind",
            study.disturbance_kind,
            "the worst-case study scores the seed's constant draw: expected constant or per_agent",
        )
    weight = wc.get("state_weight")
    shared = wc.get("shared", Attack().shared)
    if not isinstance(shared, bool):
        _fail("worstcase.shared", shared, "must be true or false")
    default = Attack()
    attack = Attack(
        intervals=_integer(
            "worstcase.intervals", wc.get("intervals", default.intervals), minimum=1
        ),
        shared=shared,
        iterations=_integer(
            "worstcase.iterations", wc.get("iterations", default.iterations), minimum=1
        ),
        learning_rate=_number(
            "worstcase.learning_rate", wc.get("learning_rate", default.learning_rate), positive=True
        ),
        damage=damage,
        state_weight=None
        if weight is None
        else _vector("worstcase.state_weight", weight, len(study.Q), positive=True),
    )
    if attack.intervals > study.n_steps + 1:
        _fail(
            "worstcase.intervals",
            attack.intervals,
            f"must be <= the run's {study.n_steps + 1} samples",
        )
    return WorstCaseOptions(
        attack=attack,
        restarts=_integer(
            "worstcase.restarts", wc.get("restarts", WorstCaseOptions.restarts), minimum=1
        ),
        mc_samples=_integer(
            "worstcase.mc_samples", wc.get("mc_samples", WorstCaseOptions.mc_samples), minimum=1
        ),
        seed=_integer("worstcase.seed", wc.get("seed", WorstCaseOptions.seed), minimum=0),
        init_from_mc=_flag(
            wc, "init_from_mc", WorstCaseOptions.init_from_mc, name="worstcase.init_from_mc"
        ),
        eval_batch=_integer(
            "worstcase.eval_batch", wc.get("eval_batch", WorstCaseOptions.eval_batch), minimum=1
        ),
    )
