"""Fixtures shared by several test files."""
from __future__ import annotations

import zlib

import pytest

from retouch_rl.data import format as fmt
from retouch_rl.data.dataset import read_episode_json


def _record_crc(episode_dir, name: str) -> None:
    info = read_episode_json(episode_dir)
    info["files"][name]["crc32"] = zlib.crc32(fmt.field_file(episode_dir, name).read_bytes()) & 0xFFFFFFFF
    fmt.write_json_atomic(episode_dir / fmt.EPISODE_FILE, info, seal=True)


@pytest.fixture
def record_crc():
    """``record_crc(episode_dir, field)``: store the field's current crc32 in ``episode.json``
    (re-sealed), as a writer that stored damaged values would: only the finiteness checks find them."""
    return _record_crc


@pytest.fixture
def interrupt_at(monkeypatch):
    """``interrupt_at(step)``: the training loop raises ``KeyboardInterrupt`` on reaching ``step``
    (a kill after the last checkpoint); ``interrupt_at(None)`` restores it."""
    from retouch_rl.training.trainer import Trainer

    step = Trainer.train_step

    def arm(at: int | None) -> None:
        def killed(self):
            if self.step == at:
                raise KeyboardInterrupt("killed")
            return step(self)

        monkeypatch.setattr(Trainer, "train_step", step if at is None else killed)

    return arm
