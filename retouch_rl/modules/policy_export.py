"""The deployable export of a ``ReTouchPolicy``: backbone + FAE + statistics, safetensors + JSON.

``ReTouchPolicy.export_deployable`` and ``ReTouchPolicy.load_deployable`` call these; no pickle is
written or read, and both files are sealed by sha256 (``integrity.seal_json``).
"""
from __future__ import annotations

import json
import warnings
from pathlib import Path

from safetensors.torch import save_file

from retouch_rl.atomic import atomic_path
from retouch_rl.integrity import IntegrityError, load_state_checked, read_safetensors, seal_json, verify_json
from retouch_rl.layout import TactileLayout, builtin_layout
from retouch_rl.modules.configuration import PolicyConfig
from retouch_rl.modules.context_backbone import ScratchContextBackbone


def export_deployable(policy, path: str | Path) -> Path:
    """See ``ReTouchPolicy.export_deployable``."""
    if not isinstance(policy.backbone, ScratchContextBackbone):
        raise ValueError("export_deployable: only the built-in backbone is exported; save an adapter's weights itself")
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    keep = ("backbone.", "fae.", "action_", "proprio_", "delta_mask")
    tensors = {k: v.detach().cpu().contiguous() for k, v in policy.state_dict().items() if k.startswith(keep)}
    meta = {
        "config": policy.cfg.to_dict(),
        "layout": policy.layout.name,
        "layout_fingerprint": policy.layout.fingerprint(),
        "layout_spec": policy.layout.to_dict(),  # the hand travels with the weights
    }
    _atomic(path / "model.safetensors", lambda tmp: save_file(tensors, tmp))
    meta = seal_json(meta, {"model.safetensors": path / "model.safetensors"})
    _atomic(path / "config.json", lambda tmp: Path(tmp).write_text(json.dumps(meta, indent=2, sort_keys=True)))
    return path


def load_deployable(cls, path: str | Path, layout: TactileLayout | None = None):
    """See ``ReTouchPolicy.load_deployable``; ``cls`` is the policy class to build."""
    path = Path(path)
    meta_path, weights_path = path / "config.json", path / "model.safetensors"
    meta = _read_export_meta(meta_path)
    if not verify_json(meta, meta_path, path):
        warnings.warn(f"{meta_path}: no sha256 (an export written before checksums); loaded unverified",
                      stacklevel=3)
    try:
        stored_layout = TactileLayout.from_dict(meta["layout_spec"]) if "layout_spec" in meta else builtin_layout()
        cfg = PolicyConfig.from_stored(meta["config"])
        fingerprint = meta["layout_fingerprint"]
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{meta_path}: not a policy export's config ({type(e).__name__}: {e})") from e
    layout = layout if layout is not None else stored_layout
    if fingerprint != layout.fingerprint():
        raise ValueError(f"{meta_path}: the export's tactile layout differs from the given one "
                         f"({stored_layout.difference(layout)})")
    tensors, _ = read_safetensors(weights_path)
    policy = cls(cfg, layout, deploy=True)
    load_state_checked(policy, tensors, weights_path)
    return policy.eval()


def _read_export_meta(path: Path) -> dict:
    """An export's ``config.json`` as a dict; a missing or malformed file is named."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file; expected a policy export folder (config.json + model.safetensors)")
    try:
        meta = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise IntegrityError(f"{path}: not valid JSON ({e})") from e
    if not isinstance(meta, dict):
        raise IntegrityError(f"{path}: expected a JSON object, got {type(meta).__name__}")
    return meta


def _atomic(path: Path, write) -> None:
    with atomic_path(path, sole_writer=True) as tmp:  # a killed export's temp file goes first
        write(str(tmp))
