"""Why lanes of a study did not converge, and which config key would help: the log lines of
``run.py`` (and every study built on it) after the run (issue 21).

:func:`lane_diagnoses` reads the metrics of the distinct lanes (``status``, ``failure``,
``failed_at``, ``failed_agent``, ``neighbor_overflow``, ``newton_iters_max``, ``min_distance``)
and returns one line per cause, with counts: the failure labels of diverged lanes (costate
escape: ``solver.segments`` at long horizons or ``gamma`` below the linearised critical value;
``saturated_game``: ``w_bound``; ``saturation``: ``u_max``; ...), neighbour overflow
(``topology_cell_capacity``), the Newton cap (``solver.max_iter``) and near collisions
(``apf.intensity`` / ``apf.radius``), the last warned even on converged lanes.
"""

from __future__ import annotations

import logging

import numpy as np

import jaxugv
from jaxugv.ocp.options import SATURATED_SEGMENT_MAX, SINGLE_SHOOTING_MAX_TP
from jaxugv.results import store
from jaxugv.studies.build import StudyBatch


def lane_diagnoses(lanes: store.StudyResults, batch: StudyBatch) -> list[tuple[int, str]]:
    """``(logging level, line)`` per cause that kept lanes of ``batch`` from converging, with
    counts and the config key that would help; ``lanes``: the results of the distinct lanes
    (``results.take(batch.first)``, ``[L, N]``). A lane may have several causes; near
    collisions are warned even on converged lanes."""
    status = np.asarray(lanes.metrics["status"])
    diverged = np.any(status == jaxugv.DIVERGED, axis=1)
    bad = np.any(status != jaxugv.CONVERGED, axis=1)
    lines = []
    if bad.any():
        lines.append(
            f"{bad.sum()} of {len(status)} lanes not converged ({diverged.sum()} diverged, "
            f"{(bad & ~diverged).sum()} not_converged): flagged (status, failure, failed_agent, "
            "failed_at, neighbor_overflow) in metrics.csv; by cause:"
        )
    lines += _diverged_causes(lanes.metrics, diverged, batch)
    lines += _health_causes(lanes.metrics, diverged, batch)
    warnings = [(logging.WARNING, line) for line in lines]
    return warnings + _near_collisions(lanes.metrics, status, batch)


def _diverged_causes(m: dict, diverged: np.ndarray, batch: StudyBatch) -> list[str]:
    """One line per ``failure`` of the diverged lanes."""
    failure = np.asarray(m["failure"])[:, 0].astype(int)
    failed_at = np.asarray(m["failed_at"])[:, 0]
    problem, params = batch.problem, batch.params
    remedy = {
        "costate_escape": lambda lanes: _escape_remedy(lanes, m, batch),
        "not_converged": lambda lanes: (
            f"{problem.failure.patience} consecutive samples at the Newton cap: raise "
            f"solver.max_iter (now {problem.solver.max_iter}) or loosen solver.tol "
            f"(now {problem.solver.tol:g}) / solver.rtol"
        ),
        "plant": lambda lanes: (
            f"the plant state became non-finite or passed {problem.failure.state_max:g}"
        ),
        "saturated_game": lambda lanes: (
            "the min-max solve failed while the control sat at its bound: an unbounded "
            "disturbance player has no saddle point there (SPEC §11): bound it with "
            "w_bound=[...] (or shorten Tp)" + _gamma_remedy(lanes, m, batch)
        ),
        "saturation": lambda lanes: (
            "a control pinned at its bound while the error no longer shrank: raise u_max "
            f"(now {_values(params.u_max, lanes)})"
        ),
    }
    lines = []
    for code, name in enumerate(jaxugv.FAILURE_NAMES):
        lanes = diverged & (failure == code)
        if lanes.any():
            when = np.unique(failed_at[lanes])
            span = f"{when[0]:g} s" if len(when) == 1 else f"{when[0]:g}-{when[-1]:g} s"
            hint = remedy.get(name, lambda _: "no cause recorded")(lanes)
            lines.append(f"diverged by {name}: {lanes.sum()} lanes (failed at {span}): {hint}")
    return lines


def _values(values, lanes: np.ndarray) -> str:
    """The distinct values of a per-lane parameter ``[L]`` on ``lanes``, for a message."""
    return ", ".join(f"{v:g}" for v in np.unique(np.asarray(values)[lanes]))


def _escape_remedy(lanes: np.ndarray, m: dict, batch: StudyBatch) -> str:
    """The costate escaped: a long single-shooting horizon, a gamma below critical, or else."""
    tp = np.asarray(batch.params.tp)
    long = lanes & (tp >= SINGLE_SHOOTING_MAX_TP)
    hints = []
    if long.any():
        segments = batch.problem.solver.segments
        hints.append(
            f"{long.sum()} with Tp >= {SINGLE_SHOOTING_MAX_TP:g} (Tp {_values(tp, long)}): "
            f"multiple shooting, solver.segments=auto (now {segments}; Tp / segments <= "
            f"{SATURATED_SEGMENT_MAX:g} s, horizon_steps a multiple of it)"
        )
    below = _gamma_remedy(lanes, m, batch)
    if "raise gamma" in below:
        hints.append(below.removeprefix("; "))
    if not hints:
        hints.append("the shooting diverged: try solver.line_search=4 or solver.method=newton")
    return "; ".join(hints)


def _gamma_remedy(lanes: np.ndarray, m: dict, batch: StudyBatch) -> str:
    """``"; K robust lanes have gamma below ...: raise gamma"``, or that gamma is above it
    (``""``: no robust lane, or a model without linearised channels)."""
    with np.errstate(divide="ignore"):
        gamma = 1.0 / np.asarray(batch.params.inv_gamma)  # inf: plain NMPC
    critical = _critical_gammas(lanes, m, batch)
    below = {k: c for k, c in critical.items() if gamma[k] < c}
    show = lambda d: ", ".join(f"{c:.3g}" for c in sorted(set(d.values())))
    now = lambda d: _values(gamma, np.isin(np.arange(len(lanes)), list(d)))
    if below:
        return (
            f"; {len(below)} robust lanes have gamma (now {now(below)}) below the linearised "
            f"critical gamma of their horizon ({show(below)}, "
            "jaxugv.ocp.robust.model_critical_gammas): raise gamma"
        )
    if critical:
        return (
            f"; gamma (now {now(critical)}) is above the linearised critical gamma of the "
            f"horizon ({show(critical)}): the saturation, not gamma, breaks the game"
        )
    return ""


def _critical_gammas(lanes: np.ndarray, m: dict, batch: StudyBatch) -> dict[int, float]:
    """``{lane: linearised critical gamma}`` of the robust ``lanes`` (the failed agent's
    weights, the master reference's heading; the largest over the channels)."""
    from jaxugv.ocp.robust import model_critical_gammas

    model, params = batch.problem.model, batch.params
    inv_gamma = np.asarray(params.inv_gamma)
    robust = np.flatnonzero(lanes & (inv_gamma > 0))
    if model.channels is None or not len(robust):
        return {}
    agents = np.maximum(np.asarray(m["failed_agent"])[:, 0].astype(int), 0)
    result, cache = {}, {}
    for lane in robust:
        a = agents[lane]
        heading = 0.0 if model.heading is None else float(params.master_ref[lane][model.heading])
        weights = [np.asarray(w[lane][a], float) for w in (params.Q, params.R, params.P)]
        key = (*(tuple(w) for w in weights), float(params.tp[lane]), round(heading, 12))
        if key not in cache and len(cache) < 16:  # each is costly: a weight sweep is sampled
            crit = model_critical_gammas(model, *weights, key[3], heading)
            cache[key] = max(crit.values())
        if key in cache:
            result[int(lane)] = cache[key]
    return result


def _health_causes(m: dict, diverged: np.ndarray, batch: StudyBatch) -> list[str]:
    """Neighbour overflow (any lane) and the Newton cap (lanes that did not diverge)."""
    problem, lines = batch.problem, []
    overflow = np.asarray(m["neighbor_overflow"])
    truncated = np.any(overflow > 0, axis=1)
    if truncated.any():
        lines.append(
            f"neighbour overflow: {truncated.sum()} lanes ({int(np.sum(overflow > 0))} rows, up "
            f"to {int(overflow.max())} of {batch.study.n_steps + 1} samples an agent): a cell held "
            f"more than topology_cell_capacity = {problem.apf.cell_capacity} agents, so APF forces "
            "and min_distance missed agents (status at least not_converged): raise "
            "topology_cell_capacity"
        )
    status = np.asarray(m["status"])
    unconverged = ~diverged[:, None] & (status == jaxugv.NOT_CONVERGED)
    capped = np.any(unconverged & (np.asarray(m["newton_iters_max"]) >= problem.solver.max_iter), 1)
    if capped.any():
        lines.append(
            f"Newton cap: {capped.sum()} lanes had samples stop at solver.max_iter = "
            f"{problem.solver.max_iter} above solver.tol = {problem.solver.tol:g} and recover: "
            "raise solver.max_iter or loosen solver.tol / solver.rtol"
        )
    other = np.any(unconverged, axis=1) & ~capped & ~truncated
    if other.any():
        lines.append(f"not_converged without a recorded cause: {other.sum()} lanes")
    return lines


def _near_collisions(m: dict, status: np.ndarray, batch: StudyBatch) -> list[tuple[int, str]]:
    """Lanes whose agents came closer than ``safety_radius`` and than they started (warned,
    converged or not); an info line for lanes that only start that close."""
    safety = batch.study.apf.min_search_radius
    closest = np.asarray(m["min_distance"])
    start = _start_separation(batch)
    close = (closest < safety) & (closest < start * (1.0 - 1e-9))
    lanes = np.any(close, axis=1)
    lines = []
    if lanes.any():
        converged = np.all(status[lanes] == jaxugv.CONVERGED, axis=1).sum()
        params = batch.params
        if batch.problem.apf.placement is None or not np.any(np.asarray(params.apf_intensity)):
            hint = "switch the APF on: apf.intensity, apf.radius"
        else:
            hint = (
                f"the APF (apf.intensity {_values(params.apf_intensity, lanes)}, apf.radius "
                f"{_values(params.apf_radius, lanes)}) did not keep them apart: tune "
                "apf.intensity / apf.radius"
            )
        lines.append((logging.WARNING, (
            f"near collisions: {lanes.sum()} lanes ({converged} converged) brought agents "
            f"closer than safety_radius = {safety:g} and than they started (closest "
            f"{closest[close].min():.3g}; close_samples in metrics.csv): {hint}"
        )))  # fmt: skip
    start_only = np.any(start < safety, axis=1) & ~lanes
    if start_only.any():
        lines.append((logging.INFO, (
            f"{start_only.sum()} lanes start with agents closer than safety_radius = {safety:g}"
            " (counted in close_samples) and never come closer"
        )))  # fmt: skip
    return lines


def _start_separation(batch: StudyBatch) -> np.ndarray:
    """``[L, N]`` each agent's distance to its nearest other agent at the start."""
    s0 = np.asarray(batch.params.s0)
    s0 = np.broadcast_to(s0, (len(batch.first), *s0.shape[-2:]))
    p = np.asarray(batch.problem.model.position(s0), float)  # [L, N, 2]
    out = np.full(p.shape[:2], np.inf)
    if p.shape[1] < 2:
        return out
    done: dict[bytes, np.ndarray] = {}
    for lane, q in enumerate(p):
        key = q.tobytes()
        if key not in done:
            nearest = np.empty(len(q))
            for i in range(0, len(q), 256):  # blocks: no [N, N] matrix for big formations
                d = np.hypot(*np.moveaxis(q[i : i + 256, None] - q[None], -1, 0))
                d[np.arange(len(d)), np.arange(i, i + len(d))] = np.inf
                nearest[i : i + len(d)] = d.min(axis=1)
            done[key] = nearest
        out[lane] = done[key]
    return out
