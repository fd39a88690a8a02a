"""Validation of the tuning config (``conf/tune.yaml``) before anything is compiled.

:func:`validate_tune` checks the tuning keys, then the base study keys through
:func:`jaxugv.studies.config.validate` (the study's ``seed`` axis is replaced by the training and
held-out seeds), and returns ``(Study, TuneOptions)`` or raises :class:`ConfigError` naming the
key and the value.
"""

from __future__ import annotations

from dataclasses import dataclass

from jaxugv.analysis.gradients import Objective
from jaxugv.studies.config import (
    MAX_SEED,
    ConfigError,
    Study,
    WorstCaseOptions,
    _fail,
    _flag,
    _integer,
    _number,
    _vector,
    validate,
    validate_worstcase,
)

TUNABLE = ("Q", "R", "P", "gamma", "apf_intensity")  # names of the Weights fields, in order
HELDOUT_START = 1000  # held-out seeds are HELDOUT_START, HELDOUT_START + 1, ...
TUNE_SCENARIOS = ("nominal", "robust")  # ideal has no disturbance: every seed is the same run

assert ConfigError  # re-exported for the callers of validate_tune


@dataclass(frozen=True)
class TuneOptions:
    iterations: int
    train_seeds: tuple[int, ...]
    heldout_seeds: tuple[int, ...]
    learning_rate: float
    tune: tuple[str, ...]
    objective: Objective
    heldout_every: int
    grad_check: bool
    backtrack: bool
    grad_check_seeds: int
    grad_check_t_stop: float
    plots: bool
    worst_case: WorstCaseOptions | None = None  # worst_case=true: tune against the attack

    @property
    def mask(self) -> tuple[bool, ...]:
        """Which :class:`jaxugv.analysis.gradients.Weights` fields are tuned (in field order)."""
        return tuple(name in self.tune for name in TUNABLE)


def _single(cfg: dict, key: str, sub: str | None = None):
    value = cfg.get(key) if sub is None else (cfg.get(key) or {}).get(sub)
    name = key if sub is None else f"{key}.{sub}"
    if isinstance(value, list | tuple):
        _fail(name, value, "must be a single value for tuning (not a list axis)")
    return value


def validate_tune(cfg: dict) -> tuple[Study, TuneOptions]:
    """Check a tuning config; return the base :class:`Study` (its seed axis: the training seeds
    then the held-out seeds) and the :class:`TuneOptions`, or raise :class:`ConfigError`."""
    iterations = _integer("iterations", cfg.get("iterations"), minimum=1)
    n_train = _integer("train_seeds", cfg.get("train_seeds"), minimum=1)
    if n_train > HELDOUT_START:
        _fail("train_seeds", n_train, f"must be <= {HELDOUT_START} (held-out seeds start there)")
    n_heldout = _integer("heldout_seeds", cfg.get("heldout_seeds"), minimum=1)
    if HELDOUT_START + n_heldout - 1 > MAX_SEED:
        _fail("heldout_seeds", n_heldout, f"seeds must stay <= {MAX_SEED}")
    learning_rate = _number("learning_rate", cfg.get("learning_rate"), positive=True)
    tune = cfg.get("tune")
    if not isinstance(tune, list | tuple) or not tune:
        _fail("tune", tune, f"must be a non-empty list among {', '.join(TUNABLE)}")
    for name in tune:
        if name not in TUNABLE:
            _fail("tune", name, f"unknown weight; expected some of {', '.join(TUNABLE)}")
    if len(set(tune)) != len(tune):
        _fail("tune", list(tune), "must not repeat a weight")
    scenario = _single(cfg, "scenario")
    if scenario not in TUNE_SCENARIOS:
        _fail(
            "scenario",
            scenario,
            f"expected one of {', '.join(TUNE_SCENARIOS)} (ideal has no disturbance to tune for)",
        )
    _single(cfg, "gamma")
    _single(cfg, "apf", "radius")
    intensity = _single(cfg, "apf", "intensity")
    if "gamma" in tune and scenario != "robust":
        _fail("tune", list(tune), "tuning gamma needs scenario=robust (nominal has no game)")
    if "apf_intensity" in tune and intensity is None:
        _fail("tune", list(tune), "tuning apf_intensity needs apf.intensity (the APF is off)")
    train = tuple(range(n_train))
    heldout = tuple(range(HELDOUT_START, HELDOUT_START + n_heldout))
    study = validate(dict(cfg, seed=list(train + heldout)))  # the base keys
    for key in study.swept:  # the lanes are the seeds, in order: no other axis may vary
        if key != "seed":
            _fail(key, list(study.values(key)), "tuning takes one value (the seeds are its batch)")
    obj = cfg.get("objective") or {}
    if not isinstance(obj, dict):
        _fail("objective", obj, "must be a mapping")
    weight = obj.get("state_weight")  # null: the study's (the model's default) Q
    n_states = len(study.Q)
    state_weight = (
        study.Q
        if weight is None
        else _vector("objective.state_weight", weight, n_states, positive=True)
    )
    objective = Objective(
        state_weight=state_weight,
        consumption_weight=_number(
            "objective.consumption_weight", obj.get("consumption_weight"), nonneg=True
        ),
        safety_weight=_number("objective.safety_weight", obj.get("safety_weight"), nonneg=True),
        safety_radius=_number("objective.safety_radius", obj.get("safety_radius"), positive=True),
    )
    grad_check = _flag(cfg, "grad_check", True)
    gc_seeds = _integer("grad_check_seeds", cfg.get("grad_check_seeds", 2), minimum=1)
    gc_t_stop = _number("grad_check_t_stop", cfg.get("grad_check_t_stop", 0.5), positive=True)
    steps = gc_t_stop / study.Ts
    if abs(steps - round(steps)) > 1e-9 * max(1.0, steps):
        _fail("grad_check_t_stop", gc_t_stop, f"must be a multiple of Ts = {study.Ts}")
    return study, TuneOptions(
        iterations=iterations,
        train_seeds=train,
        heldout_seeds=heldout,
        learning_rate=learning_rate,
        tune=tuple(tune),
        objective=objective,
        heldout_every=_integer("heldout_every", cfg.get("heldout_every", 5), minimum=1),
        grad_check=grad_check,
        backtrack=_flag(cfg, "backtrack", True),
        grad_check_seeds=gc_seeds,
        grad_check_t_stop=gc_t_stop,
        plots=_flag(cfg, "plots", True),
        worst_case=validate_worstcase(cfg, study) if _flag(cfg, "worst_case", False) else None,
    )
