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
    fail,
    flag,
    integer,
    multiple_of,
    number,
    one_value,
    validate,
    validate_worstcase,
    vector,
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
    """``cfg[key]`` (``cfg[key][sub]``), refused if it is a list."""
    name = key if sub is None else f"{key}.{sub}"
    one_value(cfg, (name,), "must be a single value for tuning (not a list axis)")
    return cfg.get(key) if sub is None else (cfg.get(key) or {}).get(sub)


def validate_tune(cfg: dict) -> tuple[Study, TuneOptions]:
    """Check a tuning config; return the base :class:`Study` (its seed axis: the training seeds
    then the held-out seeds) and the :class:`TuneOptions`, or raise :class:`ConfigError`."""
    iterations = integer("iterations", cfg.get("iterations"), minimum=1)
    train, heldout = _seeds(cfg)
    learning_rate = number("learning_rate", cfg.get("learning_rate"), positive=True)
    tune = _tuned(cfg)
    study = validate(dict(cfg, seed=list(train + heldout)))  # the base keys
    for key in study.swept:  # the lanes are the seeds, in order: no other axis may vary
        if key != "seed":
            fail(key, list(study.values(key)), "tuning takes one value (the seeds are its batch)")
    objective = _objective(cfg, study)
    grad_check = flag(cfg, "grad_check", True)
    gc_seeds = integer("grad_check_seeds", cfg.get("grad_check_seeds", 2), minimum=1)
    gc_t_stop = number("grad_check_t_stop", cfg.get("grad_check_t_stop", 0.5), positive=True)
    multiple_of("grad_check_t_stop", gc_t_stop, study.Ts, "Ts")
    return study, TuneOptions(
        iterations=iterations,
        train_seeds=train,
        heldout_seeds=heldout,
        learning_rate=learning_rate,
        tune=tune,
        objective=objective,
        heldout_every=integer("heldout_every", cfg.get("heldout_every", 5), minimum=1),
        grad_check=grad_check,
        backtrack=flag(cfg, "backtrack", True),
        grad_check_seeds=gc_seeds,
        grad_check_t_stop=gc_t_stop,
        plots=flag(cfg, "plots", True),
        worst_case=validate_worstcase(cfg, study) if flag(cfg, "worst_case", False) else None,
    )


def _seeds(cfg: dict) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """``(training seeds, held-out seeds)``: ``0..train_seeds-1`` and ``HELDOUT_START..``."""
    n_train = integer("train_seeds", cfg.get("train_seeds"), minimum=1)
    if n_train > HELDOUT_START:
        fail("train_seeds", n_train, f"must be <= {HELDOUT_START} (held-out seeds start there)")
    n_heldout = integer("heldout_seeds", cfg.get("heldout_seeds"), minimum=1)
    if HELDOUT_START + n_heldout - 1 > MAX_SEED:
        fail("heldout_seeds", n_heldout, f"seeds must stay <= {MAX_SEED}")
    return tuple(range(n_train)), tuple(range(HELDOUT_START, HELDOUT_START + n_heldout))


def _tuned(cfg: dict) -> tuple[str, ...]:
    """The ``tune`` list, checked against :data:`TUNABLE` and against the single scenario (and
    APF) it tunes for."""
    tune = cfg.get("tune")
    if not isinstance(tune, list | tuple) or not tune:
        fail("tune", tune, f"must be a non-empty list among {', '.join(TUNABLE)}")
    for name in tune:
        if name not in TUNABLE:
            fail("tune", name, f"unknown weight; expected some of {', '.join(TUNABLE)}")
    if len(set(tune)) != len(tune):
        fail("tune", list(tune), "must not repeat a weight")
    scenario = _single(cfg, "scenario")
    if scenario not in TUNE_SCENARIOS:
        fail(
            "scenario",
            scenario,
            f"expected one of {', '.join(TUNE_SCENARIOS)} (ideal has no disturbance to tune for)",
        )
    _single(cfg, "gamma")
    _single(cfg, "apf", "radius")
    intensity = _single(cfg, "apf", "intensity")
    if "gamma" in tune and scenario != "robust":
        fail("tune", list(tune), "tuning gamma needs scenario=robust (nominal has no game)")
    if "apf_intensity" in tune and intensity is None:
        fail("tune", list(tune), "tuning apf_intensity needs apf.intensity (the APF is off)")
    return tuple(tune)


def _objective(cfg: dict, study: Study) -> Objective:
    """The ``objective`` keys; ``state_weight: null`` is the study's (the model's default) Q."""
    obj = cfg.get("objective") or {}
    if not isinstance(obj, dict):
        fail("objective", obj, "must be a mapping")
    weight = obj.get("state_weight")
    n_states = len(study.Q)
    state_weight = (
        study.Q
        if weight is None
        else vector("objective.state_weight", weight, n_states, positive=True)
    )
    return Objective(
        state_weight=state_weight,
        consumption_weight=number(
            "objective.consumption_weight", obj.get("consumption_weight"), nonneg=True
        ),
        safety_weight=number("objective.safety_weight", obj.get("safety_weight"), nonneg=True),
        safety_radius=number("objective.safety_radius", obj.get("safety_radius"), positive=True),
    )
