"""Statistics over seeds shared by the result writers."""

from __future__ import annotations

import numpy as np


def bootstrap_ci(x, rng: np.random.Generator, n: int) -> tuple[float, float]:
    """95 % percentile bootstrap interval of the mean of ``x`` over axis 0 (the seeds), from
    ``n`` resamples with replacement."""
    x = np.asarray(x, float)
    idx = rng.integers(0, len(x), size=(n, len(x)))
    means = x[idx].mean(axis=1)
    lo, hi = np.percentile(means, [2.5, 97.5], axis=0)
    return lo, hi
