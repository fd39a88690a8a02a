"""Monte-Carlo figures: distributions and failure rates against gamma (numpy in, Figure out).

Import only where figures are drawn (it selects matplotlib's ``Agg`` backend, as
:mod:`jaxugv.viz.plotting` does).
"""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import matplotlib.ticker  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402


def plot_distribution_vs_gamma(
    gammas: list[float],
    samples: list[np.ndarray],
    metric: str,
    *,
    baselines: dict[str, np.ndarray] | None = None,
    title: str = "",
) -> Figure:
    """Box plots of ``samples[i]`` (values across seeds, agents, ...) at each ``gammas[i]``.

    ``baselines`` (e.g. ``{"nominal": values}``) are drawn as extra boxes on the right. Whiskers
    span the 5-95 % quantiles; the mean is a marker.
    """
    baselines = baselines or {}
    data = [np.asarray(s, float) for s in samples] + [
        np.asarray(v, float) for v in baselines.values()
    ]
    labels = [f"{g:g}" for g in gammas] + list(baselines)
    keep = [i for i, d in enumerate(data) if np.isfinite(d).any()]
    fig, ax = plt.subplots(figsize=(7, 4))
    if keep:
        ax.boxplot(
            [data[i][np.isfinite(data[i])] for i in keep],
            positions=keep,
            whis=(5, 95),
            showmeans=True,
            showfliers=False,
        )
    for i in set(range(len(data))) - set(keep):  # every run of this gamma diverged
        ax.text(
            i, 0.5, "no finite\nvalue", ha="center", va="center", transform=ax.get_xaxis_transform()
        )
    ax.set_xticks(range(len(data)), labels)
    ax.set_xlim(-0.5, len(data) - 0.5)
    ax.set(xlabel="gamma", ylabel=metric, title=title or f"{metric} across seeds")
    ax.grid(True, axis="y")
    fig.tight_layout()
    return fig


def plot_failure_rate(
    gammas: list[float], rates: dict[str, np.ndarray], *, title: str = ""
) -> Figure:
    """Failure rate (share of diverged runs) against gamma, one line per label of ``rates``."""
    fig, ax = plt.subplots(figsize=(6, 4))
    for label, r in rates.items():
        ax.plot(gammas, 100.0 * np.asarray(r, float), "o-", lw=1.5, label=label)
    ax.set_xscale("log")
    ax.set_xticks(gammas, [f"{g:g}" for g in gammas])
    ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())  # only the study gammas
    ax.set(xlabel="gamma", ylabel="diverged runs (%)", title=title or "failure rate")
    ax.set_ylim(-3, 103)
    ax.grid(True)
    if rates:
        ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def save(fig: Figure, path) -> None:
    """Write ``fig`` as PNG and release it."""
    fig.savefig(path, dpi=110)
    plt.close(fig)
