"""Load a trained ReTouch policy for rollouts and diagnostics, without unpickling anything.

``checkpoint=`` may name:

- a deployable export folder (``config.json`` + ``model.safetensors``, written by
  ``ReTouchPolicy.export_deployable``; the train recipe writes ``<run>/policy.safetensors/``);
- a training checkpoint file (``torch.save`` of plain tensors, read with ``weights_only=True``),
  which also holds the HAE and the projector the refinement diagnostic needs; its EMA weights are
  used when it has them, as the train recipe's export does;
- a train run folder, which is searched for one of the above.
"""
from __future__ import annotations

from pathlib import Path

import torch

from retouch_rl.modules.configuration import PolicyConfig
from retouch_rl.modules.policy import ReTouchPolicy

CHECKPOINT_SUFFIXES = (".pt", ".pth", ".ckpt")


def _is_export(path: Path) -> bool:
    return path.is_dir() and (path / "config.json").is_file() and (path / "model.safetensors").is_file()


def _find_in_run(run: Path, training: bool) -> Path | None:
    """The newest training checkpoint in a run folder, or (deploy only) its export."""
    files = sorted((p for p in run.rglob("*") if p.suffix in CHECKPOINT_SUFFIXES and p.is_file()),
                   key=lambda p: p.stat().st_mtime)
    if not training and _is_export(run / "policy.safetensors"):
        return run / "policy.safetensors"
    return files[-1] if files else None


def load_training_checkpoint(path: Path) -> ReTouchPolicy:
    """The full policy (with HAE and projector) from a training checkpoint file."""
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(ckpt, dict) or "model" not in ckpt or "model_config" not in ckpt:
        raise ValueError(f"checkpoint {path}: not a training checkpoint (expected 'model' and 'model_config')")
    policy = ReTouchPolicy(PolicyConfig.from_stored(ckpt["model_config"]))
    ema = ckpt.get("ema") or {}
    weights = ema.get("shadow") if isinstance(ema, dict) and ema.get("shadow") else ckpt["model"]
    policy.load_state_dict(weights, strict=True)
    return policy.eval()


def load_policy(path: str | Path, *, training: bool = False) -> ReTouchPolicy:
    """Load a policy from an export, a training checkpoint or a run folder (see module doc).

    ``training=True`` requires the HAE and projector, i.e. a training checkpoint.
    """
    path = Path(path)
    if not path.exists():
        raise ValueError(f"checkpoint: {str(path)!r} does not exist")
    if path.is_dir() and not _is_export(path):
        found = _find_in_run(path, training)
        if found is None:
            want = "a training checkpoint (*.pt)" if training else "policy.safetensors/ or a training checkpoint"
            raise ValueError(f"checkpoint: folder {str(path)!r} holds no {want}")
        path = found
    if _is_export(path):
        if training:
            raise ValueError(
                f"checkpoint: {str(path)!r} is a deployable export without the HAE and projector; "
                "the refinement diagnostic needs the training checkpoint file"
            )
        return ReTouchPolicy.load_deployable(path)
    return load_training_checkpoint(path)
