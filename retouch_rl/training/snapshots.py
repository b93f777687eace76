"""Deployable policies kept during training, with the minutes they took: a learning curve's points.

``train snapshot_every=N`` keeps, every N steps and at the end:

- ``<run>/snapshots/step_<step>/``: the deployable export (backbone + FAE + statistics; the EMA
  weights when EMA is on, as the final ``policy.safetensors``);
- ``<run>/snapshots/index.json``: ``[{"step", "minutes", "path"}]`` in step order, rewritten
  atomically after each export, so a killed run leaves an index of complete exports only. A
  resumed run drops the entries past its checkpoint and writes them again.

``minutes`` is the training run's wall-clock time at that step (``Trainer.minutes``).
"""
from __future__ import annotations

import json
from pathlib import Path

from retouch_rl.atomic import write_text_atomic

INDEX = "index.json"
FIELDS = ("step", "minutes", "path")


def snapshot_dir(run_dir: str | Path) -> Path:
    return Path(run_dir) / "snapshots"


def read_index(run_dir: str | Path) -> list[dict]:
    """The run's snapshots in step order (``[]`` when it kept none); a bad index names its file."""
    path = snapshot_dir(run_dir) / INDEX
    if not path.is_file():
        return []
    try:
        entries = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e}); rerun train with snapshot_every to rewrite it") from e
    if not isinstance(entries, list) or any(not isinstance(e, dict) or set(e) != set(FIELDS) for e in entries):
        raise ValueError(f"{path}: expected a list of {{{', '.join(FIELDS)}}} entries")
    return sorted(entries, key=lambda e: e["step"])


def keep_snapshot(export, run_dir: str | Path, step: int, minutes: float) -> Path:
    """``export(folder)`` writes the deployable policy; record it in the index under ``step``."""
    folder = export(snapshot_dir(run_dir) / f"step_{step:06d}")
    entries = [e for e in read_index(run_dir) if e["step"] < step]
    entries.append({"step": int(step), "minutes": round(float(minutes), 4), "path": Path(folder).name})
    write_text_atomic(snapshot_dir(run_dir) / INDEX, json.dumps(entries, indent=2))
    return Path(folder)
