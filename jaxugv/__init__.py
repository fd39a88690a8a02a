"""jaxugv: robust Pontryagin NMPC of UGV formations in JAX.

Importing jaxugv enables float64 (``jax_enable_x64``): the shooting Newton needs residuals far
below float32's resolution of costates of order 1e3 (see :mod:`jaxugv.pmp`).
"""

import jax

jax.config.update("jax_enable_x64", True)

from jaxugv._types import CONVERGED as CONVERGED  # noqa: E402
from jaxugv._types import DIVERGED as DIVERGED  # noqa: E402
from jaxugv._types import FAILURE_NAMES as FAILURE_NAMES  # noqa: E402
from jaxugv._types import NOT_CONVERGED as NOT_CONVERGED  # noqa: E402
from jaxugv._types import STATUS_NAMES as STATUS_NAMES  # noqa: E402
from jaxugv.disturbance import thesis_disturbance as thesis_disturbance  # noqa: E402
from jaxugv.dynamics import THESIS as THESIS  # noqa: E402
from jaxugv.dynamics import rk4_step as rk4_step  # noqa: E402
from jaxugv.dynamics import ugv as ugv  # noqa: E402
from jaxugv.metrics import MetricOptions as MetricOptions  # noqa: E402
from jaxugv.metrics import summarise as summarise  # noqa: E402
from jaxugv.model import Model as Model  # noqa: E402
from jaxugv.model import get_model as get_model  # noqa: E402
from jaxugv.model import register as register  # noqa: E402
from jaxugv.online import simulate_metrics as simulate_metrics  # noqa: E402
from jaxugv.pmp import ControllerParams as ControllerParams  # noqa: E402
from jaxugv.pmp import ShootingSolution as ShootingSolution  # noqa: E402
from jaxugv.pmp import solve_shooting as solve_shooting  # noqa: E402
from jaxugv.rollout import Problem as Problem  # noqa: E402
from jaxugv.rollout import ScenarioParams as ScenarioParams  # noqa: E402
from jaxugv.rollout import Trajectory as Trajectory  # noqa: E402
from jaxugv.rollout import simulate as simulate  # noqa: E402
from jaxugv.rollout import simulate_batch as simulate_batch  # noqa: E402
from jaxugv.store import load as load  # noqa: E402
from jaxugv.study import run_chunked as run_chunked  # noqa: E402
from jaxugv.unicycle import UNICYCLE as UNICYCLE  # noqa: E402

__version__ = "0.1.0"
