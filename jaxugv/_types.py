"""Shape letters, aliases and solver status codes used across jaxugv.

Shape letters (in docstrings): ``B`` study points (batch), ``N`` agents, ``T`` logged samples
(``n_steps + 1``), ``H`` horizon steps; ``nx``, ``nu``, ``nw`` the state, control and
disturbance dimensions of the model (:class:`jaxugv.models.model.Model`; the thesis UGV: ``nx = 3``
``(x, v, theta)``, ``nu = 2`` ``(F, omega)``, ``nw = 2``). Symbols: ``s`` state, ``u``
control, ``w`` disturbance, ``lam`` costate, ``r`` reference, ``d`` exogenous additive model
term (e.g. the APF push).
"""

from __future__ import annotations

import jax

Array = jax.Array
#: A vector as its component rows ``(x[0], ..., x[k-1])`` (see :func:`jaxugv.ocp.pmp.components`)
Rows = tuple[Array, ...]
#: A vector: an array, or its rows
Vector = Array | Rows

#: Status codes, ordered by severity so that ``max`` aggregates them.
CONVERGED = 0
NOT_CONVERGED = 1
DIVERGED = 2
STATUS_NAMES = ("converged", "not_converged", "diverged")


def status_name(code: int) -> str:
    """Name of a status code (``0 -> 'converged'``, ...)."""
    return STATUS_NAMES[int(code)]


#: Why an agent made its scenario diverge (``Trajectory.failed``, the ``failure`` metric); 0: it
#: did not. ``saturated_game``: the solve failed (``DIVERGED`` or ``patience`` unconverged
#: samples) in an unbounded min-max game while the agent's control sat at its bound: the
#: disturbance player's Riccati equation escapes when the control cannot answer (SPEC §11),
#: so the robust TPBVP has no proper solution; the remedy is a bounded player (``w_bound``).
#: ``saturation``: pinned at a control bound with a stuck error (SPEC §3, from the metrics).
FAILURE_NAMES = (
    "none",
    "costate_escape",
    "not_converged",
    "plant",
    "saturated_game",
    "saturation",
)
FAILURE_CODES = {name: code for code, name in enumerate(FAILURE_NAMES)}
