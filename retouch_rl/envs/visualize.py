"""Pictures of an env state: the three camera views and a tactile heat-map per finger.

Used by the ``show-env`` and ``expert-video`` recipes. Heat-maps show each taxel's force norm on
the 12 x 10 pad grid, row 0 (the fingertip) at the top.
"""
from __future__ import annotations

import numpy as np

from retouch_rl.layout import builtin_layout
from retouch_rl.schema import FINGERS, VIEWS


def _colormap(x: np.ndarray) -> np.ndarray:
    """[0, 1] -> (..., 3) uint8, black -> red -> yellow -> white (a small 'hot' map)."""
    x = np.clip(x, 0.0, 1.0)[..., None]
    rgb = np.concatenate([np.clip(3 * x, 0, 1), np.clip(3 * x - 1, 0, 1), np.clip(3 * x - 2, 0, 1)], -1)
    return (255 * rgb).astype(np.uint8)


def tactile_heatmaps(frame: np.ndarray, height: int, max_force: float = 2.0) -> np.ndarray:
    """``(5, 120, 3)`` forces -> one ``(height, W, 3)`` uint8 strip with the five pads side by side."""
    rows, cols = builtin_layout().grid
    norm = np.linalg.norm(frame, axis=-1).reshape(len(FINGERS), rows, cols)
    cell = max(1, height // rows)
    pads = []
    for f in range(len(FINGERS)):
        img = _colormap(norm[f] / max_force)
        img = np.repeat(np.repeat(img, cell, 0), cell, 1)
        pad = np.full((height, img.shape[1] + 4, 3), 40, np.uint8)
        pad[: img.shape[0], 2: 2 + img.shape[1]] = img
        pads.append(pad)
    return np.concatenate(pads, 1)


def views_row(images: dict[str, np.ndarray]) -> np.ndarray:
    """The three views side by side, in ``VIEWS`` order."""
    return np.concatenate([images[v] for v in VIEWS], 1)


def score_strip(scores: list[float], width: int, height: int = 24) -> np.ndarray:
    """Score over time as a curve on a dark strip: x = time so far, y = credit in [0, 1]."""
    strip = np.full((height, width, 3), 25, np.uint8)
    strip[[0, -1]] = 70
    if scores:
        xs = np.linspace(0, width - 1, len(scores)).astype(int)
        ys = (height - 2 - np.asarray(scores) * (height - 4)).astype(int).clip(1, height - 2)
        strip[ys, xs] = (90, 220, 120)
        strip[1:-1, xs[-1]] = (90, 220, 120) if scores[-1] >= 1.0 else (220, 200, 90)
    return strip


def pad_to_width(img: np.ndarray, width: int) -> np.ndarray:
    if img.shape[1] >= width:
        return img[:, :width]
    out = np.full((img.shape[0], width, 3), 25, np.uint8)
    out[:, : img.shape[1]] = img
    return out
