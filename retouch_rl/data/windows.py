"""One training window per chunk start ``t``: which stored frames it reads, and the batch read.

For an episode of length ``T`` and a chunk start ``0 <= t < T`` [SPEC 1, 5]:

- tactile window ``T_t``: frames ``t-9 .. t``; before the episode start the first frame repeats;
- action chunk ``A[t:t+16]`` and future tactile ``tau[t:t+16]``: past the episode end the last
  action/frame repeats and ``action_mask`` is False there, so the losses can ignore padding;
- offset windows ``T_{t+o}`` for ``o`` in ``REFINE_OFFSETS``: frames ``t+o-9 .. t+o``, clamped to
  ``[0, T-1]`` at both ends like the above;
- images, proprio, instruction and task id at ``t``.

All frame indices of a window are computed first (``window_frames``), then read from the
episode's memmaps with ``np.take`` straight into preallocated batch buffers.
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDict

from ..schema import HISTORY, HORIZON, REFINE_OFFSETS, STATE_DIM, Keys, tactile_frame
from .dataset import DemoDataset
from .format import image_field

_HIST = np.arange(HISTORY) - (HISTORY - 1)  # -9 .. 0
_FUT = np.arange(HORIZON)  # 0 .. 15
_OFFS = (np.asarray(REFINE_OFFSETS)[:, None] + _HIST[None, :])  # (3, 10)


def window_frames(t: int, length: int) -> dict[str, np.ndarray]:
    """Stored frame indices of the window starting at ``t`` in an episode of ``length`` frames.

    Returns ``history`` (10,), ``future`` (16,), ``offsets`` (3, 10) and ``mask`` (16,) bool.
    """
    if not 0 <= t < length:
        raise ValueError(f"chunk start: expected 0 <= t < {length}, got {t}")
    last = length - 1
    fut = t + _FUT
    return {
        "history": np.clip(t + _HIST, 0, last),
        "future": np.minimum(fut, last),
        "offsets": np.clip(t + _OFFS, 0, last),
        "mask": fut <= last,
    }


def read_windows(dataset: DemoDataset, episodes: Sequence[int], starts: Sequence[int]) -> TensorDict:
    """The batch of windows ``(episodes[i], starts[i])`` as a TensorDict with batch size ``[B]``."""
    b = len(episodes)
    h, w, _ = dataset.meta.image_shape
    frame = tactile_frame(dataset.layout)  # the dataset's hand, checked against its files when opened
    n_off = len(REFINE_OFFSETS)
    out = {
        Keys.TACTILE_WINDOW: torch.empty(b, HISTORY, *frame),
        Keys.FUTURE_TACTILE: torch.empty(b, HORIZON, *frame),
        Keys.OFFSET_TACTILE_WINDOWS: torch.empty(b, n_off, HISTORY, *frame),
        Keys.ACTION_CHUNK: torch.empty(b, HORIZON, STATE_DIM),
        Keys.ACTION_MASK: torch.empty(b, HORIZON, dtype=torch.bool),
        Keys.PROPRIO: torch.empty(b, STATE_DIM),
    }
    images = {v: torch.empty(b, h, w, 3, dtype=torch.uint8) for v in dataset.meta.views}
    np_out = {k: v.numpy() for k, v in out.items()}
    np_img = {v: x.numpy() for v, x in images.items()}
    offsets_flat = np_out[Keys.OFFSET_TACTILE_WINDOWS].reshape(b, n_off * HISTORY, *frame)
    task_ids = np.empty(b, dtype=np.int64)
    instructions = []
    for i, (e, t) in enumerate(zip(episodes, starts)):
        ep = dataset.episodes[int(e)]
        maps = dataset.arrays(ep.index)
        idx = window_frames(int(t), ep.length)
        np.take(maps["tactile"], idx["history"], axis=0, out=np_out[Keys.TACTILE_WINDOW][i])
        np.take(maps["tactile"], idx["future"], axis=0, out=np_out[Keys.FUTURE_TACTILE][i])
        np.take(maps["tactile"], idx["offsets"].reshape(-1), axis=0, out=offsets_flat[i])
        np.take(maps["action"], idx["future"], axis=0, out=np_out[Keys.ACTION_CHUNK][i])
        np_out[Keys.ACTION_MASK][i] = idx["mask"]
        np_out[Keys.PROPRIO][i] = maps["proprio"][t]
        for v in dataset.meta.views:
            np_img[v][i] = maps[image_field(v)][t]
        task_ids[i] = ep.task_id
        instructions.append(dataset.meta.instruction(ep.task))
    return TensorDict(
        {
            **out,
            Keys.IMAGES: TensorDict(images, batch_size=[b]),
            Keys.TASK_ID: torch.from_numpy(task_ids),
            Keys.INSTRUCTION: instructions,
            Keys.EPISODE: torch.as_tensor(np.asarray(episodes, dtype=np.int64)),
            Keys.STEP: torch.as_tensor(np.asarray(starts, dtype=np.int64)),
        },
        batch_size=[b],
    )
