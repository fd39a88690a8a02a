"""jaxugv: robust Pontryagin NMPC of UGV formations in JAX.

Importing jaxugv enables float64 (``jax_enable_x64``): the shooting Newton needs residuals far
below float32's resolution of costates of order 1e3 (see :mod:`jaxugv.ocp.pmp`).

``JAXUGV_X64=0`` in the environment (read once, at import; anything but 0 or 1 is refused) turns
x64 off instead, for float32 experiments such as ``benchmarks/bench_gpu.py``: the library then
runs in float32. The default ``solver.tol`` of 1e-10 lies below float32's residual floor (about
5e-4 on the thesis problem): the first solve iterates on rounding noise until its costate escapes,
and every lane diverges at t = 0. Use ``solver.tol`` of 1e-3 or more in float32.

The curated API (everything else lives in the subpackages, one idea each: ``models``, ``ocp``,
``formation``, ``sim``, ``analysis``, ``runtime``, ``results``, ``viz``, ``studies``):

- a study from config keys: :func:`scenario`, :func:`simulate`, :func:`run_study`,
  :func:`config`, :func:`load` (:mod:`jaxugv.api`);
- the building blocks: :class:`Problem` and its options objects (:class:`SolverOptions`,
  :class:`FormationOptions`, :class:`ApfOptions`, :class:`DisturbanceOptions`,
  :class:`FailureOptions`; a bad value raises :class:`ConfigError`), :class:`ScenarioParams`,
  :class:`Trajectory`,
  :func:`simulate_batch`, :func:`simulate_metrics`, :func:`run_chunked`, :func:`solve_shooting`,
  :class:`ControllerParams`, :func:`summarise`, :class:`MetricOptions`;
- vehicles: :class:`Model`, :func:`register`, :func:`get_model`, ``THESIS``, ``UNICYCLE``,
  :func:`rk4_step`;
- status codes: ``CONVERGED``, ``NOT_CONVERGED``, ``DIVERGED``, ``STATUS_NAMES``,
  ``FAILURE_NAMES``.
"""

# first, before any other jaxugv module is read: the snapshot of the sources this process runs
from jaxugv.runtime import sources as _sources  # noqa: F401

# isort: split
import os

import jax

_X64 = os.environ.get("JAXUGV_X64", "1")
if _X64 not in ("0", "1"):
    raise ValueError(f"JAXUGV_X64 = {_X64!r}: expected 0 (float32) or 1 (float64, the default)")
jax.config.update("jax_enable_x64", _X64 == "1")

# ruff: noqa: E402  (x64 is set above, before any module creates an array)
from jaxugv._types import CONVERGED, DIVERGED, FAILURE_NAMES, NOT_CONVERGED, STATUS_NAMES
from jaxugv.api import config, run_study, scenario, simulate
from jaxugv.formation.options import ApfOptions, FormationOptions
from jaxugv.models.dynamics import THESIS, rk4_step, ugv
from jaxugv.models.model import Model, get_model, register
from jaxugv.models.unicycle import UNICYCLE
from jaxugv.ocp.options import SolverOptions
from jaxugv.ocp.pmp import ControllerParams, ShootingSolution, solve_shooting
from jaxugv.options import ConfigError
from jaxugv.results.store import StudyResults, load
from jaxugv.runtime.chunks import run_chunked
from jaxugv.sim.disturbance import thesis_disturbance
from jaxugv.sim.metrics import MetricOptions, summarise
from jaxugv.sim.online import simulate_metrics
from jaxugv.sim.options import DisturbanceOptions, FailureOptions
from jaxugv.sim.problem import Problem, ScenarioParams, Trajectory
from jaxugv.sim.rollout import simulate_batch

__all__ = [
    "CONVERGED", "DIVERGED", "FAILURE_NAMES", "NOT_CONVERGED", "STATUS_NAMES",
    "config", "run_study", "scenario", "simulate", "load", "StudyResults",
    "THESIS", "UNICYCLE", "Model", "get_model", "register", "rk4_step", "ugv",
    "ControllerParams", "ShootingSolution", "solve_shooting",
    "Problem", "ScenarioParams", "Trajectory", "simulate_batch", "simulate_metrics",
    "SolverOptions", "FormationOptions", "ApfOptions", "DisturbanceOptions", "FailureOptions",
    "ConfigError",
    "run_chunked", "MetricOptions", "summarise", "thesis_disturbance",
]  # fmt: skip

__version__ = "0.1.0"
