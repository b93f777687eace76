"""Per-frame tactile summaries used by plots and diagnostics [SPEC 8].

Contact onset is the first frame where any taxel's force norm exceeds ``CONTACT_THRESHOLD``
(1.0 N in the paper's offline diagnostic).
"""
from __future__ import annotations

import numpy as np

CONTACT_THRESHOLD = 1.0


def finger_force_norm(tactile: np.ndarray) -> np.ndarray:
    """``(T, 5, 120, 3)`` -> ``(T, 5)``: norm of each finger's resultant force, per frame."""
    return np.linalg.norm(np.asarray(tactile, dtype=np.float64).sum(-2), axis=-1)


def contact_onset(tactile: np.ndarray, threshold: float = CONTACT_THRESHOLD) -> int | None:
    """First frame of ``(T, 5, 120, 3)`` where any taxel's norm exceeds ``threshold``; None if never."""
    over = (np.linalg.norm(np.asarray(tactile), axis=-1) > threshold).any(axis=(-1, -2))
    hits = np.flatnonzero(over)
    return int(hits[0]) if len(hits) else None
