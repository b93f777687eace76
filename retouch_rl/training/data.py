"""Dataset and loader set-up for the recipes, with the checks that must fail before any compute."""
from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any

from retouch_rl.data.dataset import DemoDataset
from retouch_rl.data.window_sampler import WindowLoader, check_key_convention, loader_from_config, make_window_loader
from retouch_rl.data.windows import read_windows
from retouch_rl.training.runtime import check_data_dir


def open_dataset(data_cfg: Mapping[str, Any]) -> DemoDataset:
    """Open ``data.dir`` and check both splits exist and are non-empty (reads only metadata), and
    ``data.key_names``, which is otherwise read only once the model is built."""
    check_key_convention(data_cfg.get("key_names", "ours"))
    dataset = DemoDataset(check_data_dir(data_cfg.get("dir")))
    split = dataset.split
    for part in ("train", "test"):
        if not split.ids(part):
            raise ValueError(f"{dataset.root}: the {part!r} split is empty ({len(dataset)} episodes); the split holds "
                             "out one episode of each task with >= 2, so give every task >= 2 episodes (collect "
                             "refuses episodes < 2), or change the test fraction")
    if dataset.stats.split_id != dataset.split_id:
        raise ValueError(f"{dataset.root}: statistics were computed for split {dataset.stats.split_id!r}, "
                         f"but the stored split is {dataset.split_id!r}")
    return dataset


def task_selection(dataset: DemoDataset, tasks: Sequence[str] | None) -> dict[str, float] | None:
    """``tasks=None``: every task, proportional to its windows. Otherwise only ``tasks``, still
    proportional to their windows, so selecting all tasks changes nothing."""
    if tasks is None:
        return None
    tasks = list(tasks)
    present = sorted({dataset.episodes[i].task for i in dataset.split.train})
    unknown = sorted(set(tasks) - set(present))
    if not tasks or unknown:
        raise ValueError(f"tasks: {unknown or tasks} not in the train split of {dataset.root}; tasks present: {present}")
    windows = {t: 0 for t in tasks}
    for i in dataset.split.train:
        ep = dataset.episodes[i]
        if ep.task in windows:
            windows[ep.task] += ep.length
    return {t: float(n) for t, n in windows.items()}


def train_loader(data_cfg: Mapping[str, Any], dataset: DemoDataset, *, batch_size: int, seed: int,
                 tasks: Sequence[str] | None, rank: int, world_size: int) -> WindowLoader:
    """The training loader of ``data_cfg``; ``data.key_names=torchrl`` gives batches in TorchRL's VLA names."""
    weights = task_selection(dataset, tasks)
    overrides: dict[str, Any] = {"batch_size": batch_size, "seed": seed}
    if weights is not None:
        overrides["task_weights"] = weights
    return loader_from_config(data_cfg, split="train", rank=rank, world_size=world_size, dataset=dataset, **overrides)


def batches_from(loader: WindowLoader) -> Callable[[int], Iterator]:
    """``Trainer.make_batches``: the loader's batch ``k`` is a pure function of (seed, rank, k)."""
    return loader.batches


def heldout_batches(dataset: DemoDataset, batch_size: int, max_batches: int) -> list:
    """``max_batches`` batches of the test split, unaugmented, the same at every evaluation: a fixed
    shuffle, so they sample every phase of every test episode (in order, 4 batches of 8 were the
    first 32 steps of one episode). Always in our names, whatever ``data.key_names`` says: the validation
    metrics read them; the loss reads either."""
    n_windows = sum(dataset.episodes[i].length for i in dataset.split.test)
    bs = max(1, min(batch_size, n_windows))
    loader = make_window_loader(dataset, "test", batch_size=bs, seed=0, augment=False, mode="epoch", shuffle=True)
    return [b for _, b in zip(range(min(max_batches, len(loader))), loader)]


def heldout_starts(dataset: DemoDataset):
    """One window per test episode, at its first step: ``(E,)`` TensorDict (see ``start_metrics``)."""
    test = list(dataset.split.test)
    return read_windows(dataset, test, [0] * len(test))
