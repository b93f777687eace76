"""Normalization statistics of the train split [SPEC 2, 4].

- taxels: per force axis mean/std ``(3,)`` over every taxel of every finger and frame (TPE input);
- actions and proprio: per dimension mean/std ``(18,)`` (flow matching works on normalized chunks);
- action deltas: per dimension mean/std ``(18,)`` of ``action[t + j] - proprio[t]`` over the chunk
  steps ``j < 16`` (the ``actions=delta`` chunk representation, relative to the chunk-start state).

Computed once by streaming the memory-mapped episodes in float64 (the dataset is never loaded
whole) and cached in ``stats.json`` together with the ``split_id`` they belong to. Test-split
episodes never contribute. A std is floored at ``STD_FLOOR`` when computed, so a stored std that
is zero, negative or not finite did not come from ``compute_stats``: reading it is an error, since
normalizing by it would blow the losses up silently.
"""
from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from retouch_rl.schema import HORIZON, STD_FLOOR

CHUNK_STEPS = 256  # frames read at a time while streaming
NAMES = ("taxel", "action", "proprio", "action_delta")
STAT_KEYS = tuple(f"{n}_{s}" for n in NAMES for s in ("mean", "std"))
STATS_FILE_KEYS = (*STAT_KEYS, "num_frames", "split_id")
STAT_DIMS = {"taxel": 3, "action": 18, "proprio": 18, "action_delta": 18}
# Entries added after the first version of stats.json: a cache without them is recomputed.
LATER_KEYS = ("action_delta_mean", "action_delta_std")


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
    def from_dict(cls, d: Mapping, path: str | Path = "stats.json") -> DatasetStats:
        """Statistics from their ``to_dict`` form; a missing entry, a wrong length, a non-finite
        mean or a std that is not > 0 is a ``ValueError`` naming ``path`` and the entry."""
        missing = [k for k in STATS_FILE_KEYS if k not in d]
        if missing:
            raise ValueError(f"{path}: statistics miss the entries {missing}; delete the file to have it recomputed")
        tensors = {k: _stat_vector(d[k], k, path) for k in STAT_KEYS}
        frames = d["num_frames"]
        if isinstance(frames, bool) or not isinstance(frames, int) or frames < 1:
            raise ValueError(f"{path}: num_frames: expected an integer >= 1, got {frames!r}")
        return cls(**tensors, num_frames=frames, split_id=str(d["split_id"]))


def is_older_cache(d: Mapping) -> bool:
    """A ``stats.json`` of the first version: all but the later entries, which it lacks."""
    return all(k not in d for k in LATER_KEYS) and all(k in d for k in STATS_FILE_KEYS if k not in LATER_KEYS)


def _stat_vector(value, key: str, path) -> torch.Tensor:
    dim = STAT_DIMS[key.rsplit("_", 1)[0]]
    try:
        x = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        x = None
    if x is None or x.shape != (dim,):
        raise ValueError(f"{path}: {key}: expected a list of {dim} numbers, got {value!r}"[:300])
    if not np.isfinite(x).all():
        raise ValueError(f"{path}: {key}: expected finite values, got {x.tolist()}")
    if key.endswith("_std") and (x <= 0).any():
        raise ValueError(f"{path}: {key}: expected every std > 0 (computed ones are floored at {STD_FLOOR}), "
                         f"got {x.tolist()}; a zero std would divide the normalized data by zero")
    return torch.tensor(x, dtype=torch.float32)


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
