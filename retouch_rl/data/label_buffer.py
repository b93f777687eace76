"""DAgger labels as training windows, in TorchRL replay buffers on disk, mixed with the demonstrations.

Every labelled step of a DAgger rollout (``Keys.LABELLED``: a chunk start of the learner's episode)
becomes one training window, in the keys ``windows.read_windows`` gives a demonstration window:

- observed at ``t``, from the learner's own episode: ``tactile_window`` (10, 5, 120, 3), ``proprio``
  (18,), ``images`` (H, W, 3) per view, ``task_id``;
- the label, from the expert's counterfactual chunk (``envs/counterfactual.py``): ``action_chunk``
  (16, 18), ``action_mask`` (16,) and ``future_tactile`` (16, 5, 120, 3);
- tags under ``dagger``: ``round``, ``beta``, ``expert_drove`` (who drove the chunk that started
  here) and ``executed_action`` (18,), the command the robot received at ``t``, apart from the label.

The offset windows ``T_{t+o}`` are not stored: frames ``t+o-9 .. t`` are the end of the observed
history and frames ``t+1 .. t+o`` the label's future, so ``offset_windows`` builds them when a batch
is read, as ``windows.py`` does for a demonstration.

One round's windows go into a ``TensorDictReplayBuffer`` over a ``LazyMemmapStorage`` in a
temporary folder; ``save_round`` seals it with ``labels.json`` (count, round, beta, digest) and
renames the folder into place, so a killed round leaves no half-written labels. ``load_round``
maps it back as a ``TensorStorage`` (JSON metadata only; nothing is unpickled).

``MixedBatches`` draws a training batch as a pure function of ``(seed, k)``: ``batch_size -
n_new`` demonstration windows (the demo loader's batch ``k``) and ``n_new`` label windows, a round
drawn with probability proportional to its windows times ``round_decay ** age`` (age 0: the newest
round), then a window uniformly within it.
"""
from __future__ import annotations

import os
import shutil
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer, TensorStorage

from retouch_rl.data import format as fmt
from retouch_rl.schema import HISTORY, REFINE_OFFSETS, Keys

LABELS_FILE = "labels.json"
STORAGE_DIR = "storage"
TAGS = "dagger"
LABEL_KEYS = (Keys.TACTILE_WINDOW, Keys.FUTURE_TACTILE, Keys.ACTION_CHUNK, Keys.ACTION_MASK, Keys.PROPRIO, Keys.TASK_ID)


def label_windows(batch: TensorDictBase, round_: int, beta: float, drove_key) -> TensorDict | None:
    """The training windows of the labelled steps of a collector ``batch`` (any shape), or None."""
    flat = batch.reshape(-1)
    steps = flat[flat.get(Keys.LABELLED)]
    n = steps.batch_size[0]
    if n == 0:
        return None
    return TensorDict({
        Keys.TACTILE_WINDOW: steps.get(Keys.TACTILE_WINDOW),
        Keys.FUTURE_TACTILE: steps.get(Keys.LABEL_TACTILE),
        Keys.ACTION_CHUNK: steps.get(Keys.LABEL_CHUNK),
        Keys.ACTION_MASK: steps.get(Keys.LABEL_MASK),
        Keys.PROPRIO: steps.get(Keys.PROPRIO),
        Keys.TASK_ID: steps.get(Keys.TASK_ID),
        Keys.IMAGES: steps.get(Keys.IMAGES).clone(),
        TAGS: {"round": torch.full((n,), int(round_)), "beta": torch.full((n,), float(beta)),
               "expert_drove": steps.get(drove_key).reshape(n), "executed_action": steps.get(Keys.ACTION)},
    }, batch_size=[n])


def offset_windows(history: torch.Tensor, future: torch.Tensor) -> torch.Tensor:
    """``(B, 3, 10, F, N, 3)`` windows ``T_{t+o}`` from the history ``(B, 10, ...)`` (frames t-9..t)
    and the future ``(B, 16, ...)`` (frames t..t+15), for ``o`` in ``REFINE_OFFSETS``."""
    frames = torch.cat([history, future[:, 1:]], 1)  # frames t-9 .. t+15
    return torch.stack([frames[:, o:o + HISTORY] for o in REFINE_OFFSETS], 1)


def new_buffer(folder: Path, capacity: int) -> TensorDictReplayBuffer:
    """An empty buffer whose memmaps live in ``folder/storage`` (a temporary folder of ``save_round``)."""
    return TensorDictReplayBuffer(storage=LazyMemmapStorage(int(capacity), scratch_dir=folder / STORAGE_DIR))


def save_round(buffer: TensorDictReplayBuffer, tmp: Path, final: Path, info: dict) -> Path:
    """Seal ``buffer`` (built by ``new_buffer(tmp, ...)``) with ``labels.json`` and move ``tmp`` to ``final``."""
    if len(buffer) == 0:
        raise ValueError(f"{final}: the round labelled no chunk start; roll out more episodes or longer ones")
    fmt.write_json_atomic(tmp / LABELS_FILE, {**info, "count": len(buffer)}, seal=True)
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    return final


def load_round(folder: Path) -> tuple[TensorDictReplayBuffer, dict]:
    """A sealed round's windows as a replay buffer, and its ``labels.json``."""
    info = fmt.read_json(folder / LABELS_FILE, "DAgger labels")
    try:
        stored = TensorDict.load_memmap(folder / STORAGE_DIR)
    except (OSError, ValueError, RuntimeError, KeyError) as err:
        raise ValueError(f"{folder / STORAGE_DIR}: cannot map the round's labels ({type(err).__name__}: {err})") from None
    count = int(info["count"])
    if stored.batch_size[0] < count or any(k not in stored.keys(True) for k in LABEL_KEYS):
        raise ValueError(f"{folder}: expected {count} windows with keys {list(LABEL_KEYS)}, the storage holds "
                         f"{stored.batch_size[0]} with {sorted(map(str, stored.keys()))}; the labels are damaged")
    return TensorDictReplayBuffer(storage=TensorStorage(stored[:count])), info


class MixedBatches:
    """Demonstration and label windows in one batch (module docstring); ``__call__(start)`` is
    ``Trainer.make_batches``."""

    def __init__(self, demos, rounds: Sequence[TensorDictReplayBuffer], *, n_new: int, round_decay: float,
                 seed: int, instructions: Sequence[str]) -> None:
        if not rounds or n_new < 1:
            raise ValueError(f"MixedBatches: expected >= 1 round and n_new >= 1, got {len(rounds)} rounds, n_new={n_new}")
        self.demos, self.rounds, self.n_new, self.seed = demos, list(rounds), int(n_new), int(seed)
        self.instructions = list(instructions)
        sizes = np.asarray([len(r) for r in self.rounds], dtype=np.float64)
        ages = np.arange(len(sizes))[::-1]  # the last round is the newest
        weights = sizes * float(round_decay) ** ages
        self.p = weights / weights.sum()

    def __call__(self, start: int = 0) -> Iterator[TensorDictBase]:
        k = int(start)
        while True:
            yield self.batch(k)
            k += 1

    def batch(self, k: int) -> TensorDictBase:
        demo = self.demos.get_batch(k)
        rng = np.random.default_rng([self.seed, k, 7])
        picks = rng.choice(len(self.rounds), size=self.n_new, p=self.p)
        parts = []
        for r in np.unique(picks):
            n = int((picks == r).sum())
            idx = torch.from_numpy(rng.integers(len(self.rounds[r]), size=n))
            parts.append(self.rounds[r][idx])
        new = self.as_windows(torch.cat(parts), demo)
        texts = _texts(demo.get(Keys.INSTRUCTION)) + [self.instructions[int(i)] for i in new.get(Keys.TASK_ID)]
        batch = torch.cat([demo.exclude(Keys.INSTRUCTION), new])
        batch.set(Keys.INSTRUCTION, texts)
        return batch

    def as_windows(self, new: TensorDictBase, like: TensorDictBase) -> TensorDict:
        """Label windows in the tensor keys of the demo batch ``like`` (the instruction is set by ``batch``)."""
        n = new.batch_size[0]
        out = {key: new.get(key) for key in LABEL_KEYS}
        out[Keys.OFFSET_TACTILE_WINDOWS] = offset_windows(new.get(Keys.TACTILE_WINDOW), new.get(Keys.FUTURE_TACTILE))
        out[Keys.IMAGES] = new.get(Keys.IMAGES).to_tensordict()
        out[Keys.EPISODE] = torch.full((n,), -1, dtype=torch.int64)  # not a dataset episode
        out[Keys.STEP] = torch.zeros(n, dtype=torch.int64)
        td = TensorDict(out, batch_size=[n])
        return td.select(*like.exclude(Keys.INSTRUCTION).keys(True, True))


def _texts(value) -> list[str]:
    """A batch's instruction entry (a list, or tensordict's non-tensor stack of one) as a list."""
    return list(value.tolist() if hasattr(value, "tolist") else value)
