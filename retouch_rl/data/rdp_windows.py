"""RDP's training windows and the pooled tactile frames its PCA is fitted on; raw data only.

For an episode of ``T`` frames and a chunk start ``0 <= t < T``:

- the observation at ``t`` (the slow level's input): images, task id, ``Keys.PROPRIO`` and the raw
  ``Keys.TACTILE`` frame ``(F, N, 3)``;
- the action chunk ``A[t:t+16]`` with ``Keys.ACTION_MASK`` (past the episode end the last action
  repeats and the mask is False), as ``history_windows.history_frames`` gives it;
- ``RDPKeys.TACTILE_CHUNK`` ``(16, F, N, 3)``: the raw tactile frames ``t .. t+15`` (clamped the
  same way), the touch the AT's decoder reads at each step of the chunk.

The model computes every feature: the policy's PCA embeds the frames (``RDPPolicy.tokenizer_pass``),
``modules/tactile_pca.fit_tactile_pca`` fits it on ``tactile_frames`` (every frame of the training
split, all tasks pooled [App. B], streamed) and ``objectives/rdp_loss.latent_stats`` reads the AT's
latents of ``RDPWindows.action_chunk_batches``. A batch of 32 windows holds 32 x 16 x F x N x 3
float32 taxels (3.7 MB for five fingers of 120), so the frames are read per batch, not cached.
"""
from __future__ import annotations

from collections.abc import Iterator, Sequence

import numpy as np
import torch
from tensordict import TensorDict

from ..baseline_signals import RDPKeys
from ..schema import HORIZON, STATE_DIM, Keys
from .dataset import DemoDataset
from .format import image_field
from .history_windows import history_frames, window_batch
from .window_sampler import WindowIndex, WindowSampler

FRAMES_PER_READ = 256  # tactile frames read from an episode at a time


def tactile_frames(dataset: DemoDataset, split: str = "train", batch: int = FRAMES_PER_READ) -> Iterator[torch.Tensor]:
    """Every tactile frame of ``split``'s episodes (all tasks pooled), as float32 ``(n, F, N, 3)``
    batches of at most ``batch`` frames from one episode each, for ``fit_tactile_pca``."""
    ids = _split_ids(dataset, split, "the tactile PCA is fitted on its episodes")
    if batch < 1:
        raise ValueError(f"batch: expected frames per batch >= 1, got {batch}")
    return _episode_frames(dataset, ids, batch)


def _split_ids(dataset: DemoDataset, split: str, why: str) -> list[int]:
    ids = dataset.split.ids(split)
    if not ids:
        raise ValueError(f"split: the {split!r} split is empty; {why}")
    return list(ids)


def _episode_frames(dataset: DemoDataset, ids: Sequence[int], batch: int) -> Iterator[torch.Tensor]:
    for i in ids:
        frames = dataset.arrays(i)["tactile"]
        for lo in range(0, frames.shape[0], batch):
            yield torch.from_numpy(np.array(frames[lo:lo + batch], dtype=np.float32))


class RDPWindows:
    """Reads RDP windows from a ``DemoDataset``."""

    def __init__(self, dataset: DemoDataset) -> None:
        self.dataset = dataset

    def read(self, episodes: Sequence[int], starts: Sequence[int]) -> TensorDict:
        """The windows ``(episodes[i], starts[i])`` as a TensorDict with batch size ``[B]``."""
        b, (h, w, _) = len(episodes), self.dataset.meta.image_shape
        f, n = self.dataset.layout.num_fingers, self.dataset.layout.taxels_per_finger
        out = {
            Keys.PROPRIO: np.empty((b, STATE_DIM), np.float32),
            Keys.TACTILE: np.empty((b, f, n, 3), np.float32),
            Keys.ACTION_CHUNK: np.empty((b, HORIZON, STATE_DIM), np.float32),
            Keys.ACTION_MASK: np.empty((b, HORIZON), bool),
            RDPKeys.TACTILE_CHUNK: np.empty((b, HORIZON, f, n, 3), np.float32),
        }
        images = {v: np.empty((b, h, w, 3), np.uint8) for v in self.dataset.meta.views}
        task_ids = np.empty(b, np.int64)
        for i, (e, t) in enumerate(zip(episodes, starts)):
            ep = self.dataset.episodes[int(e)]
            maps, idx = self.dataset.arrays(ep.index), history_frames(int(t), ep.length)
            out[Keys.PROPRIO][i] = maps["proprio"][t]
            out[Keys.TACTILE][i] = maps["tactile"][t]
            np.take(maps["action"], idx["chunk"], axis=0, out=out[Keys.ACTION_CHUNK][i])
            out[Keys.ACTION_MASK][i] = idx["chunk_mask"]
            out[RDPKeys.TACTILE_CHUNK][i] = maps["tactile"][idx["chunk"]]
            for v in self.dataset.meta.views:
                images[v][i] = maps[image_field(v)][t]
            task_ids[i] = ep.task_id
        return window_batch(out, images, task_ids, episodes, starts)

    def action_chunks(self, episodes: Sequence[int], starts: Sequence[int]) -> torch.Tensor:
        """Only the windows' action chunks ``(B, 16, 18)`` (no images read)."""
        out = np.empty((len(episodes), HORIZON, STATE_DIM), np.float32)
        for i, (e, t) in enumerate(zip(episodes, starts)):
            ep = self.dataset.episodes[int(e)]
            np.take(self.dataset.arrays(ep.index)["action"], history_frames(int(t), ep.length)["chunk"], axis=0,
                    out=out[i])
        return torch.from_numpy(out)

    def batch(self, sampler: WindowSampler, k: int) -> TensorDict:
        """Batch ``k`` of ``sampler`` (built on this dataset's ``WindowIndex``)."""
        return self.read(*sampler.index.locate(sampler.batch(k)))

    def action_chunk_batches(self, split: str = "train", batch_size: int = 256,
                             tasks: Sequence[str] | None = None) -> Iterator[torch.Tensor]:
        """The action chunks ``(B, 16, 18)`` of every window of ``split`` (of the episodes of
        ``tasks``; None: all), ``batch_size`` at a time, for ``objectives/rdp_loss.latent_stats``."""
        ids = _split_ids(self.dataset, split, "latent statistics need its episodes")
        if tasks is not None:
            ids = [i for i in ids if self.dataset.episodes[i].task in tasks]
            if not ids:
                raise ValueError(f"tasks: {list(tasks)} have no episode in the {split!r} split of {self.dataset.root}")
        if batch_size < 1:
            raise ValueError(f"batch_size: expected windows per batch >= 1, got {batch_size}")
        return self._chunk_batches(WindowIndex.build(self.dataset, ids), batch_size)

    def _chunk_batches(self, index: WindowIndex, batch_size: int) -> Iterator[torch.Tensor]:
        for lo in range(0, len(index), batch_size):
            yield self.action_chunks(*index.locate(np.arange(lo, min(lo + batch_size, len(index)))))
