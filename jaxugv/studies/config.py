"""Validation of a study config (SPEC §9) before anything is compiled.

:func:`validate` takes the plain dict of a composed hydra config and returns a :class:`Study`, or
raises :class:`ConfigError` whose message names the offending key and value. Every axis of the
registry :data:`jaxugv.results.axes.AXES` (``scenario``, ``gamma``, ``seed``, ``apf.radius``,
``apf.intensity``, ``Tp``, ``u_max``, ``formation_radius``, ``topology_radius``, ``w_scale``,
``disturbance.period``, ``disturbance.tau``) may be a list: the lists are the vectorised axes of
the study. The model (``model=<name>``, :mod:`jaxugv.models.model`) fixes the lengths of ``Q, R, P,
master_ref`` and supplies their defaults where the config leaves them ``null``.

The checks every study module's keys share are here too: :func:`fail` (the one
:class:`ConfigError` message, ``config key '<key>' = <value>: <why>``), :func:`number`,
:func:`integer`, :func:`flag`, :func:`choice`, :func:`vector`, :func:`numbers`,
:func:`multiple_of` (``t_stop`` and ``Ts``, a horizon and its step), :func:`segments_of`
(segments that divide ``horizon_steps``), :func:`one_value` (no list where a study sets the axis
itself) and :func:`fixed_value` (the one value a study is defined for).
"""

from __future__ import annotations

import dataclasses
import importlib.util
import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from jaxugv.analysis.worstcase import DAMAGES, Attack
from jaxugv.formation.apf import PLACEMENTS
from jaxugv.formation.options import ApfOptions, FormationOptions, StartOptions
from jaxugv.models.model import (
    PLUGIN_GROUP,
    Model,
    PluginError,
    get_model,
    model_names,
    plugin_names,
)
from jaxugv.ocp.options import (
    SATURATED_SEGMENT_MAX,
    SINGLE_SHOOTING_MAX_TP,
    SolverOptions,
    auto_segments,
    segments_of,
)
from jaxugv.ocp.pmp import reachable_tolerance
from jaxugv.options import ConfigError, boolean, choice, integer, lookup, number, section
from jaxugv.options import fail as fail
from jaxugv.results import axes as ax
from jaxugv.results.axes import MAX_SEED, SCENARIOS
from jaxugv.sim.options import DisturbanceOptions, FailureOptions

log = logging.getLogger(__name__)
__all__ = [
    "ConfigError", "MAX_SEED", "SCENARIOS", "Study", "validate",
    "choice", "fail", "fixed_value", "flag", "integer", "multiple_of", "number", "numbers",
    "one_value", "segments_of", "vector",
]  # fmt: skip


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
    """A validated study: the values of every axis, the settings shared by every point and
    the options objects of the :class:`jaxugv.Problem` it runs (:func:`jaxugv.studies.build.
    make_problem`)."""

    model: str
    axes: dict[str, tuple]  # every registered axis (jaxugv.results.axes.AXES): its values
    swept: tuple[str, ...]  # the axes given as lists (coordinate columns of their own)
    n_agents: int
    master_ref: tuple[float, ...]
    t_stop: float
    Ts: float
    w_bar: tuple[float, ...]
    w_bound: tuple[float, ...] | None
    Q: tuple[float, ...]
    R: tuple[float, ...]
    P: tuple[float, ...]
    solver: SolverOptions = SolverOptions()
    formation: FormationOptions = FormationOptions()
    apf: ApfOptions = ApfOptions(placement="prediction")  # placement: where the APF enters when on
    disturbance: DisturbanceOptions = DisturbanceOptions()
    failure: FailureOptions = FailureOptions()
    start: StartOptions = StartOptions()  # where the agents start (the points' s0)

    def values(self, key: str) -> tuple:
        """The values of axis ``key``."""
        return self.axes[key]

    def scalar(self, key: str):
        """The value of an axis that is not swept over several values."""
        values = self.axes[key]
        if len(values) != 1:
            fail(key, list(values), "this use takes one value, not a list")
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
            "disturbance.kind": self.disturbance.kind,
            "topology": self.apf.topology,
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


# ------------------------------------------------------------------ the shared checks
# Every study module checks its keys with these (and those of jaxugv.options: fail, number,
# integer, choice), so that a message always reads ``config key '<key>' = <value>: <why>``.


def flag(cfg: dict, key: str, default: bool, name: str | None = None) -> bool:
    """``cfg[key]`` (``default`` when absent), a bool; ``name``: the key the message names."""
    return boolean(name or key, cfg.get(key, default))


def vector(key: str, value, length: int, **checks) -> tuple[float, ...]:
    """A list of ``length`` numbers, each checked by :func:`number` (``positive``, ``nonneg``)."""
    if not isinstance(value, list | tuple) or len(value) != length:
        fail(key, value, f"must be a list of {length} numbers")
    return tuple(number(f"{key}[{i}]", v, **checks) for i, v in enumerate(value))


def numbers(
    key: str, values, *, length: int | None = None, positive: bool = False, nonneg: bool = False
) -> list[float]:
    """A non-empty list of finite numbers (``length`` of them when given; each ``> 0`` with
    ``positive``, ``>= 0`` with ``nonneg``); the message names the whole list."""
    if not isinstance(values, list | tuple) or not values:
        fail(key, values, "must be a non-empty list of numbers")
    if length is not None and len(values) != length:
        fail(key, values, f"must be a list of {length} numbers")
    for v in values:
        ok = isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
        if not ok or (positive and v <= 0) or (nonneg and v < 0):
            bound = " > 0" if positive else " >= 0" if nonneg else ""
            fail(key, values, f"must hold finite numbers{bound}")
    return [float(v) for v in values]


def multiple_of(key: str, value: float, step: float, step_key: str) -> int:
    """How many ``step`` (the value of ``step_key``) make ``value``: a whole number >= 1 of them,
    to a relative ``1e-9`` (``t_stop`` and ``Ts``; a horizon and its rk4 step)."""
    steps = value / step
    if round(steps) < 1 or abs(steps - round(steps)) > 1e-9 * max(1.0, steps):
        fail(key, value, f"must be a multiple of {step_key} = {step}")
    return round(steps)


def one_value(cfg: dict, keys, why: str) -> None:
    """Refuse a list (a swept axis) at any of the dotted ``keys``; ``why`` says what sets them
    instead."""
    for key in keys:
        value = lookup(cfg, key)
        if isinstance(value, list | tuple):
            fail(key, value, why)


def fixed_value(cfg: dict, key: str, want, why: str, default=None) -> None:
    """Refuse any value but ``want`` at the dotted ``key`` (absent: ``default``)."""
    value = lookup(cfg, key)
    value = default if value is None else value
    if value != want:
        fail(key, value, why)


# ------------------------------------------------------------------ the study
def _model_vector(cfg: dict, key: str, default: tuple, model: str, **checks) -> tuple:
    """``cfg[key]`` checked against the model's length; ``null``: the model's default."""
    value = cfg.get(key)
    if value is None:
        return tuple(float(v) for v in default)
    if not isinstance(value, list | tuple) or len(value) != len(default):
        fail(key, value, f"model {model!r} takes a list of {len(default)} numbers")
    return tuple(number(f"{key}[{i}]", v, **checks) for i, v in enumerate(value))


def _model(cfg: dict) -> Model:
    """The study's model: registered, or an installed plugin
    (:data:`jaxugv.models.model.PLUGIN_GROUP`);
    no module is imported because the config names it."""
    if "model_module" in cfg:
        fail(
            "model_module",
            cfg["model_module"],
            f"removed: a model of your own is a plugin, an entry point of the group "
            f"{PLUGIN_GROUP!r} that your package declares (README: adding a vehicle)",
        )
    name = cfg.get("model", "thesis")
    if not isinstance(name, str) or name not in model_names():
        fail("model", name, f"unknown model; registered: {', '.join(model_names())}")
    try:
        return get_model(name)
    except PluginError as err:
        fail("model", name, str(err))


def _apf_radius_given(cfg: dict, axes: dict) -> None:
    """An APF that is on (``apf.intensity`` set) needs a radius."""
    if any(m is not None for m in axes["apf.intensity"]) and None in axes["apf.radius"]:
        radius = (cfg.get("apf") or {}).get("radius")
        fail("apf.radius", radius, "must be > 0 when apf.intensity is set")


def _timing(cfg: dict) -> dict:
    """``Ts`` and ``t_stop``, a whole number of samples."""
    Ts = number("Ts", cfg.get("Ts"), positive=True)
    t_stop = number("t_stop", cfg.get("t_stop"), positive=True)
    multiple_of("t_stop", t_stop, Ts, "Ts")
    return dict(Ts=Ts, t_stop=t_stop)


def _weights(cfg: dict, model: Model, name: str) -> dict:
    """The vectors whose lengths the model fixes: ``master_ref``, ``w_bar``, ``w_bound``,
    ``Q``, ``R``, ``P`` (``null``: the model's default, where it has one)."""
    w_bound = cfg.get("w_bound")
    return dict(
        master_ref=_model_vector(cfg, "master_ref", model.master_ref, name),
        w_bar=vector("w_bar", cfg.get("w_bar"), model.nw, nonneg=True),
        w_bound=None if w_bound is None else vector("w_bound", w_bound, model.nw, nonneg=True),
        Q=_model_vector(cfg, "Q", model.Q, name, positive=True),
        R=_model_vector(cfg, "R", model.R, name, positive=True),
        P=_model_vector(cfg, "P", model.P, name, positive=True),
    )


def _segments(cfg: dict, axes: dict):
    """``solver.segments``: an integer (checked by :class:`SolverOptions`) or ``auto``, resolved
    here for the longest ``Tp`` of the study (:func:`jaxugv.ocp.options.auto_segments`; the
    segments are static, one value for every point)."""
    value = lookup(cfg, "solver.segments", SolverOptions.segments)
    if isinstance(value, str) and value != "auto":
        fail("solver.segments", value, "expected auto or an integer >= 1 dividing horizon_steps")
    if value != "auto":
        return value
    key = SolverOptions.key("horizon_steps")
    steps = integer(key, lookup(cfg, key, SolverOptions.horizon_steps), minimum=1)
    return auto_segments(max(axes["Tp"]), steps)


def _options(cfg: dict, model: Model, axes: dict) -> dict:
    """The options objects, each read from its keys (:meth:`jaxugv.options.Options.
    from_config`), and what only a config can get wrong: an ``apf.placement`` of null (the APF
    of a point with an intensity must enter somewhere), a ``sequence`` disturbance (an array,
    given in Python), ``solver.lanes_last`` for a model that does not declare it."""
    apf = ApfOptions.from_config(cfg)
    choice("apf.placement", apf.placement, PLACEMENTS)
    disturbance = DisturbanceOptions.from_config(cfg)
    if disturbance.kind == "sequence":
        fail("disturbance.kind", "sequence", "a sequence is an array given in Python (see README)")
    solver = SolverOptions.from_config(cfg, segments=_segments(cfg, axes))
    solver.check_model(model)
    return dict(
        solver=solver,
        formation=FormationOptions.from_config(cfg),
        apf=apf,
        disturbance=disturbance,
        failure=FailureOptions.from_config(cfg),
        start=StartOptions.from_config(cfg),
    )


def validate(cfg: dict) -> Study:
    """Check a study config; return a :class:`Study` or raise :class:`ConfigError`."""
    model, name = _model(cfg), cfg.get("model", "thesis")
    axes, swept = ax.parse_axes(cfg)
    _apf_radius_given(cfg, axes)
    n_agents = integer("n_agents", cfg.get("n_agents"), minimum=1)
    settings = {**_timing(cfg), **_weights(cfg, model, name), **_options(cfg, model, axes)}
    study = Study(model=name, axes=axes, swept=swept, n_agents=n_agents, **settings)
    _check_solvable(study, model)
    return study


def _check_solvable(study: Study, model: Model) -> None:
    """Refuse what cannot give the model's answer, warn about what is known to fail (before
    anything compiles): a sample ``Ts`` longer than the horizon ``Tp`` (the plant would run past
    the prediction), a ``solver.tol`` below one rounding unit of the start's terminal costate
    (:func:`jaxugv.ocp.pmp.reachable_tolerance`; ``solver.rtol`` lifts the threshold with
    ``|lam|``), single shooting from ``Tp`` = :data:`SINGLE_SHOOTING_MAX_TP`."""
    for tp in study.axes["Tp"]:
        if study.Ts > tp * (1 + 1e-12):
            fail("Ts", study.Ts, f"must be <= the prediction horizon Tp = {tp}")
    error = np.asarray(study.master_ref) - np.asarray(model.initial_states(study.n_agents))[0]
    floor = reachable_tolerance(study.P, error)
    scale = floor / np.finfo(np.float64).eps
    if study.solver.tol + study.solver.rtol * scale < floor:
        fail(
            "solver.tol",
            study.solver.tol,
            f"float64 cannot meet it: the start's terminal costate (~{scale:.3g}) resolves to "
            f"{floor:.2g}; use solver.tol >= {floor:.2g} or solver.rtol",
        )
    long = [tp for tp in study.axes["Tp"] if tp >= SINGLE_SHOOTING_MAX_TP]
    if long and study.solver.segments == 1:
        segments = auto_segments(max(long), study.solver.horizon_steps)
        log.warning(
            "Tp = %s with single shooting (solver.segments=1): it diverges from Tp = %g s with "
            "the thesis weights (SPEC §11); use solver.segments=auto (here %d, segments of "
            "<= %g s)",
            ", ".join(map(str, long)), SINGLE_SHOOTING_MAX_TP, segments,
            SATURATED_SEGMENT_MAX,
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
    shard: int = 0  # this job's share of the distinct lanes (jaxugv.studies.build.shard_batch)
    num_shards: int = 1  # of this many (1: the whole study)
    parquet: bool = False  # also metrics.parquet (jaxugv.results.store.write_metrics_parquet)


def validate_options(cfg: dict) -> RunOptions:
    """The run options of ``cfg`` (``progress``, ``resume``, ``chunk_size``, ``plots``, ...)."""
    chunk = cfg.get("chunk_size")
    devices = cfg.get("devices")
    cache = cfg.get("compilation_cache")
    if cache is not None and (not isinstance(cache, str) or not cache.strip()):
        fail("compilation_cache", cache, "must be a directory path or null")
    return RunOptions(
        chunk_size=None if chunk is None else integer("chunk_size", chunk, minimum=1),
        plots=flag(cfg, "plots", True),
        max_plots=integer("max_plots", cfg.get("max_plots", 12), minimum=0),
        progress=flag(cfg, "progress", True),
        resume=flag(cfg, "resume", True),
        record_every=integer("record_every", cfg.get("record_every", 1), minimum=1),
        devices=None if devices is None else integer("devices", devices, minimum=1),
        compilation_cache=cache,
        animate=flag(cfg, "animate", False),
        max_animations=integer("max_animations", cfg.get("max_animations", 4), minimum=1),
        parquet=_parquet(cfg),
        **_shard(cfg),
    )


def _parquet(cfg: dict) -> bool:
    """``parquet`` (false by default); true needs pyarrow, checked here (before compiling)."""
    wanted = flag(cfg, "parquet", False)
    if wanted and importlib.util.find_spec("pyarrow") is None:
        fail(
            "parquet",
            wanted,
            'needs pyarrow, which is not installed: pip install "jaxugv[analysis]"',
        )
    return wanted


def _shard(cfg: dict) -> dict:
    """``shard`` (0 by default) of ``num_shards`` (1): job k of K, ``0 <= k < K``."""
    num_shards = integer("num_shards", cfg.get("num_shards", 1), minimum=1)
    shard = integer("shard", cfg.get("shard", 0), minimum=0)
    if shard >= num_shards:
        fail("shard", shard, f"must be < num_shards = {num_shards} (jobs 0..{num_shards - 1})")
    return {"shard": shard, "num_shards": num_shards}


@dataclass(frozen=True)
class MonteCarloOptions:
    """Seeds and statistics of ``experiments/montecarlo.py``."""

    seeds: tuple[int, ...]
    n_boot: int
    boot_seed: int
    confidence: float
    mc_plots: bool


def validate_montecarlo(cfg: dict) -> MonteCarloOptions:
    """``seed_list`` (explicit seeds) or ``seeds`` (a count: seeds ``seed_start`` ..
    ``seed_start + seeds - 1``), bootstrap keys."""
    seed_list = cfg.get("seed_list")
    if seed_list is not None:
        if not isinstance(seed_list, list | tuple) or not seed_list:
            fail("seed_list", seed_list, "must be a non-empty list of seeds (or null)")
        seeds = tuple(integer("seed_list", s, minimum=0) for s in seed_list)
        if len(set(seeds)) != len(seeds):
            fail("seed_list", seed_list, "must not repeat a seed")
    else:
        start = integer("seed_start", cfg.get("seed_start", 0), minimum=0)
        seeds = tuple(range(start, start + integer("seeds", cfg.get("seeds"), minimum=1)))
    for s in seeds:
        if s > MAX_SEED:
            fail("seed_list" if seed_list is not None else "seeds", s, f"must be <= {MAX_SEED}")
    confidence = number("confidence", cfg.get("confidence", 0.95), positive=True)
    if confidence >= 1:
        fail("confidence", confidence, "must be in (0, 1)")
    return MonteCarloOptions(
        seeds=seeds,
        n_boot=integer("n_boot", cfg.get("n_boot", 2000), minimum=1),
        boot_seed=integer("boot_seed", cfg.get("boot_seed", 0), minimum=0),
        confidence=confidence,
        mc_plots=flag(cfg, "mc_plots", True),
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


#: The keys of the ``worstcase`` mapping: the attack's fields, then the study's.
WORSTCASE_KEYS = (
    *Attack._fields,
    *(f.name for f in dataclasses.fields(WorstCaseOptions) if f.name != "attack"),
)


def _worstcase_mapping(cfg: dict) -> dict:
    """``cfg["worstcase"]``: a mapping of known keys only."""
    return section(cfg, "worstcase", WORSTCASE_KEYS, "worstcase.yaml")


def _damage(wc: dict, study: Study) -> str:
    """``worstcase.damage``, for a study it can score: ``min_distance`` needs two agents, and
    every study needs a constant seed draw to compare with."""
    damage = choice("worstcase.damage", wc.get("damage", Attack().damage), DAMAGES)
    if damage == "min_distance" and study.n_agents < 2:
        fail("worstcase.damage", damage, f"needs n_agents >= 2 (n_agents = {study.n_agents})")
    if study.disturbance.kind not in ("constant", "per_agent"):
        fail(
            "disturbance.kind",
            study.disturbance.kind,
            "the worst-case study scores the seed's constant draw: expected constant or per_agent",
        )
    return damage


def _attack(wc: dict, study: Study) -> Attack:
    """The static ascent options: intervals (at most one per sample of the run), per-agent or
    shared profiles, iterations, learning rate, damage and its state weight."""
    default = Attack()
    damage = _damage(wc, study)
    shared = flag(wc, "shared", default.shared, "worstcase.shared")
    weight = wc.get("state_weight")
    intervals = integer("worstcase.intervals", wc.get("intervals", default.intervals), minimum=1)
    attack = Attack(
        intervals=intervals,
        shared=shared,
        iterations=integer(
            "worstcase.iterations", wc.get("iterations", default.iterations), minimum=1
        ),
        learning_rate=number(
            "worstcase.learning_rate", wc.get("learning_rate", default.learning_rate), positive=True
        ),
        damage=damage,
        state_weight=None
        if weight is None
        else vector("worstcase.state_weight", weight, len(study.Q), positive=True),
    )
    if attack.intervals > study.n_steps + 1:
        fail(
            "worstcase.intervals",
            attack.intervals,
            f"must be <= the run's {study.n_steps + 1} samples",
        )
    return attack


def validate_worstcase(cfg: dict, study: Study) -> WorstCaseOptions:
    """Check the ``worstcase`` mapping of ``cfg`` against the validated ``study``."""
    wc = _worstcase_mapping(cfg)
    count = lambda key, minimum=1: integer(
        f"worstcase.{key}", wc.get(key, getattr(WorstCaseOptions, key)), minimum=minimum
    )
    return WorstCaseOptions(
        attack=_attack(wc, study),
        restarts=count("restarts"),
        mc_samples=count("mc_samples"),
        seed=count("seed", minimum=0),
        init_from_mc=flag(
            wc, "init_from_mc", WorstCaseOptions.init_from_mc, name="worstcase.init_from_mc"
        ),
        eval_batch=count("eval_batch"),
    )
