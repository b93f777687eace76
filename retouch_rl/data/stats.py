"""Normalization statistics of the train split [SPEC 2, 4].

- taxels: per force axis mean/std ``(3,)`` over every taxel of every finger and frame (TPE input);
- actions and proprio: per dimension mean/std ``(18,)`` (flow matching works on normalized chunks);
- action deltas: per dimension mean/std ``(18,)`` of ``action[t + j] - proprio[t]`` over the chunk
  steps ``j < 16`` (the ``actions=delta`` chunk representation, relative to the chunk-start state).

Computed once by streaming the memory-mapped episodes in float64 (the dataset is never loaded
whole) and cached in ``stats.json`` together with the ``split_id`` they belong to. Test-split
episodes never contribute.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

import numpy as np
import torch

from retouch_rl.schema import HORIZON

STD_FLOOR = 1e-6  # a constant dimension (e.g. a joint the expert never moves) must not divide by 0
CHUNK_STEPS = 256  # frames read at a time while streaming
NAMES = ("taxel", "action", "proprio", "action_delta")
STAT_KEYS = tuple(f"{n}_{s}" for n in NAMES for s in ("mean", "std"))


@dataclass(frozen=True)
class DatasetStats:
    """Mean/std per normalized quantity; also indexable as ``stats["action_mean"]``."""

    taxel_mean: torch.Tensor  # (3,)
    taxel_std: torch.Tensor  # (3,)
    action_mean: torch.Tensor  # (18,)
    action_std: torch.Tensor  # (18,)
    proprio_mean: torch.Tensor  # (18,)
    proprio_std: torch.Tensor  # (18,)
    action_delta_mean: torch.Tensor  # (18,)
    action_delta_std: torch.Tensor  # (18,)
    num_frames: int
    split_id: str

    def keys(self) -> list[str]:
        return list(STAT_KEYS)

    def __getitem__(self, key: str) -> torch.Tensor:
        if key not in self.keys():
            raise KeyError(f"stats: unknown entry {key!r}; entries are {self.keys()}")
        return getattr(self, key)

    def to_dict(self) -> dict:
        d = {k: [float(v) for v in self[k]] for k in self.keys()}
        return {**d, "num_frames": self.num_frames, "split_id": self.split_id}

    @classmethod
    def from_dict(cls, d: dict) -> "DatasetStats":
        missing = [k for k in (*STAT_KEYS, "num_frames", "split_id") if k not in d]
        if missing:
            raise KeyError(f"statistics: missing entries {missing}")
        tensors = {k: torch.tensor(d[k], dtype=torch.float32) for k in STAT_KEYS}
        return cls(**tensors, num_frames=int(d["num_frames"]), split_id=str(d["split_id"]))


class _Moments:
    """Running float64 sum and sum of squares over rows of a (N, D) stream."""

    def __init__(self, dim: int) -> None:
        self.n = 0
        self.s = np.zeros(dim)
        self.ss = np.zeros(dim)

    def add(self, x: np.ndarray) -> None:
        x = x.astype(np.float64, copy=False)
        self.n += x.shape[0]
        self.s += x.sum(0)
        self.ss += np.square(x).sum(0)

    def mean_std(self) -> tuple[torch.Tensor, torch.Tensor]:
        mean = self.s / max(self.n, 1)
        var = np.maximum(self.ss / max(self.n, 1) - mean**2, 0.0)
        std = np.maximum(np.sqrt(var), STD_FLOOR)
        return torch.tensor(mean, dtype=torch.float32), torch.tensor(std, dtype=torch.float32)


def compute_stats(episodes: Iterable[dict[str, np.ndarray]], split_id: str) -> DatasetStats:
    """Stream ``{"tactile": (T,5,120,3), "action": (T,18), "proprio": (T,18)}`` arrays of the
    train episodes into their statistics."""
    taxel, action, proprio, delta = _Moments(3), _Moments(18), _Moments(18), _Moments(18)
    frames = 0
    for ep in episodes:
        length = ep["action"].shape[0]
        frames += length
        for lo in range(0, length, CHUNK_STEPS):
            hi = min(lo + CHUNK_STEPS, length)
            taxel.add(np.asarray(ep["tactile"][lo:hi]).reshape(-1, 3))
            action.add(np.asarray(ep["action"][lo:hi]))
            proprio.add(np.asarray(ep["proprio"][lo:hi]))
        add_deltas(delta, np.asarray(ep["action"]), np.asarray(ep["proprio"]))
    if frames == 0:
        raise ValueError("stats: the train split has no frames; cannot compute normalization statistics")
    moments = [m.mean_std() for m in (taxel, action, proprio, delta)]
    return DatasetStats(*(t for pair in moments for t in pair), num_frames=frames, split_id=split_id)


def add_deltas(moments: _Moments, action: np.ndarray, proprio: np.ndarray) -> None:
    """Add ``action[t + j] - proprio[t]`` for every chunk step ``j < HORIZON`` inside the episode
    (a chunk's padding past the end holds the last action, which these steps already cover)."""
    for j in range(min(HORIZON, action.shape[0])):
        moments.add(action[j:].astype(np.float64) - proprio[: action.shape[0] - j])
