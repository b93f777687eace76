"""The deployable export of a policy: weights + statistics as safetensors, config as JSON.

``ReTouchPolicy.export_deployable``/``load_deployable`` call ``export_deployable``/``load_deployable``
here (backbone + FAE + statistics); the baselines (``ViTacFormerPolicy``) write and read the same
format through ``write_export``/``read_export``. No pickle is written or read, and both files are
sealed by sha256 (``integrity.seal_json``). ``config.json`` records the policy ``family``, which
``collectors/policy_loading.py`` reads to pick the class; an export without one is ReTouch's.
"""
from __future__ import annotations

import json
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import save_file

from retouch_rl.atomic import atomic_path
from retouch_rl.integrity import IntegrityError, load_state_checked, read_safetensors, seal_json, verify_json
from retouch_rl.layout import TactileLayout, builtin_layout
from retouch_rl.modules.configuration import PolicyConfig
from retouch_rl.modules.context_backbone import ScratchContextBackbone

RETOUCH = "retouch"  # the family of an export whose config.json names none (written before families)


def export_family(meta: Mapping[str, Any]) -> str:
    """The policy family an export's (or a checkpoint's model config) records."""
    return str(meta.get("family", RETOUCH))


def stored_family(path: str | Path) -> str:
    """The family ``path/config.json`` records (a missing or malformed file is named)."""
    return export_family(_read_export_meta(Path(path) / "config.json"))


def write_export(path: str | Path, tensors: Mapping[str, torch.Tensor], config: Mapping[str, Any],
                 layout: TactileLayout, family: str) -> Path:
    """``path/model.safetensors`` then ``path/config.json`` (config, family, the hand, the weights'
    sha256), each atomically: a kill between the two leaves no export that verifies."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().cpu().contiguous() for k, v in tensors.items()}
    meta = {
        "family": family,
        "config": dict(config),
        "layout": layout.name,
        "layout_fingerprint": layout.fingerprint(),
        "layout_spec": layout.to_dict(),  # the hand travels with the weights
    }
    _atomic(path / "model.safetensors", lambda tmp: save_file(tensors, tmp))
    meta = seal_json(meta, {"model.safetensors": path / "model.safetensors"})
    _atomic(path / "config.json", lambda tmp: Path(tmp).write_text(json.dumps(meta, indent=2, sort_keys=True)))
    return path


def read_export(path: str | Path, family: str,
                layout: TactileLayout | None = None) -> tuple[dict, TactileLayout, dict[str, torch.Tensor]]:
    """``(stored config, layout, tensors)`` of the export at ``path``, verified against its sha256;
    an export of another family, or of another hand than ``layout``, is refused by name."""
    path = Path(path)
    meta_path, weights_path = path / "config.json", path / "model.safetensors"
    meta = _read_export_meta(meta_path)
    if not verify_json(meta, meta_path, path):
        warnings.warn(f"{meta_path}: no sha256 (an export written before checksums); loaded unverified",
                      stacklevel=4)
    if export_family(meta) != family:
        raise ValueError(f"{meta_path}: an export of a {export_family(meta)} policy, expected {family}")
    try:
        stored_layout = TactileLayout.from_dict(meta["layout_spec"]) if "layout_spec" in meta else builtin_layout()
        config, fingerprint = dict(meta["config"]), meta["layout_fingerprint"]
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{meta_path}: not a policy export's config ({type(e).__name__}: {e})") from e
    layout = layout if layout is not None else stored_layout
    if fingerprint != layout.fingerprint():
        raise ValueError(f"{meta_path}: the export's tactile layout differs from the given one "
                         f"({stored_layout.difference(layout)})")
    tensors, _ = read_safetensors(weights_path)
    return config, layout, tensors


def export_deployable(policy, path: str | Path) -> Path:
    """See ``ReTouchPolicy.export_deployable``."""
    if not isinstance(policy.backbone, ScratchContextBackbone):
        raise ValueError("export_deployable: only the built-in backbone is exported; save an adapter's weights itself")
    keep = ("backbone.", "fae.", "action_", "proprio_", "delta_mask")
    tensors = {k: v for k, v in policy.state_dict().items() if k.startswith(keep)}
    return write_export(path, tensors, policy.cfg.to_dict(), policy.layout, RETOUCH)


def load_deployable(cls, path: str | Path, layout: TactileLayout | None = None):
    """See ``ReTouchPolicy.load_deployable``; ``cls`` is the policy class to build."""
    config, layout, tensors = read_export(path, RETOUCH, layout)
    try:
        cfg = PolicyConfig.from_stored(config)
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{Path(path) / 'config.json'}: not a policy export's config ({type(e).__name__}: {e})") from e
    policy = cls(cfg, layout, deploy=True)
    load_state_checked(policy, tensors, Path(path) / "model.safetensors")
    return policy.eval()


def load_baseline_export(cls, from_stored, path: str | Path, layout: TactileLayout | None, label: str):
    """A baseline policy ``cls`` (with ``FAMILY``) from its export, its config rebuilt by
    ``from_stored`` and its weights checked; ``label`` names the family in a config error."""
    config, layout, tensors = read_export(path, cls.FAMILY, layout)
    try:
        cfg = from_stored(config)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{Path(path) / 'config.json'}: not {label} export's config ({e})") from e
    policy = cls(cfg, layout)
    load_state_checked(policy, tensors, Path(path) / "model.safetensors")
    return policy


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
