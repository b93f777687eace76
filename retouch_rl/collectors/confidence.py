"""Confidence intervals of mean rollout scores: a percentile bootstrap over the rollouts."""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def bootstrap_ci(values: Sequence[float], level: float = 0.95, samples: int = 5000, seed: int = 0) -> tuple[float, float, float]:
    """``(mean, low, high)``: the mean of ``values`` and the ``level`` percentile-bootstrap interval
    of it (``samples`` resamples with replacement, seeded, so a table repeats)."""
    x = np.asarray(values, dtype=np.float64)
    if x.ndim != 1 or len(x) == 0 or not np.isfinite(x).all():
        raise ValueError(f"values: expected a non-empty 1-D list of finite scores, got shape {x.shape}")
    if not 0.0 < level < 1.0:
        raise ValueError(f"level: expected a probability in (0, 1), got {level}")
    means = np.random.default_rng(seed).choice(x, size=(samples, len(x)), replace=True).mean(1)
    tail = (1.0 - level) / 2.0
    low, high = np.quantile(means, [tail, 1.0 - tail])
    return float(x.mean()), float(low), float(high)
