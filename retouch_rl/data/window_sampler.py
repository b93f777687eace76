"""Sampling training windows from a ``DemoDataset`` split, and the batch loader recipes use.

Every chunk start ``t`` in ``[0, T)`` of every episode of the split is a window. Why not TorchRL's
``SliceSampler`` (0.14.1)? It does pad: ``strict_length=False, pad_output=True`` repeats the last
step and flags it in ``("collector", "mask")``, as ``action_mask`` does here. What it cannot give:

- every start: it pads only episodes shorter than the slice; in a longer one a slice starts only
  where it fits, so the last 15 starts are never drawn. ``span=(False, True)`` reaches them, but
  those slices then come back short (ragged), or padded down to slices with no real step at all;
- one window per draw: it draws an episode, then a start, so a short episode's windows are drawn
  more often than a long one's; here every window (or every window of a task) is equally likely;
- the window's shape: a window is not one contiguous slice. The tactile history ``t-9..t`` repeats
  the first frame before the start, the chunk ``t..t+15`` the last step after the end, the offset
  windows ``T_{t+o}`` are clamped at both ends, and the images are read at ``t`` only, where a
  25-frame slice would decode 25 frames of every view to use one (``windows.py``);
- a batch as a pure function of ``(seed, rank, k)``: a resumed run starts at batch ``k`` without
  replaying the draws before it, and DDP ranks take disjoint shards of one draw.

So batches are drawn here as flat window numbers and read straight from the episodes' memmaps.
Two modes:

- ``"random"`` (training): infinite; a batch first draws a task by ``task_weights`` (default:
  proportional to the task's windows, i.e. uniform over all windows), then a window uniformly
  within that task. Batch ``k`` is a pure function of ``(seed, k)``, so resuming only needs the
  batch counter (``state_dict``).
- ``"epoch"`` (evaluation): every window exactly once per epoch, shuffled by ``(seed, epoch)``
  or in order.

DDP: the global batch of ``batch_size * world_size`` windows is drawn once and rank ``r`` takes
its ``r``-th slice, so ranks see disjoint shards of the sampled windows.
"""
from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDict

from ..schema import Keys
from ..vla_keys import to_torchrl_vla
from . import format as fmt
from .augment import AugmentConfig, augment_images
from .dataset import DemoDataset
from .tactile_augment import TactileAugmentConfig, augment_tactile
from .windows import read_windows


@dataclass(frozen=True)
class WindowIndex:
    """All chunk starts of a set of episodes, flattened: window ``n`` -> (episode, t)."""

    episodes: np.ndarray  # (E,) episode ids
    lengths: np.ndarray  # (E,) frames per episode = windows per episode
    starts: np.ndarray  # (E + 1,) cumulative window counts
    tasks: np.ndarray  # (E,) task name per episode

    @classmethod
    def build(cls, dataset: DemoDataset, ids: Sequence[int]) -> WindowIndex:
        ids = np.asarray(sorted(ids), dtype=np.int64)
        lengths = np.asarray([dataset.episodes[i].length for i in ids], dtype=np.int64)
        tasks = np.asarray([dataset.episodes[i].task for i in ids], dtype=object)
        return cls(ids, lengths, np.concatenate([[0], np.cumsum(lengths)]), tasks)

    def __len__(self) -> int:
        return int(self.starts[-1])

    def locate(self, flat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flat window numbers -> (episode ids, chunk starts)."""
        pos = np.searchsorted(self.starts, flat, side="right") - 1
        return self.episodes[pos], flat - self.starts[pos]

    def task_windows(self, task: str) -> np.ndarray:
        """Flat window numbers of one task's episodes."""
        rows = np.flatnonzero(self.tasks == task)
        return np.concatenate([np.arange(self.starts[r], self.starts[r + 1]) for r in rows]) if len(rows) else np.zeros(0, np.int64)


class WindowSampler:
    """Flat window numbers for batch ``k`` of rank ``rank`` (see the module docstring)."""

    def __init__(
        self,
        index: WindowIndex,
        *,
        batch_size: int,
        seed: int = 0,
        task_weights: Mapping[str, float] | str | None = None,
        mode: str = "random",
        shuffle: bool = True,
        rank: int = 0,
        world_size: int = 1,
    ) -> None:
        if mode not in ("random", "epoch"):
            raise ValueError(f"mode: expected 'random' or 'epoch', got {mode!r}")
        if batch_size < 1:
            raise ValueError(f"batch_size: expected >= 1, got {batch_size}")
        if not 0 <= rank < world_size:
            raise ValueError(f"rank: expected 0 <= rank < world_size={world_size}, got {rank}")
        self.index, self.batch_size, self.seed, self.mode, self.shuffle = index, batch_size, seed, mode, shuffle
        self.rank, self.world_size = rank, world_size
        self.pools, self.weights = self._task_pools(task_weights)
        self.batches_per_epoch = len(self._epoch_order(0)) // batch_size if mode == "epoch" else None
        if mode == "epoch" and not self.batches_per_epoch:
            raise ValueError(
                f"batch_size: {batch_size} x world_size {world_size} exceeds the {len(self._epoch_order(0)) * world_size} windows of the split"
            )

    def _task_pools(self, task_weights) -> tuple[list[np.ndarray], np.ndarray]:
        """Window pools of the tasks with weight > 0, and each pool's probability."""
        tasks = sorted(set(self.index.tasks.tolist()))
        if task_weights is None or task_weights == "uniform":
            weights = {t: 1.0 for t in tasks}
        elif isinstance(task_weights, Mapping):
            unknown = sorted(set(task_weights) - set(tasks))
            if unknown:
                raise ValueError(f"task_weights: tasks {unknown} have no episodes in this split; tasks present: {tasks}")
            weights = {t: float(task_weights.get(t, 0.0)) for t in tasks}
        else:
            raise ValueError(f"task_weights: expected None, 'uniform' or a task -> weight mapping, got {task_weights!r}")
        if any(w < 0 for w in weights.values()) or sum(weights.values()) <= 0:
            raise ValueError(f"task_weights: expected non-negative weights with a positive sum, got {weights}")
        chosen = [t for t in tasks if weights[t] > 0]
        pools = [self.index.task_windows(t) for t in chosen]
        # None: a task's share is its share of the windows, i.e. every window equally likely.
        p = np.asarray([len(pool) if task_weights is None else weights[t] for t, pool in zip(chosen, pools)], dtype=np.float64)
        return pools, p / p.sum()

    def _epoch_order(self, epoch: int) -> np.ndarray:
        allowed = np.concatenate(self.pools)
        order = np.random.default_rng([self.seed, epoch]).permutation(allowed) if self.shuffle else np.sort(allowed)
        per_rank = len(order) // self.world_size  # equal shares: DDP ranks must run the same steps
        return order[self.rank * per_rank : (self.rank + 1) * per_rank]

    def batch(self, k: int) -> np.ndarray:
        """Flat window numbers ``(batch_size,)`` of batch ``k`` on this rank."""
        if self.mode == "epoch":
            epoch, j = divmod(k, self.batches_per_epoch)
            return self._epoch_order(epoch)[j * self.batch_size : (j + 1) * self.batch_size]
        rng = np.random.default_rng([self.seed, k])
        n = self.batch_size * self.world_size
        task = rng.choice(len(self.pools), size=n, p=self.weights)
        u = rng.random(n)
        flat = np.empty(n, dtype=np.int64)
        for j, pool in enumerate(self.pools):
            sel = task == j
            flat[sel] = pool[(u[sel] * len(pool)).astype(np.int64)]
        return flat[self.rank * self.batch_size : (self.rank + 1) * self.batch_size]


KEY_CONVENTIONS = ("ours", "torchrl")  # data.key_names: the names a loader's batches carry


def check_key_convention(key_names) -> str:
    """``data.key_names`` as given, or a ``ValueError`` naming the field and the valid values."""
    if key_names not in KEY_CONVENTIONS:
        raise ValueError(f"data.key_names: expected one of {list(KEY_CONVENTIONS)}, got {key_names!r}")
    return key_names


class WindowLoader:
    """Iterable of TensorDict batches (keys in ``read_windows``); resumable via ``state_dict``.

    ``key_names="torchrl"`` renames every batch to TorchRL's VLA keys (``retouch_rl/vla_keys.py``:
    ``("observation", "state")``, ``("vla_action", "chunk")``, ``action_is_pad = ~action_mask`` ...)
    after the augmentations, which read ours.
    """

    def __init__(
        self,
        dataset: DemoDataset,
        sampler: WindowSampler,
        *,
        augment: AugmentConfig | None,
        num_batches: int | None = None,
        check_finite: bool = True,
        tactile_augment: TactileAugmentConfig | None = None,
        key_names: str = "ours",
    ) -> None:
        self.dataset, self.sampler, self.augment = dataset, sampler, augment
        self.key_names = check_key_convention(key_names)
        self.tactile_augment = tactile_augment if tactile_augment is not None and tactile_augment.active else None
        self.num_batches, self.check_finite = num_batches, check_finite
        self.position = 0  # batches handed out so far

    def __len__(self) -> int:
        if self.num_batches is not None:
            return self.num_batches
        if self.sampler.batches_per_epoch is None:
            raise TypeError("a random-mode loader without num_batches is infinite")
        return self.sampler.batches_per_epoch

    def __iter__(self) -> Iterator[TensorDict]:
        """From the current position: forever (random mode without ``num_batches``), else to the
        end of the current epoch of ``len(self)`` batches."""
        end = None
        if self.num_batches is not None or self.sampler.mode == "epoch":
            end = (self.position // len(self) + 1) * len(self)
        while end is None or self.position < end:
            batch = self.get_batch(self.position)
            self.position += 1
            yield batch

    def batches(self, start: int = 0) -> Iterator[TensorDict]:
        """Batches ``start, start + 1, ...`` without end (epochs follow each other in epoch mode);
        a resumed run passes the number of batches it already consumed."""
        k = int(start)
        while True:
            yield self.get_batch(k)
            k += 1

    def get_batch(self, k: int) -> TensorDict:
        """Batch ``k`` (a pure function of the seed, rank and ``k``)."""
        episodes, starts = self.sampler.index.locate(self.sampler.batch(k))
        td = read_windows(self.dataset, episodes, starts)
        if self.check_finite:
            self._check_finite(td)
        if self.augment is not None:
            images = augment_images({v: td[Keys.IMAGES, v] for v in self.dataset.meta.views}, self.augment,
                                    self._generator(k, 1))
            for v, x in images.items():
                td[Keys.IMAGES, v] = x
        if self.tactile_augment is not None:
            augment_tactile(td, self.tactile_augment, self._generator(k, 2))
        return to_torchrl_vla(td) if self.key_names == "torchrl" else td

    def _generator(self, k: int, stream: int) -> torch.Generator:
        """Batch ``k``'s generator for one augmentation stream: a pure function of (seed, k, rank)."""
        seq = np.random.default_rng([self.sampler.seed, k, self.sampler.rank, stream])
        return torch.Generator().manual_seed(int(seq.integers(2**62)))

    def _check_finite(self, td: TensorDict) -> None:
        # The statistics pass already checked every stored episode; this cheap check of each
        # window's own frames catches files changed since (the offset/future frames overlap them).
        for key, field in ((Keys.ACTION_CHUNK, "action"), (Keys.TACTILE_WINDOW, "tactile"), (Keys.PROPRIO, "proprio")):
            x = td[key]
            ok = torch.isfinite(x.flatten(1)).all(1)
            if not ok.all():
                i = int((~ok).nonzero()[0])
                ep = self.dataset.episodes[int(td[Keys.EPISODE][i])]
                raise ValueError(f"{fmt.field_file(ep.path, field)}: NaN/inf in stored {field} of episode {ep.index} near step {int(td[Keys.STEP][i])}")

    def state_dict(self) -> dict:
        return {"position": self.position, "seed": self.sampler.seed, "rank": self.sampler.rank}

    def load_state_dict(self, state: Mapping) -> None:
        if state.get("seed") != self.sampler.seed:
            raise ValueError(f"loader state: saved with seed {state.get('seed')}, this loader has seed {self.sampler.seed}")
        self.position = int(state["position"])


def make_window_loader(
    dataset: DemoDataset,
    split: str = "train",
    batch_size: int = 32,
    seed: int = 0,
    task_weights: Mapping[str, float] | str | None = None,
    augment: bool | AugmentConfig = True,
    rank: int = 0,
    world_size: int = 1,
    *,
    mode: str = "random",
    shuffle: bool = True,
    num_batches: int | None = None,
    check_finite: bool = True,
    tactile_augment: TactileAugmentConfig | None = None,
    key_names: str = "ours",
) -> WindowLoader:
    """A loader of window batches from ``split`` of ``dataset`` (see the module docstring).

    ``task_weights``: None (proportional to data), ``"uniform"``, or ``{task: weight}`` (tasks not
    listed get weight 0, which also selects tasks). ``augment``: True for SPEC 6 defaults, an
    ``AugmentConfig``, or False. ``tactile_augment``: sensor-error augmentation of the observed
    tactile windows (``data/tactile_augment.py``), None for none. ``key_names``: ``"ours"`` or
    ``"torchrl"``, the names the batches carry (see ``WindowLoader``).
    """
    ids = dataset.split.ids(split)
    if not ids:
        raise ValueError(f"{dataset.root / fmt.SPLIT_FILE}: the {split!r} split is empty ({len(dataset)} episodes in the dataset)")
    sampler = WindowSampler(
        WindowIndex.build(dataset, ids),
        batch_size=batch_size,
        seed=seed,
        task_weights=task_weights,
        mode=mode,
        shuffle=shuffle,
        rank=rank,
        world_size=world_size,
    )
    aug = AugmentConfig() if augment is True else (augment or None)
    return WindowLoader(dataset, sampler, augment=aug, num_batches=num_batches, check_finite=check_finite,
                        tactile_augment=tactile_augment, key_names=key_names)


def loader_from_config(
    cfg: Mapping, *, split: str = "train", rank: int = 0, world_size: int = 1, dataset: DemoDataset | None = None, **overrides
) -> WindowLoader:
    """Build a loader from a ``configs/data`` group entry (``dir``, ``batch_size``, ``seed``,
    ``task_weights``, ``augment``, ``mode``, ``key_names``...); ``dataset`` reuses an already opened one."""
    cfg = {**dict(cfg), **overrides}
    if dataset is None and not cfg.get("dir"):
        raise ValueError("data.dir: no dataset folder given; pass data.dir=<folder written by `retouch-rl collect`>")
    aug = cfg.get("augment", True)
    if isinstance(aug, Mapping):
        aug = AugmentConfig(**{k: v for k, v in aug.items() if k != "enabled"}) if aug.get("enabled", True) else False
    tactile = cfg.get("tactile_augment") or {}
    known = set(TactileAugmentConfig.__dataclass_fields__)
    if set(tactile) - known:
        raise ValueError(f"data.tactile_augment: unknown keys {sorted(set(tactile) - known)}; valid: {sorted(known)}")
    tw = cfg.get("task_weights")
    dataset = dataset if dataset is not None else DemoDataset(cfg["dir"])
    return make_window_loader(
        dataset,
        split,
        batch_size=int(cfg.get("batch_size", 32)),
        seed=int(cfg.get("seed", 0)),
        task_weights=dict(tw) if isinstance(tw, Mapping) else tw,
        augment=aug,
        rank=rank,
        world_size=world_size,
        mode=cfg.get("mode", "random"),
        shuffle=bool(cfg.get("shuffle", True)),
        num_batches=cfg.get("num_batches"),
        tactile_augment=TactileAugmentConfig(**tactile) if tactile else None,
        key_names=cfg.get("key_names", "ours"),
    )
