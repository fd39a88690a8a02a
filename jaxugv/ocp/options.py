"""The options of the per-sample TPBVP solve (config group ``solver``; SPEC §2, §11)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from jaxugv.options import Options, fail, integer, option

METHODS = ("broyden", "newton")  # the root finder (SolverOptions.method)
WARM_STARTS = ("previous", "linear", "quadratic")  # the costate guess, by extrapolation order


#: Single shooting diverges from this horizon on (s) with the thesis weights (SPEC §11).
SINGLE_SHOOTING_MAX_TP = 0.5
#: The longest multiple-shooting segment that converges from the thesis' starts (s, issue 10),
#: and the one for long horizons, whose starts saturate ``u1`` (theta a stiff mode, up to
#: ~250/s): measured from the single UGV's start (5, 0, 0) to (20, 0, pi/6), nominal seed 42,
#: 4 s, 5 ms RK4 steps, 0.05 s segments leave unconverged samples at Tp = 1 and diverge at
#: Tp = 2, 0.025 s segments converge at every sample of both.
SEGMENT_MAX = 0.1
SATURATED_SEGMENT_MAX = 0.025


def fewest_segments(tp: float, horizon_steps: int, segment_max: float) -> int:
    """The fewest segments of at most ``segment_max`` seconds that divide ``horizon_steps``
    (every segment the same number of RK4 steps of ``tp / horizon_steps``); a segment per step
    where even that is longer."""
    fewest = max(1, math.ceil(tp / segment_max - 1e-9))
    divisors = (m for m in range(fewest, horizon_steps + 1) if horizon_steps % m == 0)
    return next(divisors, horizon_steps)


def auto_segments(tp: float, horizon_steps: int) -> int:
    """``solver.segments: auto``: single shooting up to ``Tp`` = :data:`SEGMENT_MAX` (the
    thesis), then :func:`fewest_segments` of :data:`SEGMENT_MAX` below
    :data:`SINGLE_SHOOTING_MAX_TP` and of :data:`SATURATED_SEGMENT_MAX` from there on (the
    rule issue 10 measured, about 0.1 s a segment, tightened where ``u1`` saturates)."""
    long = tp >= SINGLE_SHOOTING_MAX_TP * (1 - 1e-12)
    return fewest_segments(tp, horizon_steps, SATURATED_SEGMENT_MAX if long else SEGMENT_MAX)


def segments_of(horizon_steps: int, value, key: str = "solver.segments") -> int:
    """The multiple-shooting segments ``value`` of a horizon of ``horizon_steps`` RK4 steps: an
    integer >= 1 that divides them (every segment the same number of steps); the one check."""
    segments = integer(key, value, minimum=1)
    if horizon_steps % segments:
        fail(key, segments, f"must divide horizon_steps = {horizon_steps}")
    return segments


@dataclass(frozen=True)
class SolverOptions(Options):
    """How each sample's two-point boundary value problem is discretised and solved.

    Single shooting (``segments = 1``, the thesis) by :func:`jaxugv.ocp.pmp.solve_shooting`,
    multiple shooting over ``segments`` equal pieces by
    :func:`jaxugv.ocp.multishoot.solve_multiple_shooting`. A solve stops when
    ``max |F| <= tol + rtol max |lam|`` (:func:`jaxugv.ocp.pmp.tolerance`).

    Accuracy of the default ``tol = 1e-10, rtol = 1e-12``: the terminal residual is within
    ``1e-10 + 1e-12 max |lam|`` (about 4e-10 at the thesis' first sample, where ``|lam| ~ 300``;
    ``1e-10`` once the costate is small), so the costate is within ``|J^-1|`` times that and
    the applied control within ``|B| / (2 R)`` times the costate's error: about 1e-12 N and
    rad/s on the thesis problem, five orders below the contract's 1e-7 relative. It saves the
    Broyden steps that chase the rounding floor of a large costate (2.45 against 3.5 steps per
    sample on the thesis transient; benchmarks/bench_closed_loop.py). ``rtol = 0`` is the
    absolute rule of SPEC §2's reference."""

    GROUP = "solver"
    horizon_steps: int = option(20, key="horizon_steps")  # RK4 steps over Tp in the prediction
    # "newton" (exact Jacobian each step) | "broyden" (carried from the last sample: single
    # shooting's inverse Jacobian by Broyden updates; multiple shooting's segment Jacobians
    # reused, refreshed where a step stops contracting: jaxugv.ocp.multishoot)
    method: str = "broyden"
    max_iter: int = 20  # Newton iteration cap per sample
    tol: float = 1e-10  # absolute tolerance on max |F|
    rtol: float = 1e-12  # plus rtol max |lam| (0: absolute, SPEC §2's reference rule)
    warm_start: str = "quadratic"  # costate guess: "previous" | "linear" | "quadratic"
    line_search: int = 0  # safeguarded Broyden + damped Newton (halvings; 0 = plain, SPEC)
    segments: int = 1  # multiple shooting: M segments dividing horizon_steps; 1 = single
    continuation: int | None = None  # Tp-continuation stages of the first solve; None: auto
    # single shooting: residual batches on [nx, B] arrays (jaxugv.ocp.lanes), 1.3-1.7x faster
    # on the CPU and bit for bit vmap's values; multiple shooting: its segment flows and sweep
    # (1.4x at Tp = 1), to rounding. None (auto): wherever the model declares
    # lanes_last; True: required (refused for a model that does not); False: vmap's layout
    lanes_last: bool | None = None

    def __post_init__(self):
        self._integer("horizon_steps", minimum=1)
        self._choice("method", METHODS)
        self._integer("max_iter", minimum=1)
        self._number("tol", positive=True)
        self._number("rtol", nonneg=True)
        if self.rtol >= 1:
            fail(self.key("rtol"), self.rtol, "must be < 1 (a relative tolerance, e.g. 1e-12)")
        self._choice("warm_start", WARM_STARTS)
        self._integer("line_search", minimum=0)
        self._set("segments", segments_of(self.horizon_steps, self.segments, self.key("segments")))
        self._integer("continuation", minimum=1, optional=True)
        self._boolean("lanes_last", optional=True)

    def check_model(self, model) -> None:
        """``lanes_last = True`` requires a model that declares ``lanes_last``
        (:class:`jaxugv.models.model.Model`); a ``ConfigError`` naming the model."""
        if self.lanes_last and not model.lanes_last:
            fail(
                self.key("lanes_last"), True,
                f"model {model.name!r} does not declare lanes_last (a vector field that "
                "broadcasts over trailing lanes, jaxugv.models.model.Model)",
            )  # fmt: skip

    @property
    def continuation_stages(self) -> int:
        """Stages of the cold start's continuation in ``Tp`` (:func:`jaxugv.ocp.multishoot.
        staged_solve`): ``continuation``, or by default 1 (none: the thesis' cold start)
        for single shooting and 10 for multiple shooting (SPEC §11: from zero costates Newton
        stalls at Tp = 1; 10 stages solve Tp/10, 2Tp/10, ... each from the last)."""
        if self.continuation is not None:
            return self.continuation
        return 1 if self.segments == 1 else 10

    @property
    def shooting_kwargs(self) -> dict:
        """The keyword arguments :func:`jaxugv.ocp.pmp.solve_shooting` and
        :func:`jaxugv.ocp.multishoot.solve_multiple_shooting` share."""
        return dict(
            horizon_steps=self.horizon_steps, max_iter=self.max_iter, tol=self.tol, rtol=self.rtol
        )
