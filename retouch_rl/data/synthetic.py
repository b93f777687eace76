"""A small generated dataset, written through the same ``EpisodeWriter`` as real collections.

For tests and benchmarks of everything downstream of the data (sampler, stats, training
recipes) without running the simulator. The signals are shaped like the real ones: joint targets
follow a smooth random walk that proprio tracks with a lag; the fingertip pads see no force until
a per-episode contact onset, then a pressed blob whose force grows and drifts; images are a
coloured gradient with noise. Same seed -> the same bytes.
"""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from ..layout import TactileLayout, builtin_layout
from ..schema import STATE_DIM, VIEWS, tactile_frame
from .dataset import DemoDataset, finalize_dataset
from .episode_writer import EpisodeWriter
from .split import PAPER_TEST_FRACTION

SYNTHETIC_TASKS = ("PipettePress", "BottleGrasp", "CobGrasp")


def synthetic_episode(rng: np.random.Generator, length: int, image_size: int, views: Sequence[str] = VIEWS,
                      layout: TactileLayout | None = None) -> dict[str, torch.Tensor]:
    """One episode's per-step arrays (``tactile`` ``(T, *tactile_frame(layout))``, ``proprio``, ``action``,
    ``score``, images); ``layout`` is the hand (default: the built-in one)."""
    layout = layout or builtin_layout()
    action = np.cumsum(rng.normal(0, 0.02, (length, STATE_DIM)), 0) + rng.normal(0, 0.3, STATE_DIM)
    proprio = np.concatenate([action[:1], action[:-1]], 0) + rng.normal(0, 1e-3, (length, STATE_DIM))
    f, n, _ = tactile_frame(layout)
    side = layout.grid[1]  # taxel grid columns; rows = n // side
    rows, cols = np.divmod(np.arange(n), side)
    onset = int(rng.integers(0, max(length, 1)))
    tactile = rng.normal(0, 0.01, (length, f, n, 3))
    centre = rng.uniform([2, 2], [n // side - 3, side - 3], (f, 2))
    for t in range(onset, length):
        grow = min(1.0, (t - onset + 1) / 8.0) * rng.uniform(1.5, 3.0)
        centre += rng.normal(0, 0.1, centre.shape)
        d2 = (rows[None] - centre[:, :1]) ** 2 + (cols[None] - centre[:, 1:]) ** 2  # (F, N)
        blob = grow * np.exp(-d2 / 4.0)
        tactile[t, :, :, 2] += blob
        tactile[t, :, :, :2] += blob[..., None] * rng.normal(0, 0.2, (f, 1, 2))
    score = np.clip(np.linspace(0, 1, length), 0, 1)
    ramp = np.linspace(0, 255, image_size)
    steps = {
        "tactile": torch.tensor(tactile, dtype=torch.float32),
        "proprio": torch.tensor(proprio, dtype=torch.float32),
        "action": torch.tensor(action, dtype=torch.float32),
        "score": torch.tensor(score, dtype=torch.float32),
    }
    for k, v in enumerate(views):
        base = np.stack([ramp[None, :].repeat(image_size, 0), ramp[:, None].repeat(image_size, 1), np.full((image_size,) * 2, 40.0 * k)], -1)
        noise = rng.integers(0, 30, (length, image_size, image_size, 3))
        steps[f"images/{v}"] = torch.tensor(np.clip(base[None] + noise, 0, 255), dtype=torch.uint8)
    return steps


def write_synthetic_dataset(
    root: str | Path,
    *,
    num_episodes: int = 9,
    tasks: Sequence[str] = SYNTHETIC_TASKS,
    min_length: int = 4,
    max_length: int = 40,
    image_size: int = 16,
    views: Sequence[str] = VIEWS,
    seed: int = 0,
    test_fraction: float = PAPER_TEST_FRACTION,
    control_dt: float = 0.02,
    layout: TactileLayout | None = None,
) -> DemoDataset:
    """Write ``num_episodes`` generated episodes (tasks round-robin) into ``root`` and finalize
    its split and statistics; returns the opened dataset. ``layout``: the recorded hand (default built-in)."""
    layout = layout or builtin_layout()
    if min_length < 1 or max_length < min_length:
        raise ValueError(f"episode lengths: expected 1 <= min_length <= max_length, got {min_length}, {max_length}")
    writer = EpisodeWriter(
        root,
        tasks=tasks,
        control_dt=control_dt,
        views=views,
        image_shape=(image_size, image_size, 3),
        layout=layout,
        instructions={t: f"do the {t} task" for t in tasks},
    )
    rng = np.random.default_rng(seed)
    for i in range(writer.num_episodes(), num_episodes):
        length = int(rng.integers(min_length, max_length + 1))
        task = tasks[i % len(tasks)]
        writer.write(synthetic_episode(rng, length, image_size, views, layout), task=task, success=True, score=1.0, seed=seed)
    return finalize_dataset(root, test_fraction=test_fraction, seed=seed)
