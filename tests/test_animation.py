"""jaxugv.viz.animation: GIF frame count, moving content, NaN tolerance, input checks, atomic
write."""

import matplotlib.pyplot as plt
import numpy as np
import pytest
from PIL import Image

from jaxugv.viz.animation import animate_formation, frame_indices

DT = 0.05


def circle(T: int, N: int = 3) -> np.ndarray:
    """``[T, N, 2]``: N agents on concentric circles, a quarter turn apart."""
    t = np.arange(T) * DT
    phase = t[:, None] * 0.8 + np.arange(N)[None, :] * np.pi / 2
    radius = 1.0 + 0.5 * np.arange(N)[None, :]
    return np.stack([radius * np.cos(phase), radius * np.sin(phase)], axis=-1)


def frames_of(path):
    with Image.open(path) as im:
        assert im.format == "GIF"
        n = im.n_frames
        first = np.asarray(im.convert("RGB"))
        im.seek(n - 1)
        last = np.asarray(im.convert("RGB"))
    return n, first, last


def only_gif(tmp_path, name):
    assert sorted(p.name for p in tmp_path.iterdir()) == [name]  # no stray temp files


@pytest.mark.parametrize("T, max_frames", [(300, 40), (12, 40)])
def test_gif_frames(tmp_path, T, max_frames):
    pos = circle(T)
    refs = pos * 1.1
    out = animate_formation(
        pos, tmp_path / "f.gif", dt=DT, references=refs, title="circle", max_frames=max_frames
    )
    assert out == tmp_path / "f.gif" and out.stat().st_size > 0
    n, first, last = frames_of(out)
    assert n == min(max_frames, T)
    assert first.shape == last.shape and not np.array_equal(first, last)
    only_gif(tmp_path, "f.gif")


def test_frame_indices_even_with_ends():
    idx = frame_indices(300, 40)
    assert len(idx) == 40 and idx[0] == 0 and idx[-1] == 299
    assert np.all(np.diff(idx) > 0)
    assert list(frame_indices(5, 40)) == [0, 1, 2, 3, 4]
    assert list(frame_indices(1, 40)) == [0]


def test_nan_and_inf_positions_do_not_crash(tmp_path):
    pos = circle(60)
    pos[20:, 2] = np.nan  # a diverged lane
    pos[5, 1, 0] = np.inf
    pos[-1] = np.nan  # nothing drawable in the last frame
    refs = circle(60)
    refs[10:15, 0] = np.nan
    out = animate_formation(
        pos, tmp_path / "nan.gif", dt=DT, references=refs, max_frames=20, trail=False
    )
    assert frames_of(out)[0] == 20
    out = animate_formation(np.full((4, 2, 2), np.nan), tmp_path / "nan.gif", dt=DT)
    assert frames_of(out)[0] == 4
    only_gif(tmp_path, "nan.gif")


def all_frames(path) -> np.ndarray:
    """Every frame of a GIF as RGB ``[F, H, W, 3]``."""
    with Image.open(path) as im:
        out = []
        for i in range(im.n_frames):
            im.seek(i)
            out.append(np.asarray(im.convert("RGB")))
    return np.stack(out)


def capture_figures(monkeypatch) -> list:
    """The figures animate_formation draws, kept when it closes them (plt.close wrapped)."""
    figures, close = [], plt.close

    def keep(fig=None):
        figures.append(fig)
        close(fig)

    monkeypatch.setattr(plt, "close", keep)
    return figures


def legend_box(fig) -> tuple[slice, slice]:
    """The legend's pixel rows and columns in the saved frames (rows counted from the top)."""
    box = fig.axes[0].get_legend().get_window_extent()
    height = round(fig.get_size_inches()[1] * fig.dpi)
    rows = slice(int(height - box.y1), int(np.ceil(height - box.y0)) + 1)
    return rows, slice(int(box.x0), int(np.ceil(box.x1)) + 1)


def test_overwrites_and_labels(tmp_path, monkeypatch):
    path = tmp_path / "a.gif"
    path.write_bytes(b"old")
    pos = circle(8, 2)
    figures = capture_figures(monkeypatch)
    animate_formation(pos, str(path), dt=DT, agent_labels=["lead", "wing"], fps=5)
    assert frames_of(path)[0] == 8
    only_gif(tmp_path, "a.gif")

    # The labels are the legend's, in agent order, each on its own agent's marker: the line so
    # labelled has that agent's colour and shows that agent at the last frame drawn.
    (fig,) = figures
    ax, legend = fig.axes[0], fig.axes[0].get_legend()
    assert [t.get_text() for t in legend.get_texts()] == ["lead", "wing"]
    for i, name in enumerate(["lead", "wing"]):
        (line,) = [ln for ln in ax.get_lines() if ln.get_label() == name]
        np.testing.assert_array_equal(np.ravel(line.get_data()), pos[-1, i])
        assert line.get_color() == legend.legend_handles[i].get_color() == f"C{i}"

    # ... and they are drawn into every frame: the same animation with other labels differs
    # strongly (a text pixel against the background, > 96 of 255 after the GIF palette's
    # quantisation) inside the legend of every frame.
    other = animate_formation(pos, tmp_path / "b.gif", dt=DT, agent_labels=["a", "b"], fps=5)
    diff = np.abs(all_frames(path).astype(int) - all_frames(other).astype(int)).max(axis=-1)
    rows, cols = legend_box(fig)
    assert np.all(np.sum(diff[:, rows, cols] > 96, axis=(1, 2)) > 50)

    # default labels: the master, then the followers by number
    animate_formation(circle(4, 3), tmp_path / "c.gif", dt=DT)
    texts = [t.get_text() for t in figures[-1].axes[0].get_legend().get_texts()]
    assert texts == ["master", "follower 1", "follower 2"]


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(positions=np.zeros((10, 3))), r"\(10, 3\)"),
        (dict(positions=np.zeros((10, 3, 3))), r"\(10, 3, 3\)"),
        (dict(positions=np.zeros((0, 3, 2))), "T = 0"),
        (dict(dt=0.0), "dt = 0.0"),
        (dict(dt=-0.1), "dt = -0.1"),
        (dict(dt=float("nan")), "dt = nan"),
        (dict(fps=0), "fps = 0"),
        (dict(max_frames=1), "max_frames = 1"),
        (dict(references=np.zeros((10, 2, 2))), r"\(10, 2, 2\)"),
        (dict(agent_labels=["a", "b"]), "2 labels"),
    ],
)
def test_bad_input(tmp_path, kwargs, match):
    args = dict(positions=np.zeros((10, 3, 2)), path=tmp_path / "bad.gif", dt=DT) | kwargs
    with pytest.raises(ValueError, match=match):
        animate_formation(**args)
    assert list(tmp_path.iterdir()) == []


def test_figures_closed_and_missing_folder(tmp_path):
    before = plt.get_fignums()
    animate_formation(circle(5), tmp_path / "ok.gif", dt=DT)
    with pytest.raises(FileNotFoundError):
        animate_formation(circle(5), tmp_path / "missing" / "x.gif", dt=DT)
    assert plt.get_fignums() == before
    only_gif(tmp_path, "ok.gif")
