"""Atomic, resumable writes of finished episodes into a dataset folder (see ``format.py``).

Each episode is validated (shapes, dtypes, finite taxels/actions/proprio), written as a TensorDict
memmap folder under a temporary name, fsynced, and renamed to ``episodes/ep_<index>`` with one
``os.replace``. Readers only ever see whole episodes; a crash leaves at most a ``.tmp-*`` folder,
which the next writer removes. Episode indices are contiguous: the next index is the number of
finished episodes, so a resumed writer neither overwrites nor skips any.

This is the one way to bring your own recordings in (docs/dataset.md, "Your own data", has a
runnable example): write each episode, then ``finalize_dataset(root)`` for the split and the train
statistics. Write at least 2 episodes per task: the split holds one of every task out for testing,
and training refuses an empty train or test split.
"""
from __future__ import annotations

import os
import shutil
import uuid
import zlib
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from ..layout import TactileLayout, builtin_layout
from ..schema import SCHEMA_VERSION, VIEWS, check_tensor, tactile_frame
from . import format as fmt


def flatten_steps(steps, prefix: str = "") -> dict[str, torch.Tensor]:
    """A TensorDict or (nested) mapping of per-step tensors -> ``{"images/front": tensor, ...}``."""
    out = {}
    for key in steps.keys():
        value = steps[key]
        name = f"{prefix}{'/'.join(key) if isinstance(key, tuple) else key}"
        if hasattr(value, "keys"):
            out.update(flatten_steps(value, name + "/"))
        else:
            out[name] = torch.as_tensor(value)
    return out


class EpisodeWriter:
    """Creates (or reopens) a dataset folder and appends finished episodes to it.

    Usage: ``writer = EpisodeWriter(root, tasks=[...], control_dt=0.02, image_shape=(H, W, 3))``,
    ``writer.write(steps, task=..., success=True)`` per episode (>= 2 per task), then
    ``finalize_dataset(root)``; the result opens as ``DemoDataset(root)``.

    Args:
        root: dataset folder; created when missing.
        tasks: the task vocabulary; an episode's ``task_id`` is its index in this list. Reopening
            a folder with the stored list plus more tasks after it extends the stored list.
        control_dt: control period in seconds (the dataset's fps is ``1 / control_dt``).
        views: camera views stored per step.
        image_shape: ``(H, W, 3)`` of every stored image.
        layout: tactile layout of the recorded hand (default: the built-in one).
        instructions: optional task -> instruction; more can arrive with ``write``.

    Reopening a folder with a different configuration raises ``ValueError`` and changes nothing.
    """

    def __init__(
        self,
        root: str | Path,
        *,
        tasks: Sequence[str],
        control_dt: float,
        views: Sequence[str] = VIEWS,
        image_shape: Sequence[int] = (96, 96, 3),
        layout: TactileLayout | None = None,
        instructions: Mapping[str, str] | None = None,
    ) -> None:
        self.root = Path(root)
        layout = layout or builtin_layout()
        wanted = {
            "format": fmt.FORMAT_NAME,
            "schema_version": SCHEMA_VERSION,
            "tasks": list(tasks),
            "control_dt": float(control_dt),
            "fps": 1.0 / float(control_dt),
            "views": list(views),
            "image_shape": [int(s) for s in image_shape],
            "tactile_dtype": "float32",
            "layout": layout.to_dict(),
            "layout_fingerprint": layout.fingerprint(),
        }
        if len(wanted["image_shape"]) != 3 or wanted["image_shape"][2] != 3:
            raise ValueError(f"image_shape: expected (H, W, 3), got {tuple(image_shape)}")
        meta_path = self.root / fmt.META_FILE
        if meta_path.exists():
            meta = fmt.parse_json(meta_path, "dataset metadata")
            fmt.check_schema_version(meta, meta_path)
            meta = fmt.check_json(meta, meta_path, "dataset metadata", keys=fmt.META_KEYS)
            stored = meta.get("tasks")
            # New tasks may follow the stored ones: the ids of the episodes already written stay.
            extends = isinstance(stored, list) and stored == wanted["tasks"][: len(stored)]
            diff = [k for k, v in wanted.items() if meta.get(k) != v and not (k == "tasks" and extends)]
            if diff:
                details = "; ".join(f"{k}: stored {meta.get(k)!r}, requested {wanted[k]!r}" for k in diff if k != "layout")
                raise ValueError(f"{meta_path}: existing dataset has a different configuration ({details or 'layout'})")
            if stored != wanted["tasks"]:
                meta = {**meta, "tasks": wanted["tasks"]}
                fmt.write_json_atomic(meta_path, meta, seal=True)
            self.meta = meta
        else:
            (self.root / fmt.EPISODES_DIR).mkdir(parents=True, exist_ok=True)
            self.meta = {**wanted, "instructions": {}}
        for task, text in (instructions or {}).items():
            self._set_instruction(task, text)
        if not meta_path.exists():
            fmt.write_json_atomic(meta_path, self.meta, seal=True)
        self._clean_tmp()
        self.fields = fmt.step_fields(self.meta["views"], self.meta["image_shape"], tactile_frame(layout))

    # ---- bookkeeping -----------------------------------------------------------------------------
    @property
    def episodes_dir(self) -> Path:
        return self.root / fmt.EPISODES_DIR

    def num_episodes(self) -> int:
        """Finished episodes: the ``ep_*`` folders (temporary folders do not count)."""
        return sum(1 for p in self.episodes_dir.iterdir() if p.name.startswith("ep_"))

    def _clean_tmp(self) -> None:
        # Leftovers of a killed writer; never a finished episode (those carry an ep_ name).
        for p in self.episodes_dir.iterdir():
            if p.name.startswith(fmt.TMP_PREFIX):
                shutil.rmtree(p, ignore_errors=True)

    def _set_instruction(self, task: str, text: str) -> None:
        if task not in self.meta["tasks"]:
            raise ValueError(f"task: {task!r} is not one of the dataset's tasks {self.meta['tasks']}")
        known = self.meta["instructions"].get(task)
        if known is not None and known != text:
            raise ValueError(f"instruction of task {task!r}: stored {known!r}, got {text!r}")
        if known is None:
            self.meta["instructions"][task] = str(text)
            if (self.root / fmt.META_FILE).exists():
                fmt.write_json_atomic(self.root / fmt.META_FILE, self.meta, seal=True)

    # ---- writing ---------------------------------------------------------------------------------
    def _validate(self, steps) -> dict[str, torch.Tensor]:
        given = flatten_steps(steps)
        out = {}
        for name, (shape, dtype) in self.fields.items():
            if name not in given:
                if name == "score":
                    continue
                raise ValueError(f"episode: missing field {name!r}; expected {sorted(self.fields)}")
            x, want = given[name], getattr(torch, dtype)
            if want == torch.uint8 and x.dtype != want:
                raise ValueError(f"episode field {name}: expected dtype torch.uint8, got {x.dtype}")
            x = x.to(want)
            check_tensor(f"episode field {name}", x, shape, batch_dims=1, finite=name in fmt.FINITE_FIELDS)
            out[name] = x.contiguous()
        lengths = {name: x.shape[0] for name, x in out.items()}
        if len(set(lengths.values())) != 1:
            raise ValueError(f"episode: fields disagree on the number of steps: {lengths}")
        length = next(iter(lengths.values()))
        if length == 0:
            raise ValueError("episode: expected at least one step, got 0")
        if "score" not in out:
            out["score"] = torch.zeros(length)
        return out

    def write(
        self,
        steps,
        *,
        task: str,
        success: bool,
        score: float | None = None,
        setting: str = "standard",
        instruction: str | None = None,
        seed: int | None = None,
        extra: Mapping | None = None,
    ) -> int:
        """Validate and atomically store one finished episode; return its index.

        ``steps`` maps ``tactile`` (T, 5, 120, 3), ``proprio`` (T, 18), ``action`` (T, 18),
        optional ``score`` (T,) and ``("images", view)`` (T, H, W, 3) uint8 to tensors (a TensorDict,
        a nested dict or a flat dict with ``"images/<view>"`` keys).
        """
        if task not in self.meta["tasks"]:
            raise ValueError(f"task: {task!r} is not one of the dataset's tasks {self.meta['tasks']}")
        if instruction is not None:
            self._set_instruction(task, instruction)
        data = self._validate(steps)
        index = self.num_episodes()
        final = self.episodes_dir / fmt.episode_name(index)
        if final.exists():
            raise ValueError(f"{final}: episode folder already exists; the dataset's episodes are not contiguous")
        tmp = self.episodes_dir / f"{fmt.TMP_PREFIX}{index:06d}-{uuid.uuid4().hex[:8]}"
        length = int(data["tactile"].shape[0])
        td = TensorDict(
            {
                **{k: v for k, v in data.items() if "/" not in k},
                "images": TensorDict({k.split("/")[1]: v for k, v in data.items() if "/" in k}, batch_size=[length]),
            },
            batch_size=[length],
        )
        try:
            td.memmap_(tmp)
            files = {}
            for name, x in data.items():
                arr = x.numpy()
                files[name] = {
                    "shape": list(arr.shape),
                    "dtype": str(arr.dtype),
                    "nbytes": int(arr.nbytes),
                    "crc32": zlib.crc32(np.ascontiguousarray(arr).data) & 0xFFFFFFFF,
                }
            final_score = float(data["score"][-1]) if score is None else float(score)
            info = {
                "schema_version": SCHEMA_VERSION,
                "episode": index,
                "task": task,
                "task_id": self.meta["tasks"].index(task),
                "setting": setting,
                "length": length,
                "score": final_score,
                "success": bool(success),
                "seed": seed,
                "files": files,
                "extra": dict(extra or {}),
            }
            fmt.write_json_atomic(tmp / fmt.EPISODE_FILE, info, seal=True)
            _fsync_tree(tmp)
            os.replace(tmp, final)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return index


def _fsync_tree(folder: Path) -> None:
    """Flush every file of ``folder`` to disk, so the rename never publishes unwritten data."""
    for dirpath, _, filenames in os.walk(folder):
        for name in filenames:
            fd = os.open(os.path.join(dirpath, name), os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
