"""Atomic training checkpoints that resume bit-exactly and refuse the wrong model or hand.

A checkpoint is one ``torch.save`` file of plain containers and tensors, so it loads with
``weights_only=True``. It holds:

- ``model``, ``optimizer``, ``scheduler``, ``ema`` state dicts;
- ``rng``: the torch (CPU and CUDA), numpy and python global states plus named generators (the
  data sampler's), see :func:`capture_rng`;
- ``step`` (optimizer steps done), ``batches`` (data batches drawn, the iterator position);
- ``split_id`` of the dataset split it was trained on;
- ``model_config`` (a JSON-like dict) and ``layout`` (the tactile layout fingerprint), checked by
  :func:`load_checkpoint` against the run that loads it;
- ``extra``: anything else the recipe stores (metric history, the resolved config).

Writes go to a temp file in the same folder, are fsynced, then ``os.replace``d over the target,
so a kill mid-write leaves the previous checkpoint intact.
"""
from __future__ import annotations

import json
import random
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

from retouch_rl.atomic import atomic_path

CHECKPOINT_VERSION = 1


class CheckpointMismatchError(ValueError):
    """The checkpoint was written for another model config, tactile layout or data split."""


def plain(obj: Any) -> Any:
    """A JSON round trip: dataclass/OmegaConf-derived dicts with tuples become lists and dicts."""
    return json.loads(json.dumps(obj, default=str, sort_keys=True))


# ---- RNG ----------------------------------------------------------------------------------------
def capture_rng(generators: Mapping[str, torch.Generator] | None = None) -> dict:
    """Every random state a training step can touch, as tensors and plain values."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    state = {
        "torch": torch.get_rng_state(),
        "numpy": {"kind": kind, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                  "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
        "python": random.getstate(),
        "generators": {k: g.get_state() for k, g in (generators or {}).items()},
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng(state: Mapping, generators: Mapping[str, torch.Generator] | None = None) -> None:
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state((n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached_gaussian"]))
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
    stored = state.get("generators", {})
    for name, gen in (generators or {}).items():
        if name not in stored:
            raise CheckpointMismatchError(f"checkpoint rng: no state for generator {name!r}; has {sorted(stored)}")
        gen.set_state(stored[name])


# ---- save / load --------------------------------------------------------------------------------
def save_checkpoint(path: str | Path, payload: Mapping[str, Any]) -> Path:
    """Write ``payload`` (plus the format version) atomically to ``path``."""
    path = Path(path)
    with atomic_path(path) as tmp:
        torch.save({"version": CHECKPOINT_VERSION, **payload}, tmp)
    return path


def _diff(saved: Any, current: Any, prefix: str = "") -> list[str]:
    if isinstance(saved, dict) and isinstance(current, dict):
        out = []
        for k in sorted(set(saved) | set(current), key=str):
            out += _diff(saved.get(k, "<absent>"), current.get(k, "<absent>"), f"{prefix}{k}.")
        return out
    return [] if saved == current else [f"{prefix.rstrip('.')}: checkpoint {saved!r} vs this run {current!r}"]


def load_checkpoint(
    path: str | Path,
    *,
    model_config: Mapping | None = None,
    layout: str | None = None,
    split_id: str | None = None,
) -> dict:
    """Load with ``weights_only=True`` and check it belongs to this run.

    ``model_config``/``layout``/``split_id`` given here are compared with the stored ones; any
    difference raises :class:`CheckpointMismatchError` listing the differing fields.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path}: no such file")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # a truncated file or a foreign pickle
        raise CheckpointMismatchError(f"checkpoint {path}: cannot be read with weights_only=True ({e})") from e
    if not isinstance(ckpt, dict) or ckpt.get("version") != CHECKPOINT_VERSION:
        got = ckpt.get("version") if isinstance(ckpt, dict) else type(ckpt).__name__
        raise CheckpointMismatchError(f"checkpoint {path}: format version {got}, expected {CHECKPOINT_VERSION}")
    if model_config is not None:
        diffs = _diff(ckpt.get("model_config"), plain(model_config))
        if diffs:
            raise CheckpointMismatchError(
                f"checkpoint {path} was written for another model config: " + "; ".join(diffs[:8])
            )
    if layout is not None and ckpt.get("layout") != layout:
        raise CheckpointMismatchError(
            f"checkpoint {path}: tactile layout fingerprint {ckpt.get('layout')!r}, this run uses {layout!r}"
        )
    if split_id is not None and ckpt.get("split_id") != split_id:
        raise CheckpointMismatchError(
            f"checkpoint {path}: trained on data split {ckpt.get('split_id')!r}, this dataset's split is {split_id!r}"
        )
    return ckpt
