"""The options of the plant's disturbance (config group ``disturbance``; SPEC §4, §12) and of
the failure detection (``failure``; SPEC §3)."""

from __future__ import annotations

from dataclasses import dataclass

from jaxugv.options import Options
from jaxugv.sim.disturbance import KINDS


@dataclass(frozen=True)
class DisturbanceOptions(Options):
    """Which disturbance process drives the plant (:mod:`jaxugv.sim.disturbance`); its bound,
    period and time constant are values of :class:`jaxugv.ScenarioParams`."""

    GROUP = "disturbance"
    kind: str = "constant"  # jaxugv.sim.disturbance.KINDS
    shared: bool = True  # piecewise / gauss_markov: one draw for every agent

    def __post_init__(self):
        self._choice("kind", KINDS)
        self._boolean("shared")


@dataclass(frozen=True)
class FailureOptions(Options):
    """When a scenario is declared diverged and frozen (:func:`jaxugv.sim.stages.
    detect_failure`): a costate beyond ``lam_max`` (also where a solve stops), ``patience``
    consecutive unconverged samples, a plant state beyond ``state_max``."""

    GROUP = "failure"
    lam_max: float = 1e8  # costate magnitude flagged as divergence
    state_max: float = 1e6  # plant state magnitude flagged as divergence
    patience: int = 10  # consecutive non-converged samples flagged as divergence

    def __post_init__(self):
        self._number("lam_max", positive=True)
        self._number("state_max", positive=True)
        self._integer("patience", minimum=1)
