"""The on-disk layout of a retouch-rl demonstration dataset (schema version ``SCHEMA_VERSION``).

A dataset is a folder::

    <root>/meta.json                  schema version, tasks, instructions, control rate, views,
                                      image shape, tactile layout (+ fingerprint)
    <root>/split.json                 the seed-fixed train/test episode lists and their split id
    <root>/stats.json                 normalization statistics of the train split
    <root>/episodes/ep_000000/        one finished episode: a TensorDict memmap folder
        tactile.memmap                (T, 5, 120, 3) float32, N
        proprio.memmap                (T, 18) float32, rad
        action.memmap                 (T, 18) float32, rad, absolute joint targets
        score.memmap                  (T,) float32, rubric credit earned so far
        images/<view>.memmap          (T, H, W, 3) uint8, one per view
        meta.json, images/meta.json   TensorDict's own memmap metadata
        episode.json                  task, setting, length, final score/success, per-file bytes+crc32

An episode folder is built under a temporary name and renamed into place with one ``os.replace``,
so a crash never leaves a half-written episode under an ``ep_*`` name. Temporary folders start
with ``.tmp-`` and are ignored by readers.
"""
from __future__ import annotations

import json
from pathlib import Path

from retouch_rl.atomic import write_text_atomic
from ..schema import SCHEMA_VERSION, STATE_DIM, TACTILE_FRAME, VIEWS

FORMAT_NAME = "retouch-rl demonstrations"
META_FILE = "meta.json"
SPLIT_FILE = "split.json"
STATS_FILE = "stats.json"
EPISODES_DIR = "episodes"
EPISODE_FILE = "episode.json"
TMP_PREFIX = ".tmp-"

# Per-step fields of an episode: name -> (per-step shape, numpy dtype). Images are added per view.
STEP_FIELDS: dict[str, tuple[tuple[int, ...], str]] = {
    "tactile": (TACTILE_FRAME, "float32"),
    "proprio": ((STATE_DIM,), "float32"),
    "action": ((STATE_DIM,), "float32"),
    "score": ((), "float32"),
}
# Fields that must be finite: NaN here would poison normalization stats and the losses.
FINITE_FIELDS = ("tactile", "proprio", "action")


def image_field(view: str) -> str:
    return f"images/{view}"


def step_fields(views=VIEWS, image_shape=(96, 96, 3)) -> dict[str, tuple[tuple[int, ...], str]]:
    """Every per-step field of an episode, with its per-step shape and numpy dtype."""
    fields = dict(STEP_FIELDS)
    for v in views:
        fields[image_field(v)] = (tuple(image_shape), "uint8")
    return fields


def episode_name(index: int) -> str:
    return f"ep_{index:06d}"


def field_file(episode_dir: Path, field: str) -> Path:
    """The memmap file TensorDict writes for ``field`` (nested keys become sub-folders)."""
    return episode_dir / (field + ".memmap")


def read_json(path: Path, what: str) -> dict:
    """Parse a JSON file, turning a missing or corrupt file into a ValueError naming it."""
    try:
        with open(path) as f:
            data = json.load(f)
    except FileNotFoundError:
        raise ValueError(f"{path}: missing {what}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: corrupt {what} ({e})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: corrupt {what} (expected a JSON object)")
    return data


def write_json_atomic(path: Path, data: dict) -> None:
    """Write ``data`` to ``path`` through a temporary file and ``os.replace``."""
    write_text_atomic(path, json.dumps(data, indent=1, sort_keys=True), prefix=TMP_PREFIX)


def check_schema_version(meta: dict, path: Path) -> None:
    found = meta.get("schema_version")
    if found != SCHEMA_VERSION:
        raise ValueError(
            f"{path}: schema version mismatch: the dataset has schema_version={found!r}, this "
            f"retouch-rl reads schema_version={SCHEMA_VERSION}; re-collect or convert the dataset"
        )
