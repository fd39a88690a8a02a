"""Animated GIF of a formation in the plane: numpy in, GIF file out (no jit, no config).

Import this module only where animations are drawn: it selects the non-interactive ``Agg``
backend (as :mod:`jaxugv.viz.plotting` does).
"""

from __future__ import annotations

import math
import os
import tempfile
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.animation import FuncAnimation, PillowWriter  # noqa: E402

_UMASK = os.umask(0)
os.umask(_UMASK)


def _agent_label(i: int) -> str:
    return "master" if i == 0 else f"follower {i}"


def _masked(a: np.ndarray) -> np.ndarray:
    """``a [T, N, 2]`` as float with every point having a non-finite coordinate set to NaN."""
    a = np.array(a, dtype=float)
    a[~np.isfinite(a).all(axis=-1)] = np.nan
    return a


def frame_indices(T: int, max_frames: int) -> np.ndarray:
    """At most ``max_frames`` sample indices evenly spread over ``0..T-1``, both ends included."""
    return np.round(np.linspace(0, T - 1, min(T, max_frames))).astype(int)


def animate_formation(
    positions,
    path,
    *,
    dt,
    references=None,
    title="",
    fps=20,
    max_frames=150,
    trail=True,
    agent_labels=None,
) -> Path:
    """Write an animated GIF of planar ``positions [T, N, 2]`` (agent 0: master) to ``path``.

    Samples are ``dt`` seconds apart; at most ``max_frames`` of them are drawn (evenly, first
    and last included), shown at ``fps`` frames per second with ``t = k dt`` in the title.
    ``references [T, N, 2]`` (formation slots) are drawn as hollow markers, ``trail`` draws each
    path up to the current sample. Non-finite points are not drawn. The file is written
    atomically (temp file beside it, then ``os.replace``). Returns ``Path(path)``.
    """
    pos, ref, labels = _checked(positions, references, agent_labels, dt, fps, max_frames)
    fig, ax = plt.subplots(figsize=(5, 5), dpi=80)
    centre, half = _square_view(pos, ref)
    ax.set(xlim=(centre[0] - half, centre[0] + half), ylim=(centre[1] - half, centre[1] + half))
    ax.set(xlabel="x", ylabel="y", aspect="equal")
    ax.grid(True)
    trails, refs, dots = _artists(ax, labels, ref is not None, trail)
    ax.legend(fontsize=8, loc="upper right")

    def draw(k: int):
        for lines, a in [(dots, pos), (refs, ref)]:
            for i, line in enumerate(lines):  # a non-finite point: an empty marker
                line.set_data(*(a[k, i, :, None] if np.isfinite(a[k, i]).all() else ([], [])))
        for i, line in enumerate(trails):
            line.set_data(pos[: k + 1, i, 0], pos[: k + 1, i, 1])  # NaN: a gap in the line
        ax.set_title(f"{title + '   ' if title else ''}t = {k * dt:.2f} s  (k = {k})")
        return [*trails, *refs, *dots]

    def save(tmp: str) -> None:  # made once the temp file exists: no animation left unsaved
        frames = frame_indices(len(pos), max_frames)
        anim = FuncAnimation(fig, draw, frames=frames, init_func=lambda: [], cache_frame_data=False)
        anim.save(tmp, writer=PillowWriter(fps=fps))

    try:
        return _write_atomically(Path(path), save)
    finally:
        plt.close(fig)


def _checked(positions, references, agent_labels, dt, fps, max_frames):
    """``(positions, references, labels)`` checked, non-finite points set to NaN."""
    pos = np.asarray(positions)
    if pos.ndim != 3 or pos.shape[2] != 2 or pos.shape[1] < 1:
        raise ValueError(f"positions must have shape [T, N, 2], got {pos.shape}")
    T, N, _ = pos.shape
    if T < 1:
        raise ValueError(f"positions need T >= 1 samples, got T = {T}")
    if not (dt > 0 and math.isfinite(dt)):
        raise ValueError(f"dt must be a finite number > 0, got dt = {dt!r}")
    if not fps >= 1:
        raise ValueError(f"fps must be >= 1, got fps = {fps!r}")
    if not max_frames >= 2:
        raise ValueError(f"max_frames must be >= 2, got max_frames = {max_frames!r}")
    ref = None if references is None else np.asarray(references)
    if ref is not None and ref.shape != pos.shape:
        raise ValueError(f"references must have shape {pos.shape} of positions, got {ref.shape}")
    labels = [_agent_label(i) for i in range(N)] if agent_labels is None else list(agent_labels)
    if len(labels) != N:
        raise ValueError(f"agent_labels must name the N = {N} agents, got {len(labels)} labels")
    return _masked(pos), None if ref is None else _masked(ref), labels


def _square_view(pos: np.ndarray, ref) -> tuple[np.ndarray, float]:
    """``(centre [2], half width)`` of a square view of every finite point, 8 % margin."""
    pts = pos if ref is None else np.concatenate([pos, ref])
    finite = pts[np.isfinite(pts).all(axis=-1)]
    lo, hi = (finite.min(0), finite.max(0)) if len(finite) else (np.zeros(2), np.zeros(2))
    return (lo + hi) / 2, max((hi - lo).max() / 2, 0.5) * 1.08


def _artists(ax, labels: list, with_refs: bool, trail: bool):
    """Empty ``(trails, references, dots)`` lines per agent: master a star, followers dots."""
    N = len(labels)
    style = lambda i: dict(color=f"C{i % 10}", ls="", marker="o" if i else "*", ms=7 if i else 14)
    trails = [ax.plot([], [], lw=0.8, color=f"C{i % 10}")[0] for i in range(N)] if trail else []
    hollow = dict(mfc="none", mew=1.2)
    refs = [ax.plot([], [], **style(i), **hollow)[0] for i in range(N)] if with_refs else []
    dots = [ax.plot([], [], label=labels[i], **style(i))[0] for i in range(N)]
    return trails, refs, dots


def _write_atomically(path: Path, write) -> Path:
    """``write(tmp)`` to a temp file beside ``path``, then ``os.replace`` it there."""
    tmp = None
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".gif")
        os.close(fd)
        write(tmp)
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; give the usual permissions
        os.replace(tmp, path)
    except BaseException:
        if tmp is not None:
            Path(tmp).unlink(missing_ok=True)
        raise
    return path
