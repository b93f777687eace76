"""Checkpoints: atomic, weights_only-loadable, RNG-exact, and refusing a foreign model or hand."""
from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import pytest
import torch

from retouch_rl.layout import builtin_layout
from retouch_rl.training.checkpoint import (
    CheckpointMismatchError,
    capture_rng,
    load_checkpoint,
    restore_rng,
    save_checkpoint,
)

IDENTITY = {"model_config": {"dim": 64, "layers": [2, 2]}, "layout": builtin_layout().fingerprint(), "split_id": "s1"}


def test_rng_roundtrip_replays_every_stream():
    gen = torch.Generator().manual_seed(7)
    state = capture_rng({"sampler": gen})
    first = (torch.rand(3), np.random.rand(3), random.random(), torch.rand(3, generator=gen))
    restore_rng(state, {"sampler": gen})
    second = (torch.rand(3), np.random.rand(3), random.random(), torch.rand(3, generator=gen))
    assert torch.equal(first[0], second[0]) and np.array_equal(first[1], second[1])
    assert first[2] == second[2] and torch.equal(first[3], second[3])


def test_checkpoint_loads_with_weights_only(tmp_path):
    model = torch.nn.Linear(4, 2)
    opt = torch.optim.AdamW(model.parameters())
    model(torch.randn(1, 4)).sum().backward()
    opt.step()
    path = save_checkpoint(tmp_path / "c.pt", {"model": model.state_dict(), "optimizer": opt.state_dict(),
                                               "rng": capture_rng(), "step": 3, **IDENTITY})
    ckpt = load_checkpoint(path, **IDENTITY)
    assert ckpt["step"] == 3 and torch.equal(ckpt["model"]["weight"], model.weight)
    torch.load(path, weights_only=True)  # the strict loader accepts it on its own


def test_write_is_atomic_when_interrupted(tmp_path, monkeypatch):
    path = save_checkpoint(tmp_path / "last.pt", {"step": 1, **IDENTITY})
    real_save = torch.save

    def killed_mid_write(obj, f):
        real_save(obj, f)
        Path(f).write_bytes(Path(f).read_bytes()[:50])  # half a file on disk, then the interrupt
        raise KeyboardInterrupt("killed mid-write")

    monkeypatch.setattr(torch, "save", killed_mid_write)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(path, {"step": 2, **IDENTITY})
    monkeypatch.setattr(torch, "save", real_save)
    assert load_checkpoint(path)["step"] == 1
    assert [p.name for p in tmp_path.iterdir()] == ["last.pt"]  # no temp file left behind


def test_an_object_that_is_not_plain_data_is_refused_before_writing(tmp_path):
    path = save_checkpoint(tmp_path / "last.pt", {"step": 1, **IDENTITY})

    class Opaque:
        pass

    with pytest.raises(TypeError, match="cannot hash a Opaque"):
        save_checkpoint(path, {"step": 2, "boom": Opaque(), **IDENTITY})
    assert load_checkpoint(path)["step"] == 1 and [p.name for p in tmp_path.iterdir()] == ["last.pt"]


@pytest.mark.parametrize("field, value, message", [
    ("model_config", {"dim": 128, "layers": [2, 2]}, r"model config: dim: checkpoint 64 vs this run 128"),
    ("layout", "another-hand-0000", r"tactile layout fingerprint"),
    ("split_id", "s2", r"data split 's1'.*'s2'"),
])
def test_mismatch_is_rejected_with_a_clear_message(tmp_path, field, value, message):
    path = save_checkpoint(tmp_path / "c.pt", {"step": 0, **IDENTITY})
    with pytest.raises(CheckpointMismatchError, match=message):
        load_checkpoint(path, **{**IDENTITY, field: value})


def test_truncated_or_missing_checkpoint_is_a_clear_error(tmp_path):
    path = save_checkpoint(tmp_path / "c.pt", {"w": torch.randn(1000), **IDENTITY})
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(CheckpointMismatchError, match="cannot be read"):
        load_checkpoint(path)
    with pytest.raises(FileNotFoundError, match="no such file"):
        load_checkpoint(tmp_path / "absent.pt")


def test_foreign_pickle_is_refused(tmp_path):
    path = tmp_path / "evil.pt"
    torch.save({"version": 1, "obj": np.random.default_rng(0)}, path)  # needs full unpickling
    with pytest.raises(CheckpointMismatchError, match="weights_only"):
        load_checkpoint(path)
