"""Disturbance draws of SPEC §4 (host side: they are data, made once per study point).

The thesis draws ``rng(seed); val1 = -1 + 2*rand; val2 = -1 + 2*rand; w = w_bar * val``.
``numpy.random.RandomState(seed).random_sample()`` yields MATLAB's default (Mersenne Twister)
doubles, so the draw is reproducible from the seed alone and independent of the batch it sits in.
"""

from __future__ import annotations

import numpy as np


def thesis_disturbance(seed: int, w_bar=(0.2, 0.2)) -> np.ndarray:
    """Constant disturbance ``w ~ U(-w_bar, w_bar) [2]`` drawn as the thesis' MATLAB code does."""
    rng = np.random.RandomState(int(seed))
    val = np.array([-1.0 + 2.0 * rng.random_sample() for _ in range(len(w_bar))])
    return np.asarray(w_bar, dtype=np.float64) * val
