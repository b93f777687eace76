"""Content checksums: a SHA-256 stored with every checkpoint and export, verified on load.

A flipped byte that still decodes (to finite weights, to a plausible number in a JSON file) is
caught here, and the error names the file. Three stored forms:

- training checkpoints (``torch.save`` dicts): ``"sha256"`` is :func:`tree_digest` of every other
  entry, so the file stays a plain dict any ``torch.load(weights_only=True)`` reads;
- deployable exports (``model.safetensors`` + ``config.json``): ``config.json`` holds the SHA-256
  of the weights file's bytes and one of its own content (:func:`seal_json`);
- the stage-1 encoder (one safetensors file): its header metadata holds ``sha256``, the digest of
  its tensors and its other metadata (:func:`safetensors_digest`).

The digest hashes decoded content, not file bytes, where the digest lives inside the file it
covers: the content is what a load would use.
"""
from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

DIGEST_KEY = "sha256"


class IntegrityError(ValueError):
    """A file's content does not match the SHA-256 stored with it: it was corrupted or edited."""


class WeightsMismatchError(ValueError):
    """Stored weights do not fit the module they are loaded into (names or shapes differ)."""


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _feed(h, obj: Any) -> None:
    """Hash ``obj`` with its type and structure, so ``[1]`` and ``(1,)`` or ``1`` and ``1.0`` differ."""
    if isinstance(obj, torch.Tensor):
        t = obj.detach().cpu().contiguous()
        h.update(f"T{t.dtype}{tuple(t.shape)}".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    elif isinstance(obj, Mapping):
        items = sorted(obj.items(), key=lambda kv: (type(kv[0]).__name__, repr(kv[0])))
        h.update(f"D{len(items)}".encode())
        for k, v in items:
            _feed(h, k)
            _feed(h, v)
    elif isinstance(obj, (list, tuple)):
        h.update(f"{type(obj).__name__[0]}{len(obj)}".encode())
        for v in obj:
            _feed(h, v)
    elif obj is None or isinstance(obj, (bool, int, float, str, bytes)):
        h.update(f"{type(obj).__name__}:{obj!r};".encode())
    else:
        raise TypeError(f"tree_digest: cannot hash a {type(obj).__name__}; checkpoints hold tensors and plain values")


def tree_digest(obj: Any) -> str:
    """SHA-256 of a nest of dicts, lists, tuples, tensors and plain values (key order does not count)."""
    h = hashlib.sha256()
    _feed(h, obj)
    return h.hexdigest()


# ---- JSON metadata (export config.json) ---------------------------------------------------------
def json_digest(meta: Mapping[str, Any]) -> str:
    """SHA-256 of ``meta`` without its own digest entry, as canonical JSON."""
    rest = {k: v for k, v in meta.items() if k != DIGEST_KEY}
    return hashlib.sha256(json.dumps(rest, sort_keys=True, allow_nan=True).encode()).hexdigest()


def seal_json(meta: Mapping[str, Any], files: Mapping[str, str | Path]) -> dict:
    """``meta`` plus ``files_sha256`` (``{name: sha256 of the file's bytes}``) and ``sha256`` (its own
    :func:`json_digest`, covering the file digests too)."""
    sealed = {k: v for k, v in meta.items() if k != DIGEST_KEY}
    sealed["files_sha256"] = {name: file_sha256(p) for name, p in files.items()}
    sealed[DIGEST_KEY] = json_digest(sealed)
    return sealed


def verify_json(meta: Mapping[str, Any], path: Path, folder: Path) -> bool:
    """Check a sealed ``meta`` read from ``path`` and the files it lists in ``folder``.

    Returns False for metadata written before checksums (neither entry present); raises
    :class:`IntegrityError` naming the file that does not match.
    """
    if DIGEST_KEY not in meta and "files_sha256" not in meta:
        return False
    if meta.get(DIGEST_KEY) != json_digest(meta) or not isinstance(meta.get("files_sha256"), dict):
        raise IntegrityError(f"{path}: content does not match its stored sha256 (the file was edited or corrupted)")
    for name, want in meta["files_sha256"].items():
        target = folder / str(name)
        if not target.is_file():
            raise IntegrityError(f"{target}: listed in {path} but missing")
        if file_sha256(target) != want:
            raise IntegrityError(f"{target}: sha256 does not match the one stored in {path} (corrupted or replaced)")
    return True


# ---- safetensors with the digest in their header -------------------------------------------------
def safetensors_digest(tensors: Mapping[str, torch.Tensor], metadata: Mapping[str, str]) -> str:
    return tree_digest({"tensors": dict(tensors), "metadata": {k: v for k, v in metadata.items() if k != DIGEST_KEY}})


def read_safetensors(path: str | Path) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """Tensors and header metadata of ``path``; any decode failure is a ``ValueError`` naming it."""
    from safetensors import safe_open

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        with safe_open(str(path), framework="pt") as fh:
            metadata = dict(fh.metadata() or {})
            tensors = {k: fh.get_tensor(k) for k in fh.keys()}
    except Exception as e:  # safetensors raises its own SafetensorError (not a ValueError) on bad bytes
        raise IntegrityError(f"{path}: not a readable safetensors file ({' '.join(str(e).split())})") from e
    return tensors, metadata


def read_verified_safetensors(path: str | Path) -> tuple[dict[str, torch.Tensor], dict[str, str], bool]:
    """:func:`read_safetensors` plus the check of the ``sha256`` in the header: ``(tensors,
    metadata, verified)``; ``verified`` is False when it has none (written before checksums)."""
    tensors, metadata = read_safetensors(path)
    if DIGEST_KEY not in metadata:
        return tensors, metadata, False
    if metadata[DIGEST_KEY] != safetensors_digest(tensors, metadata):
        raise IntegrityError(f"{path}: tensors do not match the sha256 in its header (corrupted or edited)")
    return tensors, metadata, True


# ---- weights into a module ----------------------------------------------------------------------
def load_state_checked(module: torch.nn.Module, state: Any, source: str | Path) -> None:
    """``module.load_state_dict(state, strict=True)``, with a one-line error naming ``source`` and
    the first missing, unexpected and misshapen keys instead of torch's multi-line one."""
    if not isinstance(state, Mapping) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise WeightsMismatchError(f"{source}: weights are not a mapping of names to tensors")
    own = module.state_dict()
    missing, unexpected = sorted(set(own) - set(state)), sorted(set(state) - set(own))
    shapes = [f"{k} {tuple(state[k].shape)} vs {tuple(own[k].shape)}" for k in own
              if k in state and state[k].shape != own[k].shape]
    if missing or unexpected or shapes:
        parts = [f"{label} {len(keys)} (first: {', '.join(keys[:3])})"
                 for label, keys in (("missing", missing), ("unexpected", unexpected), ("misshapen", shapes)) if keys]
        raise WeightsMismatchError(f"{source}: weights do not fit this model: {'; '.join(parts)}")
    module.load_state_dict(state, strict=True)
