"""Figures of thesis chapter 3: numpy in, matplotlib ``Figure`` out (no jit, no config).

Import this module only where figures are drawn: it selects the non-interactive ``Agg`` backend.
"""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402


def positions(s: np.ndarray, model=None) -> np.ndarray:
    """Planar positions ``[..., 2]`` of states ``s [..., nx]`` by ``model`` (default thesis)."""
    from jaxugv.models.dynamics import THESIS

    return np.asarray((model or THESIS).position(np.asarray(s)))


def _agent_label(i: int) -> str:
    return "master" if i == 0 else f"follower {i}"


def freeze_index(status) -> int | None:
    """First sample of ``status [T, N]`` from which every agent is ``DIVERGED`` (the lane froze,
    SPEC §3); ``None`` if the lane never froze."""
    from jaxugv._types import DIVERGED

    frozen = np.all(np.asarray(status) == DIVERGED, axis=-1)  # [T]
    if not frozen[-1]:
        return None
    return int(len(frozen) - np.argmin(frozen[::-1])) if not frozen.all() else 0


def view_box(paths: np.ndarray, anchors: np.ndarray):
    """The box ``(lo [2], hi [2])`` a trajectory plot frames, and whether a path leaves it.

    The box of the finite ``anchors [M, 2]`` (starts, ends, references), widened to every finite
    point of ``paths [K, 2]`` within one box span of it (a span of at least 1). Points farther
    out are excursions of a diverging lane (the thesis' ``y = x tan(theta)`` as theta crosses
    +-pi/2) that would shrink everything else to a dot: they are left outside the view.
    """
    finite = lambda a: a[np.isfinite(a).all(axis=-1)]
    anchors, pts = finite(np.reshape(anchors, (-1, 2))), finite(np.reshape(paths, (-1, 2)))
    if not len(anchors):
        anchors = pts[:1] if len(pts) else np.zeros((1, 2))
    lo, hi = anchors.min(0), anchors.max(0)
    span = max(float((hi - lo).max()), 1.0)
    inside = np.all((pts >= lo - span) & (pts <= hi + span), axis=-1)
    if inside.any():
        lo, hi = np.minimum(lo, pts[inside].min(0)), np.maximum(hi, pts[inside].max(0))
    return lo, hi, not inside.all()


def plot_trajectories(
    s: np.ndarray, title: str = "", model=None, *, status=None, dt=None, references=None
) -> Figure:
    """Paths in the plane of states ``s [T, N, nx]`` (fig. 3.10, 3.14): the position of
    ``model`` (a :class:`jaxugv.models.model.Model`; default the thesis' ``(x, x tan(theta))``).

    ``status [T, N]`` (:class:`jaxugv.Trajectory`'s): a lane that froze (:func:`freeze_index`)
    is drawn up to its freeze sample, marked ``x`` ("diverged at t = k dt"; ``dt`` in s, or
    the sample index without it). ``references [N, nx]``: drawn as hollow diamonds. The axes
    frame the drawn data and the references (:func:`view_box`); excursions beyond it are noted.
    """
    p = positions(np.asarray(s), model)
    k = None if status is None else freeze_index(status)
    drawn = p if k is None else p[: k + 1]
    fig, ax = plt.subplots(figsize=(6, 5))
    _draw_paths(ax, drawn, end_marker="s" if k is None else None)
    anchors = [drawn[0], drawn[-1]]
    if k is not None:
        when = f"t = {k * dt:.2f} s" if dt is not None else f"sample {k}"
        ax.plot(*drawn[-1].T, "x", color="k", ms=8, mew=2, label=f"diverged at {when}")
    if references is not None:
        ref = positions(np.asarray(references), model)
        ax.plot(*ref.T, "D", color="0.35", mfc="none", ms=6, label="references")
        anchors.append(ref)
    _frame(ax, drawn, np.concatenate(anchors))
    ylabel = "y = x tan(theta)" if model is None or model.name == "thesis" else "y"  # polar
    ax.set(xlabel="x", ylabel=ylabel, title=title or "trajectories")
    ax.grid(True)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def _draw_paths(ax, p: np.ndarray, end_marker: str | None) -> None:
    """Each agent's path of ``p [T, N, 2]``: a line, its start ``o`` and its end."""
    for i in range(p.shape[1]):
        x, y = p[:, i, 0], p[:, i, 1]
        (line,) = ax.plot(x, y, lw=1.8, label=_agent_label(i))
        ax.plot(x[0], y[0], "o", color=line.get_color(), ms=4)
        if end_marker:
            ax.plot(x[-1], y[-1], end_marker, color=line.get_color(), ms=5)


def _frame(ax, drawn: np.ndarray, anchors: np.ndarray) -> None:
    """Frame the box of :func:`view_box` (plus the usual margins, equal aspect); a note where a
    path leaves it."""
    lo, hi, clipped = view_box(drawn, anchors)
    ax.ignore_existing_data_limits = True  # autoscale to the box, not to every point drawn
    ax.update_datalim(np.stack([lo, hi]))
    ax.autoscale_view()
    ax.set_aspect("equal", adjustable="datalim")
    if clipped:
        pts = drawn[np.isfinite(drawn).all(axis=-1)]
        a, b = pts.min(0), pts.max(0)
        note = f"paths leave the view: x {a[0]:.3g} .. {b[0]:.3g}, y {a[1]:.3g} .. {b[1]:.3g}"
        ax.text(0.01, 0.01, note, transform=ax.transAxes, fontsize=7, va="bottom")


def plot_controls(t: np.ndarray, u: np.ndarray, title: str = "", names=("F", "omega")) -> Figure:
    """Controls ``u [T, N, nu]`` over time ``t [T]`` (thesis fig. 3.11-3.12, 3.15-3.16)."""
    u = np.asarray(u)
    fig, axes = plt.subplots(len(names), 1, sharex=True, figsize=(7, 5))
    labels = [f"u{k + 1} = {name}" for k, name in enumerate(names)]
    for k, (ax, name) in enumerate(zip(axes, labels)):
        for i in range(u.shape[1]):
            ax.plot(t, u[:, i, k], lw=1.2, label=_agent_label(i))
        ax.set(ylabel=name)
        ax.grid(True)
    axes[0].set_title(title or "controls")
    axes[-1].set(xlabel="t (s)")
    axes[0].legend(fontsize=8, ncol=3)
    fig.tight_layout()
    return fig


def save(fig: Figure, path) -> None:
    """Write ``fig`` as PNG and release it."""
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_master_distance(t: np.ndarray, d: np.ndarray, title: str = "") -> Figure:
    """Master-follower distances ``d [T, N]`` over time (thesis fig. 3.18-3.19)."""
    fig, ax = plt.subplots(figsize=(7, 4))
    for i in range(1, d.shape[1]):
        ax.plot(t, d[:, i], lw=1.5, label=_agent_label(i))
    ax.set(xlabel="t (s)", ylabel="distance to master", title=title or "master-follower distance")
    ax.grid(True)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def plot_disturbance(t: np.ndarray, w: dict[str, np.ndarray], title: str = "") -> Figure:
    """Worst-case disturbances ``{label: w* [T, 2]}`` of the master (thesis fig. 3.25-3.31)."""
    fig, axes = plt.subplots(2, 1, sharex=True, figsize=(7, 5))
    for label, wk in w.items():
        for k, ax in enumerate(axes):
            ax.plot(t, wk[:, k], lw=1.3, label=label)
    for k, ax in enumerate(axes):
        ax.set(ylabel=f"w{k + 1}*")
        ax.grid(True)
    axes[0].set_title(title or "worst-case disturbance of the master")
    axes[0].legend(fontsize=8)
    axes[-1].set(xlabel="t (s)")
    fig.tight_layout()
    return fig


def plot_series(
    x, ys: dict[str, np.ndarray], xlabel: str, ylabel: str, title: str = "", logy: bool = False
) -> Figure:
    """Lines ``{label: y [len(x)]}`` with markers (consumption vs gamma or agent, 3.33-3.34)."""
    fig, ax = plt.subplots(figsize=(6.5, 4))
    for label, y in ys.items():
        ax.plot(x, y, "o-", lw=1.3, label=label)
    ax.set(xlabel=xlabel, ylabel=ylabel, title=title)
    if logy:
        ax.set_yscale("log")
    ax.grid(True)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def plot_trajectory_grid(
    grid: dict[tuple, np.ndarray],
    rows,
    cols,
    row_name: str,
    col_name: str,
    title: str = "",
    model=None,
) -> Figure:
    """Trajectories ``{(row, col): s [T, N, nx]}`` as a grid of panels (APF study, 3.38-3.52)."""
    fig, axes = plt.subplots(
        len(rows), len(cols), figsize=(3.2 * len(cols), 2.9 * len(rows)), squeeze=False
    )
    for a, r in enumerate(rows):
        for b, c in enumerate(cols):
            ax, p = axes[a][b], positions(grid[(r, c)], model)
            for i in range(p.shape[1]):
                ax.plot(p[:, i, 0], p[:, i, 1], lw=1.0)
            ax.set_title(f"{row_name}={r:g}, {col_name}={c:g}", fontsize=9)
            ax.grid(True)
            ax.tick_params(labelsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    return fig
