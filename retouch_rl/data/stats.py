"""Normalization statistics of the train split [SPEC 2, 4].

- taxels: per force axis mean/std ``(3,)`` over every taxel of every finger and frame (TPE input);
- actions and proprio: per dimension mean/std ``(18,)`` (flow matching works on normalized chunks).

Computed once by streaming the memory-mapped episodes in float64 (the dataset is never loaded
whole) and cached in ``stats.json`` together with the ``split_id`` they belong to. Test-split
episodes never contribute.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

import numpy as np
import torch

STD_FLOOR = 1e-6  # a constant dimension (e.g. a joint the expert never moves) must not divide by 0
CHUNK_STEPS = 256  # frames read at a time while streaming
NAMES = ("taxel", "action", "proprio")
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
    taxel, action, proprio = _Moments(3), _Moments(18), _Moments(18)
    frames = 0
    for ep in episodes:
        length = ep["action"].shape[0]
        frames += length
        for lo in range(0, length, CHUNK_STEPS):
            hi = min(lo + CHUNK_STEPS, length)
            taxel.add(np.asarray(ep["tactile"][lo:hi]).reshape(-1, 3))
            action.add(np.asarray(ep["action"][lo:hi]))
            proprio.add(np.asarray(ep["proprio"][lo:hi]))
    if frames == 0:
        raise ValueError("stats: the train split has no frames; cannot compute normalization statistics")
    tm, ts = taxel.mean_std()
    am, as_ = action.mean_std()
    pm, ps = proprio.mean_std()
    return DatasetStats(tm, ts, am, as_, pm, ps, num_frames=frames, split_id=split_id)
