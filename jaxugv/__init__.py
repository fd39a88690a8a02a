"""jaxugv: robust Pontryagin NMPC of UGV formations in JAX.

Importing jaxugv enables float64 (``jax_enable_x64``): the shooting Newton needs residuals far
below float32's resolution of costates of order 1e3 (see :mod:`jaxugv.ocp.pmp`).

``JAXUGV_X64=0`` in the environment (read once, at import; anything but 0 or 1 is refused) turns
x64 off instead, for float32 experiments such as ``benchmarks/bench_gpu.py``: the library then
runs in float32. The default ``solver.tol`` of 1e-10 lies below float32's residual floor (about
5e-4 on the thesis problem): the first solve iterates on rounding noise until its costate escapes,
and every lane diverges at t = 0. Use ``solver.tol`` of 1e-3 or more in float32.
"""

import os

import jax

_X64 = os.environ.get("JAXUGV_X64", "1")
if _X64 not in ("0", "1"):
    raise ValueError(f"JAXUGV_X64 = {_X64!r}: expected 0 (float32) or 1 (float64, the default)")
jax.config.update("jax_enable_x64", _X64 == "1")

from jaxugv._types import CONVERGED as CONVERGED  # noqa: E402
from jaxugv._types import DIVERGED as DIVERGED  # noqa: E402
from jaxugv._types import FAILURE_NAMES as FAILURE_NAMES  # noqa: E402
from jaxugv._types import NOT_CONVERGED as NOT_CONVERGED  # noqa: E402
from jaxugv._types import STATUS_NAMES as STATUS_NAMES  # noqa: E402
from jaxugv.models.dynamics import THESIS as THESIS  # noqa: E402
from jaxugv.models.dynamics import rk4_step as rk4_step  # noqa: E402
from jaxugv.models.dynamics import ugv as ugv  # noqa: E402
from jaxugv.models.model import Model as Model  # noqa: E402
from jaxugv.models.model import get_model as get_model  # noqa: E402
from jaxugv.models.model import register as register  # noqa: E402
from jaxugv.models.unicycle import UNICYCLE as UNICYCLE  # noqa: E402
from jaxugv.ocp.pmp import ControllerParams as ControllerParams  # noqa: E402
from jaxugv.ocp.pmp import ShootingSolution as ShootingSolution  # noqa: E402
from jaxugv.ocp.pmp import solve_shooting as solve_shooting  # noqa: E402
from jaxugv.results.store import load as load  # noqa: E402
from jaxugv.runtime.chunks import run_chunked as run_chunked  # noqa: E402
from jaxugv.sim.disturbance import thesis_disturbance as thesis_disturbance  # noqa: E402
from jaxugv.sim.metrics import MetricOptions as MetricOptions  # noqa: E402
from jaxugv.sim.metrics import summarise as summarise  # noqa: E402
from jaxugv.sim.online import simulate_metrics as simulate_metrics  # noqa: E402
from jaxugv.sim.rollout import Problem as Problem  # noqa: E402
from jaxugv.sim.rollout import ScenarioParams as ScenarioParams  # noqa: E402
from jaxugv.sim.rollout import Trajectory as Trajectory  # noqa: E402
from jaxugv.sim.rollout import simulate as simulate  # noqa: E402
from jaxugv.sim.rollout import simulate_batch as simulate_batch  # noqa: E402

__version__ = "0.1.0"
