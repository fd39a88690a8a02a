"""jaxugv.animation: GIF frame count, moving content, NaN tolerance, input checks, atomic write."""

import matplotlib.pyplot as plt
import numpy as np
import pytest
from PIL import Image

from jaxugv.animation import animate_formation, frame_indices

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


def test_overwrites_and_labels(tmp_path):
    path = tmp_path / "a.gif"
    path.write_bytes(b"old")
    animate_formation(circle(8, 2), str(path), dt=DT, agent_labels=["lead", "wing"], fps=5)
    assert frames_of(path)[0] == 8
    only_gif(tmp_path, "a.gif")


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
