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
        meta.json, images/meta.json   TensorDict's own memmap metadata (never read back: readers map
                                      the fields listed in episode.json, so no file can unpickle)
        episode.json                  task, setting, length, final score/success, per-file bytes+crc32

An episode folder is built under a temporary name and renamed into place with one ``os.replace``,
so a crash never leaves a half-written episode under an ``ep_*`` name. Temporary folders start
with ``.tmp-`` and are ignored by readers.

The JSON files retouch-rl writes carry ``"sha256"``, the digest of their other content
(``json_digest``): a flipped byte that still parses (a digit of ``fps``, of a statistic) is found
when the file is read. A file written before these digests has none and is read as it is, as long
as it holds only the keys its writer knew.
"""
from __future__ import annotations

import json
from collections.abc import Collection
from pathlib import Path

from retouch_rl.atomic import write_text_atomic
from retouch_rl.integrity import DIGEST_KEY, json_digest

from ..schema import SCHEMA_VERSION, STATE_DIM, TACTILE_FRAME, VIEWS

FORMAT_NAME = "retouch-rl demonstrations"
META_FILE = "meta.json"
SPLIT_FILE = "split.json"
STATS_FILE = "stats.json"
EPISODES_DIR = "episodes"
EPISODE_FILE = "episode.json"
TMP_PREFIX = ".tmp-"

# Every key a writer of this schema version puts in meta.json and episode.json.
META_KEYS = ("format", "schema_version", "tasks", "control_dt", "fps", "views", "image_shape", "tactile_dtype",
             "layout", "layout_fingerprint", "instructions")
EPISODE_KEYS = ("schema_version", "episode", "task", "task_id", "setting", "length", "score", "success", "seed",
                "files", "extra")
# TensorDict's own metadata beside the memmaps: expected in an episode folder, never read.
TENSORDICT_META = "meta.json"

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


def step_fields(views=VIEWS, image_shape=(96, 96, 3), tactile=TACTILE_FRAME) -> dict[str, tuple[tuple[int, ...], str]]:
    """Every per-step field of an episode, with its per-step shape and numpy dtype; ``tactile`` is the
    recorded hand's ``(F, N, 3)`` frame (``schema.tactile_frame(layout)``)."""
    fields = {**STEP_FIELDS, "tactile": (tuple(tactile), STEP_FIELDS["tactile"][1])}
    for v in views:
        fields[image_field(v)] = (tuple(image_shape), "uint8")
    return fields


def episode_name(index: int) -> str:
    return f"ep_{index:06d}"


def field_file(episode_dir: Path, field: str) -> Path:
    """The memmap file TensorDict writes for ``field`` (nested keys become sub-folders)."""
    return episode_dir / (field + ".memmap")


def read_json(path: Path, what: str, keys: Collection[str] | None = None) -> dict:
    """Parse a JSON object, turning a missing, unreadable or corrupt file into a ValueError naming it.

    A stored ``"sha256"`` must match the content (it is removed from the result). ``keys``: the
    keys the file may hold; any other one is refused (a flipped byte in a key name, or a file
    from another writer).
    """
    return check_json(parse_json(path, what), path, what, keys)


def parse_json(path: Path, what: str) -> dict:
    """The JSON object in ``path`` as stored (digest unchecked: see ``check_json``)."""
    try:
        with open(path, "rb") as f:
            data = json.loads(f.read().decode("utf-8"))
    except FileNotFoundError:
        raise ValueError(f"{path}: missing {what}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: corrupt {what} ({_one_line(e)})") from None
    except OSError as e:
        raise ValueError(f"{path}: cannot read {what} ({e.strerror or type(e).__name__})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: corrupt {what} (expected a JSON object)")
    return data


def check_json(data: dict, path: Path, what: str, keys: Collection[str] | None = None) -> dict:
    """``data`` read from ``path`` without its digest, after checking the digest and the key set."""
    if DIGEST_KEY in data:
        if data[DIGEST_KEY] != json_digest(data):
            raise ValueError(f"{path}: corrupt {what}: its content does not match its stored sha256 (edited or corrupted)")
        data = {k: v for k, v in data.items() if k != DIGEST_KEY}
    if keys is not None:
        unknown = sorted(set(data) - set(keys))
        if unknown:
            raise ValueError(f"{path}: corrupt {what}: unknown keys {unknown}; expected only {sorted(keys)}")
    return data


def write_json_atomic(path: Path, data: dict, seal: bool = False) -> None:
    """Write ``data`` to ``path`` through a temporary file and ``os.replace``; ``seal`` adds its
    ``"sha256"`` (``read_json`` checks it)."""
    if seal:
        data = {**{k: v for k, v in data.items() if k != DIGEST_KEY}, DIGEST_KEY: json_digest(data)}
    write_text_atomic(path, json.dumps(data, indent=1, sort_keys=True), prefix=TMP_PREFIX)


def _one_line(err: Exception) -> str:
    return " ".join(str(err).split())


def check_schema_version(meta: dict, path: Path) -> None:
    found = meta.get("schema_version")
    if found != SCHEMA_VERSION:
        raise ValueError(
            f"{path}: schema version mismatch: the dataset has schema_version={found!r}, this "
            f"retouch-rl reads schema_version={SCHEMA_VERSION}; re-collect or convert the dataset"
        )
