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
- ``extra``: anything else the recipe stores (metric history, the resolved config, which a resume
  compares with its own, see :func:`check_resume_config`);
- ``sha256``: the content digest of everything else (``integrity.tree_digest``), verified on load,
  so flipped bytes that still decode are refused by name. Version-1 files (written before
  checksums) load with a warning.

Writes go to a temp file in the same folder (``.last.<random>.pt``), are fsynced, then
``os.replace``d over the target, so a kill mid-write leaves the previous checkpoint intact; the
temp file a kill leaves is removed by the next save of that name (``atomic_path(sole_writer=True)``).
"""
from __future__ import annotations

import json
import random
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from retouch_rl.atomic import atomic_path
from retouch_rl.integrity import DIGEST_KEY, tree_digest

CHECKPOINT_VERSION = 2  # 2: with the sha256 content digest
LEGACY_VERSIONS = (1,)  # loaded unverified, with a warning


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
    """Write ``payload`` with the format version and its content digest atomically to ``path``
    (a ``version``/``sha256`` in ``payload``, e.g. from a loaded checkpoint, is replaced)."""
    path = Path(path)
    body = {**{k: v for k, v in payload.items() if k not in ("version", DIGEST_KEY)}, "version": CHECKPOINT_VERSION}
    body[DIGEST_KEY] = tree_digest(body)
    with atomic_path(path, sole_writer=True) as tmp:
        torch.save(body, tmp)
    return path


def _diff(saved: Any, current: Any, prefix: str = "") -> list[str]:
    if isinstance(saved, dict) and isinstance(current, dict):
        out = []
        for k in sorted(set(saved) | set(current), key=str):
            out += _diff(saved.get(k, "<absent>"), current.get(k, "<absent>"), f"{prefix}{k}.")
        return out
    return [] if saved == current else [f"{prefix.rstrip('.')}: checkpoint {saved!r} vs this run {current!r}"]


def read_checkpoint(path: Path) -> dict:
    """Load ``path`` with ``weights_only=True`` and verify its digest; every failure names the file."""
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path}: no such file")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # a truncated file or a foreign pickle
        reason = " ".join(str(e).split())[:300]
        raise CheckpointMismatchError(f"checkpoint {path}: cannot be read with weights_only=True ({reason})") from e
    version = ckpt.get("version") if isinstance(ckpt, dict) else type(ckpt).__name__
    if version not in (CHECKPOINT_VERSION, *LEGACY_VERSIONS):
        raise CheckpointMismatchError(f"checkpoint {path}: format version {version!r}, expected {CHECKPOINT_VERSION}")
    if DIGEST_KEY in ckpt or version == CHECKPOINT_VERSION:  # a flipped version byte cannot skip the check
        body = {k: v for k, v in ckpt.items() if k != DIGEST_KEY}
        try:
            digest = tree_digest(body)
        except TypeError as e:
            raise CheckpointMismatchError(f"checkpoint {path}: unexpected content ({e})") from e
        if ckpt.get(DIGEST_KEY) != digest:
            raise CheckpointMismatchError(
                f"checkpoint {path}: content does not match its sha256 (corrupted or edited); use another checkpoint"
            )
    else:
        warnings.warn(f"checkpoint {path}: version {version} has no sha256 (written before checksums); "
                      "loaded unverified", stacklevel=3)
    return ckpt


def load_checkpoint(
    path: str | Path,
    *,
    model_config: Mapping | None = None,
    layout: str | None = None,
    split_id: str | None = None,
) -> dict:
    """Load with ``weights_only=True``, verify the digest, and check it belongs to this run.

    ``model_config``/``layout``/``split_id`` given here are compared with the stored ones; any
    difference raises :class:`CheckpointMismatchError` listing the differing fields.
    """
    path = Path(path)
    ckpt = read_checkpoint(path)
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


# ---- resume contract ----------------------------------------------------------------------------
# Config fields a resume may change: how the run is executed and reported, never what it computes.
# ``data.dir`` is a path: the dataset's identity is checked by its split id and layout fingerprint.
# ``num_threads`` is not free: the intra-op thread count changes how float sums are split, so the
# numbers (a null count is torch's default, the machine's core count, which a config cannot pin).
RESUME_FREE_FIELDS = ("resume", "extend", "out_dir", "progress", "logger", "ckpt_every", "check_ranks_every",
                      "data.dir")


def flatten(config: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"optim": {"lr": 1}}`` -> ``{"optim.lr": 1}`` (lists stay values)."""
    out: dict[str, Any] = {}
    for k, v in config.items():
        if isinstance(v, Mapping):
            out.update(flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _free(field: str, free: tuple[str, ...]) -> bool:
    return any(field == f or field.startswith(f + ".") for f in free)


def check_resume_config(ckpt: Mapping[str, Any], path: str | Path, config: Mapping[str, Any],
                        extend: bool = False) -> None:
    """Refuse a resume whose config would not continue the checkpoint's run (see ``RESUME_FREE_FIELDS``).

    ``extend=True`` also frees ``steps``, which must then exceed the checkpoint's step. The error
    names every differing field with both values.
    """
    saved = (ckpt.get("extra") or {}).get("config")
    if not isinstance(saved, Mapping):
        raise CheckpointMismatchError(f"checkpoint {path}: holds no run config (extra.config), so a resume cannot "
                                      "be checked against it; start a new run")
    free = RESUME_FREE_FIELDS + (("steps",) if extend else ())
    old, new = flatten(saved), flatten(plain(config))
    diffs = [f"{k}: checkpoint {old.get(k, '<absent>')!r} vs this run {new.get(k, '<absent>')!r}"
             for k in sorted(set(old) | set(new)) if not _free(k, free) and old.get(k, "<absent>") != new.get(k, "<absent>")]
    if diffs:
        hint = "; extend=true continues with a new steps budget" if any(d.startswith("steps:") for d in diffs) else ""
        raise CheckpointMismatchError(f"resume: checkpoint {path} was written with other settings ({'; '.join(diffs)}); "
                                      f"resume with the checkpoint's values or start a new run{hint}")
    if extend and int(new["steps"]) <= int(ckpt["step"]):
        raise CheckpointMismatchError(f"extend=true: steps {new['steps']} must exceed the checkpoint's step "
                                      f"{ckpt['step']} ({path})")
