"""Stage-1 examples: two history and two future tactile frames per sampled window [SPEC 2].

A sampled window (episode, chunk start ``t``) comes from the data pipeline's ``WindowSampler``
(every chunk start reachable, task weighting, disjoint DDP shards). Its 10 observed frames
``t-9..t`` (the start padded by repeating the first frame) and its 16 future frames ``t..t+15``
(only those inside the episode) are the candidates; two of each are drawn. Only the tactile
memmap is read, so stage 1 never decodes images. Batch ``k`` is a pure function of
``(seed, rank, k)``, so a resume needs only the batch counter.

Output batch: ``Keys.TACTILE`` ``(B, 4, F, N, 3)`` (the dataset layout's frame, ``(5, 120, 3)`` for the
built-in hand): history, history, future, future.
"""
from __future__ import annotations

from collections.abc import Iterator, Mapping

import numpy as np
import torch
from tensordict import TensorDict

from retouch_rl.data.dataset import DemoDataset
from retouch_rl.data.window_sampler import WindowIndex, WindowSampler
from retouch_rl.schema import HISTORY, HORIZON, Keys, tactile_frame


class TPEFrameLoader:
    def __init__(self, dataset: DemoDataset, split: str = "train", *, batch_size: int = 32, seed: int = 0,
                 history_frames: int = 2, future_frames: int = 2, task_weights: Mapping[str, float] | None = None,
                 mode: str = "random", rank: int = 0, world_size: int = 1):
        ids = dataset.split.ids(split)
        if not ids:
            raise ValueError(f"{dataset.root}: the {split!r} split is empty ({len(dataset)} episodes)")
        if history_frames < 0 or future_frames < 0 or history_frames + future_frames == 0:
            raise ValueError(f"frames: expected history/future counts >= 0 with a positive sum, got "
                             f"{history_frames}, {future_frames}")
        self.dataset, self.seed, self.rank = dataset, seed, rank
        self.history_frames, self.future_frames = history_frames, future_frames
        self.sampler = WindowSampler(WindowIndex.build(dataset, ids), batch_size=batch_size, seed=seed,
                                     task_weights=task_weights, mode=mode, shuffle=mode == "random",
                                     rank=rank, world_size=world_size)

    @property
    def frames_per_example(self) -> int:
        return self.history_frames + self.future_frames

    def frame_indices(self, k: int, episodes: np.ndarray, starts: np.ndarray) -> np.ndarray:
        """``(B, history + future)`` stored frame numbers: uniform over each window's 10 observed
        frames (clamped at the episode start, as the window pads) and its in-episode future frames."""
        rng = np.random.default_rng([self.seed, k, self.rank, 2])
        b = len(episodes)
        lengths = np.asarray([self.dataset.episodes[int(e)].length for e in episodes])
        history = np.maximum(starts[:, None] + rng.integers(1 - HISTORY, 1, size=(b, self.history_frames)), 0)
        in_episode = np.minimum(HORIZON, lengths - starts)[:, None]  # future frames t..t+n-1 exist
        future = starts[:, None] + (rng.random((b, self.future_frames)) * in_episode).astype(np.int64)
        return np.concatenate([history, future], axis=1)

    def get_batch(self, k: int) -> TensorDict:
        episodes, starts = self.sampler.index.locate(self.sampler.batch(k))
        frames = np.empty((len(episodes), self.frames_per_example, *tactile_frame(self.dataset.layout)), dtype=np.float32)
        for i, (e, picks) in enumerate(zip(episodes, self.frame_indices(k, np.asarray(episodes), np.asarray(starts)))):
            np.take(self.dataset.arrays(int(e))["tactile"], picks, axis=0, out=frames[i])
        x = torch.from_numpy(frames)
        if not np.isfinite(frames.sum(dtype=np.float64)):  # exact for float32 input; locate only on failure
            e = int(episodes[int((~torch.isfinite(x.flatten(1)).all(1)).nonzero()[0])])
            raise ValueError(f"{self.dataset.episodes[e].path}: NaN/inf in stored tactile of episode {e}")
        return TensorDict({Keys.TACTILE: x, Keys.EPISODE: torch.as_tensor(episodes)}, batch_size=[len(episodes)])

    def batches(self, start: int = 0) -> Iterator[TensorDict]:
        k = int(start)
        while True:
            yield self.get_batch(k)
            k += 1
