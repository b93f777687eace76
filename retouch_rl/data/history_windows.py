"""ViTacFormer's training windows: 16-frame histories ending at ``t`` and what follows ``t``.

For an episode of ``T`` frames and a chunk start ``0 <= t < T`` (``history_frames``):

- histories of proprio and touch, frames ``t-15 .. t``; before the episode start the first frame
  repeats, as ReTouch's tactile window does (``windows.py``);
- the action chunk ``A[t:t+16]``: past the episode end the last action repeats and
  ``Keys.ACTION_MASK`` is False there;
- the future touch ``t+1 .. t+16``, clamped and masked the same way (``ViTacKeys.FUTURE_TOUCH_MASK``);
- images and task id at ``t``.

The touch signal is ``tactile_features`` over the whole episode, so a history's first frame keeps
its real difference to the frame before it, as a deployment that carries the signal frame by
frame sees it; only the episode's own first frame has a zero difference. Each episode's signal
``(T, 30)`` is computed once and kept (30 floats a frame). Windows are drawn by the project's
``WindowSampler`` (``batch``), so every start is equally likely and batch ``k`` is a pure function
of the seed.
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDict

from ..baseline_signals import HISTORY_FRAMES, ViTacKeys, tactile_features, touch_dim
from ..schema import HORIZON, STATE_DIM, STD_FLOOR, Keys
from .dataset import DemoDataset
from .format import image_field
from .window_sampler import WindowSampler

_HIST = np.arange(HISTORY_FRAMES) - (HISTORY_FRAMES - 1)  # -15 .. 0
_FUT = np.arange(HORIZON)  # 0 .. 15
FRAMES_PER_READ = 256  # tactile frames summed at a time when an episode's signal is computed


def history_frames(t: int, length: int) -> dict[str, np.ndarray]:
    """Stored frame indices of the window at ``t`` in an episode of ``length`` frames: ``history``
    (16,), ``chunk`` (16,) with ``chunk_mask``, ``future`` (16,) with ``future_mask`` (bool)."""
    if not 0 <= t < length:
        raise ValueError(f"chunk start: expected 0 <= t < {length}, got {t}")
    last = length - 1
    chunk, future = t + _FUT, t + 1 + _FUT
    return {
        "history": np.clip(t + _HIST, 0, last),
        "chunk": np.minimum(chunk, last),
        "chunk_mask": chunk <= last,
        "future": np.minimum(future, last),
        "future_mask": future <= last,
    }


class HistoryWindows:
    """Reads ViTacFormer windows from a ``DemoDataset``; keeps each episode's touch signal."""

    def __init__(self, dataset: DemoDataset) -> None:
        self.dataset = dataset
        self.touch_dim = touch_dim(dataset.layout.num_fingers)
        self._touch: dict[int, np.ndarray] = {}

    def touch(self, episode: int) -> np.ndarray:
        """``(T, 6F)`` float32 ``tactile_features`` of episode ``episode``'s whole tactile stream."""
        if episode not in self._touch:
            frames = self.dataset.arrays(episode)["tactile"]
            # float64 sums, so the signal does not depend on the summation order; summing first
            # and differencing the sums is tactile_features on (T, F, 1, 3).
            force = [np.asarray(frames[lo:lo + FRAMES_PER_READ], dtype=np.float64).sum(-2)
                     for lo in range(0, frames.shape[0], FRAMES_PER_READ)]
            signal = tactile_features(torch.from_numpy(np.concatenate(force)[:, :, None]))
            self._touch[episode] = signal.numpy().astype(np.float32)
        return self._touch[episode]

    def read(self, episodes: Sequence[int], starts: Sequence[int]) -> TensorDict:
        """The windows ``(episodes[i], starts[i])`` as a TensorDict with batch size ``[B]``."""
        b, (h, w, _) = len(episodes), self.dataset.meta.image_shape
        out = {
            ViTacKeys.PROPRIO_HISTORY: np.empty((b, HISTORY_FRAMES, STATE_DIM), np.float32),
            ViTacKeys.TOUCH_HISTORY: np.empty((b, HISTORY_FRAMES, self.touch_dim), np.float32),
            ViTacKeys.FUTURE_TOUCH: np.empty((b, HORIZON, self.touch_dim), np.float32),
            ViTacKeys.FUTURE_TOUCH_MASK: np.empty((b, HORIZON), bool),
            Keys.ACTION_CHUNK: np.empty((b, HORIZON, STATE_DIM), np.float32),
            Keys.ACTION_MASK: np.empty((b, HORIZON), bool),
            Keys.PROPRIO: np.empty((b, STATE_DIM), np.float32),
        }
        images = {v: np.empty((b, h, w, 3), np.uint8) for v in self.dataset.meta.views}
        task_ids = np.empty(b, np.int64)
        for i, (e, t) in enumerate(zip(episodes, starts)):
            ep = self.dataset.episodes[int(e)]
            maps, touch, idx = self.dataset.arrays(ep.index), self.touch(ep.index), history_frames(int(t), ep.length)
            np.take(maps["proprio"], idx["history"], axis=0, out=out[ViTacKeys.PROPRIO_HISTORY][i])
            out[ViTacKeys.TOUCH_HISTORY][i] = touch[idx["history"]]
            out[ViTacKeys.FUTURE_TOUCH][i] = touch[idx["future"]]
            out[ViTacKeys.FUTURE_TOUCH_MASK][i] = idx["future_mask"]
            np.take(maps["action"], idx["chunk"], axis=0, out=out[Keys.ACTION_CHUNK][i])
            out[Keys.ACTION_MASK][i] = idx["chunk_mask"]
            out[Keys.PROPRIO][i] = maps["proprio"][t]
            for v in self.dataset.meta.views:
                images[v][i] = maps[image_field(v)][t]
            task_ids[i] = ep.task_id
        return window_batch(out, images, task_ids, episodes, starts)

    def batch(self, sampler: WindowSampler, k: int) -> TensorDict:
        """Batch ``k`` of ``sampler`` (built on this dataset's ``WindowIndex``)."""
        return self.read(*sampler.index.locate(sampler.batch(k)))


def touch_stats(windows: HistoryWindows, split: str = "train") -> dict[str, torch.Tensor]:
    """``touch_mean``/``touch_std`` ``(6F,)`` over every frame of ``split``'s episodes, for
    ``ViTacFormerPolicy.set_normalization`` (the dataset's ``stats.json`` has no such entry)."""
    ids = windows.dataset.split.ids(split)
    if not ids:
        raise ValueError(f"split: the {split!r} split is empty; touch statistics need its episodes")
    signal = np.concatenate([windows.touch(i) for i in ids]).astype(np.float64)
    return {"touch_mean": torch.tensor(signal.mean(0), dtype=torch.float32),
            "touch_std": torch.tensor(np.maximum(signal.std(0), STD_FLOOR), dtype=torch.float32)}


def window_batch(arrays: dict, images: dict, task_ids: np.ndarray, episodes: Sequence[int],
                 starts: Sequence[int]) -> TensorDict:
    """A ``(B,)`` TensorDict of filled window arrays, the views under ``Keys.IMAGES``, and where
    each window came from (``Keys.EPISODE``, ``Keys.STEP``)."""
    b = len(task_ids)
    return TensorDict(
        {
            **{k: torch.from_numpy(x) for k, x in arrays.items()},
            Keys.IMAGES: TensorDict({v: torch.from_numpy(x) for v, x in images.items()}, batch_size=[b]),
            Keys.TASK_ID: torch.from_numpy(task_ids),
            Keys.EPISODE: torch.as_tensor(np.asarray(episodes, dtype=np.int64)),
            Keys.STEP: torch.as_tensor(np.asarray(starts, dtype=np.int64)),
        },
        batch_size=[b],
    )
