"""Validation of a study config (SPEC §9) before anything is compiled.

:func:`validate` takes the plain dict of a composed hydra config and returns a :class:`Study`, or
raises :class:`ConfigError` whose message names the offending key and value. ``scenario``,
``gamma``, ``seed``, ``apf.radius`` and ``apf.intensity`` may be lists: they are the vectorised
axes of the study.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from jaxugv.apf import PLACEMENTS
from jaxugv.topology import TOPOLOGIES

SCENARIOS = ("ideal", "nominal", "robust")
METHODS = ("broyden", "newton")
WARM_STARTS = ("quadratic", "linear", "previous")  # jaxugv.rollout.WARM_STARTS
MAX_SEED = 2**32 - 1  # numpy's RandomState (MATLAB-compatible draw) takes 32-bit seeds


class ConfigError(ValueError):
    """A config value is invalid; the message names the key and the value."""


@dataclass(frozen=True)
class Study:
    """A validated study: axes (tuples) plus the scalar settings shared by every point."""

    scenario: tuple[str, ...]
    gamma: tuple[float, ...]
    seed: tuple[int, ...]
    apf_radius: tuple[float | None, ...]  # None: APF off
    apf_intensity: tuple[float | None, ...]  # None: APF off
    n_agents: int
    master_ref: tuple[float, float, float]
    t_stop: float
    Ts: float
    Tp: float
    horizon_steps: int
    u_max: float
    w_bar: tuple[float, float]
    w_bound: tuple[float, float] | None
    Q: tuple[float, float, float]
    R: tuple[float, float]
    P: tuple[float, float, float]
    formation_radius: float
    apf_placement: str
    topology: str
    topology_radius: float
    safety_radius: float
    method: str
    max_iter: int
    tol: float
    warm_start: str = "quadratic"
    line_search: int = 0

    @property
    def n_steps(self) -> int:
        return round(self.t_stop / self.Ts)

    @property
    def apf_on(self) -> bool:
        return any(m is not None for m in self.apf_intensity)


def _fail(key: str, value: Any, why: str):
    raise ConfigError(f"config key '{key}' = {value!r}: {why}")


def _as_list(value) -> list:
    return list(value) if isinstance(value, list | tuple) else [value]


def _number(key: str, value, *, positive=False, nonneg=False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        _fail(key, value, "must be a number")
    value = float(value)
    if not math.isfinite(value):
        _fail(key, value, "must be finite")
    if positive and value <= 0:
        _fail(key, value, "must be > 0")
    if nonneg and value < 0:
        _fail(key, value, "must be >= 0")
    return value


def _integer(key: str, value, *, minimum: int) -> int:
    if isinstance(value, bool) or not (
        isinstance(value, int) or (isinstance(value, float) and value.is_integer())
    ):
        _fail(key, value, "must be an integer")
    if int(value) < minimum:
        _fail(key, value, f"must be >= {minimum}")
    return int(value)


def _vector(key: str, value, length: int, **checks) -> tuple[float, ...]:
    if not isinstance(value, list | tuple) or len(value) != length:
        _fail(key, value, f"must be a list of {length} numbers")
    return tuple(_number(f"{key}[{i}]", v, **checks) for i, v in enumerate(value))


def validate(cfg: dict) -> Study:
    """Check a study config; return a :class:`Study` or raise :class:`ConfigError`."""
    scenarios = tuple(_as_list(cfg.get("scenario")))
    for s in scenarios:
        if s not in SCENARIOS:
            _fail("scenario", s, f"unknown scenario; expected one of {', '.join(SCENARIOS)}")
    if not scenarios:
        _fail("scenario", cfg.get("scenario"), "must not be empty")
    gammas = tuple(_number("gamma", g, positive=True) for g in _as_list(cfg.get("gamma")))
    seeds = tuple(_integer("seed", s, minimum=0) for s in _as_list(cfg.get("seed")))
    for s in seeds:
        if s > MAX_SEED:
            _fail("seed", s, f"must be <= {MAX_SEED}")
    if not gammas or not seeds:
        _fail("gamma" if not gammas else "seed", [], "a list axis must not be empty")
    Ts = _number("Ts", cfg.get("Ts"), positive=True)
    t_stop = _number("t_stop", cfg.get("t_stop"), positive=True)
    if abs(t_stop / Ts - round(t_stop / Ts)) > 1e-9 * max(1.0, t_stop / Ts):
        _fail("t_stop", t_stop, f"must be a multiple of Ts = {Ts}")
    solver = cfg.get("solver") or {}
    method = solver.get("method")
    if method not in METHODS:
        _fail("solver.method", method, f"expected one of {', '.join(METHODS)}")
    warm_start = solver.get("warm_start", "quadratic")
    if warm_start not in WARM_STARTS:
        _fail("solver.warm_start", warm_start, f"expected one of {', '.join(WARM_STARTS)}")
    w_bound = cfg.get("w_bound")
    apf = cfg.get("apf") or {}
    intensities = tuple(
        None if m is None else _number("apf.intensity", m, nonneg=True)
        for m in _as_list(apf.get("intensity"))
    )
    radii = tuple(
        None if r is None else _number("apf.radius", r, positive=True)
        for r in _as_list(apf.get("radius"))
    )
    for key, axis in (("apf.radius", radii), ("apf.intensity", intensities)):
        if not axis:
            _fail(key, apf.get(key.split(".")[1]), "a list axis must not be empty")
    if any(m is not None for m in intensities) and any(r is None for r in radii):
        _fail("apf.radius", apf.get("radius"), "must be > 0 when apf.intensity is set")
    placement = apf.get("placement")
    if placement not in PLACEMENTS:
        _fail("apf.placement", placement, f"expected one of {', '.join(PLACEMENTS)}")
    if not isinstance(cfg.get("plots", True), bool):
        _fail("plots", cfg.get("plots"), "must be true or false")
    _integer("max_plots", cfg.get("max_plots", 12), minimum=0)
    if cfg.get("chunk_size") is not None:
        _integer("chunk_size", cfg["chunk_size"], minimum=1)
    topology = cfg.get("topology")
    if topology not in TOPOLOGIES:
        _fail("topology", topology, f"expected one of {', '.join(TOPOLOGIES)}")
    return Study(
        scenario=scenarios,
        gamma=gammas,
        seed=seeds,
        apf_radius=radii,
        apf_intensity=intensities,
        n_agents=_integer("n_agents", cfg.get("n_agents"), minimum=1),
        master_ref=_vector("master_ref", cfg.get("master_ref"), 3),
        t_stop=t_stop,
        Ts=Ts,
        Tp=_number("Tp", cfg.get("Tp"), positive=True),
        horizon_steps=_integer("horizon_steps", cfg.get("horizon_steps"), minimum=1),
        u_max=_number("u_max", cfg.get("u_max"), positive=True),
        w_bar=_vector("w_bar", cfg.get("w_bar"), 2, nonneg=True),
        w_bound=None if w_bound is None else _vector("w_bound", w_bound, 2, nonneg=True),
        Q=_vector("Q", cfg.get("Q"), 3, positive=True),
        R=_vector("R", cfg.get("R"), 2, positive=True),
        P=_vector("P", cfg.get("P"), 3, positive=True),
        formation_radius=_number("formation_radius", cfg.get("formation_radius"), positive=True),
        apf_placement=placement,
        topology=topology,
        topology_radius=_number("topology_radius", cfg.get("topology_radius"), positive=True),
        safety_radius=_number("safety_radius", cfg.get("safety_radius"), positive=True),
        method=method,
        max_iter=_integer("solver.max_iter", solver.get("max_iter"), minimum=1),
        tol=_number("solver.tol", solver.get("tol"), positive=True),
        warm_start=warm_start,
        line_search=_integer("solver.line_search", solver.get("line_search", 0), minimum=0),
    )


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


def _flag(cfg: dict, key: str, default: bool) -> bool:
    value = cfg.get(key, default)
    if not isinstance(value, bool):
        _fail(key, value, "must be true or false")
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
