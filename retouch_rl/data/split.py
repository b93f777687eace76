"""Trajectory-level train/test split, fixed by a seed and stored with the data [SPEC 7].

The paper holds out 100 of 900 trajectories, so the default test fraction is 1/9. The split is
stratified by task (every task with at least two episodes keeps at least one in each part) and is
a pure function of (episode tasks, test fraction, seed): every recipe that reads ``split.json``
sees the same lists, identified by ``split_id``.
"""
from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import format as fmt

PAPER_TEST_FRACTION = 100 / 900
SPLIT_KEYS = ("train", "test", "seed", "test_fraction", "split_id")


@dataclass(frozen=True)
class Split:
    """Episode ids of each part; ``split_id`` hashes the lists (stored in checkpoints)."""

    train: tuple[int, ...]
    test: tuple[int, ...]
    seed: int
    test_fraction: float

    @property
    def split_id(self) -> str:
        text = json.dumps({"train": list(self.train), "test": list(self.test)})
        return hashlib.sha1(text.encode()).hexdigest()[:12]

    def ids(self, part: str) -> tuple[int, ...]:
        if part not in ("train", "test"):
            raise ValueError(f"split: expected 'train' or 'test', got {part!r}")
        return self.train if part == "train" else self.test

    def to_dict(self) -> dict:
        return {
            "train": list(self.train),
            "test": list(self.test),
            "seed": self.seed,
            "test_fraction": self.test_fraction,
            "split_id": self.split_id,
        }

    @classmethod
    def from_dict(cls, d: dict, path: Path | str = fmt.SPLIT_FILE) -> Split:
        try:
            split = cls(tuple(int(i) for i in d["train"]), tuple(int(i) for i in d["test"]), int(d["seed"]), float(d["test_fraction"]))
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"{path}: corrupt split ({e!r})") from None
        if d.get("split_id") != split.split_id:  # every writer stores it: a missing one is corruption
            raise ValueError(f"{path}: split_id {d.get('split_id')!r} does not match its lists ({split.split_id!r})")
        return split


def make_split(episode_tasks: Sequence[str], test_fraction: float = PAPER_TEST_FRACTION, seed: int = 0) -> Split:
    """Stratified, seed-fixed split of episodes ``0..N-1`` whose tasks are ``episode_tasks``."""
    if not 0.0 <= test_fraction < 1.0:
        raise ValueError(f"test_fraction: expected a value in [0, 1), got {test_fraction}")
    rng = np.random.default_rng(seed)
    tasks = np.asarray(list(episode_tasks), dtype=object)
    test: list[int] = []
    for task in sorted(set(tasks.tolist())):
        ids = np.flatnonzero(tasks == task)
        n_test = int(round(len(ids) * test_fraction))
        if test_fraction > 0 and len(ids) >= 2:
            n_test = min(max(n_test, 1), len(ids) - 1)
        test.extend(rng.permutation(ids)[:n_test].tolist())
    test_set = set(test)
    train = [i for i in range(len(tasks)) if i not in test_set]
    return Split(tuple(train), tuple(sorted(test)), int(seed), float(test_fraction))
