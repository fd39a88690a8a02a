"""Trajectory figures of a diverged lane (jaxugv.viz.plotting): drawn up to the freeze, framed by
what is drawn. Synthetic trajectories in the thesis model's state (x, v, theta), position
(x, x tan(theta)); no solve."""

import matplotlib.pyplot as plt
import numpy as np
import pytest

from jaxugv import CONVERGED, DIVERGED
from jaxugv.viz.plotting import freeze_index, plot_trajectories, view_box

T, N, K_FREEZE, DT = 60, 3, 40, 0.01


def _states() -> tuple[np.ndarray, np.ndarray]:
    """``(s [T, N, 3], status [T, N])``: agents moving from (i, ...) towards x = 5 + i at a
    heading of 0.3 rad, the lane frozen at ``K_FREEZE``, after which its states explode."""
    k = np.arange(T)[:, None]
    x = np.minimum(k, K_FREEZE) / K_FREEZE * 5.0 + np.arange(N)[None, :]
    s = np.stack([x, np.zeros_like(x), np.full_like(x, 0.3)], axis=-1)
    s[K_FREEZE + 1 :, :, 0] = 1e6  # the tail explodes: x, and y = x tan(theta)
    s[K_FREEZE + 1 :, :, 2] = np.pi / 2 - 1e-9
    s[-1, 0] = np.inf
    status = np.full((T, N), CONVERGED)
    status[K_FREEZE:] = DIVERGED
    return s, status


def _limits(fig) -> np.ndarray:
    """``[[x0, x1], [y0, y1]]`` of the figure's axes once drawn (the aspect applied)."""
    fig.canvas.draw()
    (ax,) = fig.axes
    return np.asarray([ax.get_xlim(), ax.get_ylim()])


def _pre_freeze_box(s: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre and half width of the square around the positions up to the freeze."""
    p = s[: K_FREEZE + 1]
    xy = np.stack([p[..., 0], p[..., 0] * np.tan(p[..., 2])], axis=-1).reshape(-1, 2)
    lo, hi = xy.min(0), xy.max(0)
    return (lo + hi) / 2, float((hi - lo).max()) / 2


def test_freeze_index_is_the_first_sample_diverged_from_then_on():
    status = np.zeros((6, 2), dtype=int)
    assert freeze_index(status) is None
    status[2, 1] = DIVERGED  # one agent's solve diverged: not yet frozen
    status[4:] = DIVERGED
    assert freeze_index(status) == 4
    assert freeze_index(np.full((3, 2), DIVERGED)) == 0


def test_an_exploding_tail_is_not_drawn_and_the_axes_stay_near_the_pre_freeze_part():
    s, status = _states()
    fig = plot_trajectories(s, "diverged", status=status, dt=DT)
    centre, half = _pre_freeze_box(s)
    # equal aspect widens the shorter side to the axes' shape (6 x 5 in figure: at most ~1.5x
    # the longer side here) and autoscale adds 5 %: 2 half widths bound both
    lim = _limits(fig)
    assert np.all(lim[:, 0] >= centre - 2 * half) and np.all(lim[:, 1] <= centre + 2 * half), lim
    ax = fig.axes[0]
    drawn = [line.get_xdata() for line in ax.lines if line.get_label().startswith(("m", "f"))]
    assert len(drawn) == N and all(len(x) == K_FREEZE + 1 for x in drawn)
    assert np.max(np.concatenate(drawn)) < 1e3  # no sample after the freeze
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert f"diverged at t = {K_FREEZE * DT:.2f} s" in labels, labels
    plt.close(fig)


def test_an_excursion_before_the_freeze_is_clipped_and_noted():
    # theta crossing pi/2 before the lane froze: y = x tan(theta) of one sample is huge
    s, status = _states()
    s[10, 1, 2] = np.pi / 2 - 1e-4  # y ~ 1e4 at sample 10 of agent 1
    references = s[K_FREEZE]  # the references where the paths end
    fig = plot_trajectories(s, status=status, dt=DT, references=references)
    s_ok = s.copy()
    s_ok[10, 1, 2] = 0.3
    centre, half = _pre_freeze_box(s_ok)
    lim = _limits(fig)
    assert np.all(lim[:, 0] >= centre - 2 * half) and np.all(lim[:, 1] <= centre + 2 * half), lim
    notes = [t.get_text() for t in fig.axes[0].texts]
    assert any(n.startswith("paths leave the view") for n in notes), notes
    plt.close(fig)


@pytest.mark.parametrize("with_status", [False, True])
def test_a_converged_lane_is_framed_whole(with_status):
    s, status = _states()
    s, status = s[: K_FREEZE + 1], np.full((K_FREEZE + 1, N), CONVERGED)  # never froze
    s[20, 2, 2] = 0.9  # an overshoot within the span of the start-to-end box: kept in view
    fig = plot_trajectories(s, status=status if with_status else None)
    p = np.stack([s[..., 0], s[..., 0] * np.tan(s[..., 2])], axis=-1).reshape(-1, 2)
    lim = _limits(fig)
    assert np.all(lim[:, 0] <= p.min(0)) and np.all(lim[:, 1] >= p.max(0)), lim
    assert not fig.axes[0].texts  # nothing clipped
    plt.close(fig)


def test_view_box_keeps_points_within_one_span_of_the_anchors():
    anchors = np.asarray([[0.0, 0.0], [4.0, 2.0]])  # span 4
    paths = np.asarray([[-3.0, 1.0], [2.0, 5.9], [9.0, 0.0], [0.0, -50.0], [np.nan, 1.0]])
    lo, hi, clipped = view_box(paths, anchors)
    assert lo.tolist() == [-3.0, 0.0] and hi.tolist() == [4.0, 5.9] and clipped
    lo, hi, clipped = view_box(paths[:2], anchors)
    assert not clipped
