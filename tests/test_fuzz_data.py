"""Seeded fuzzing of the stored data: truncated files, flipped bytes and crafted pickles in a
dataset and in a LeRobot export. Every case ends in a ValueError that names the damaged file, no
pickle ever runs, and reading changes no file (the folder hashes the same before and after)."""
from __future__ import annotations

import hashlib
import json
import os
import pickle
import shutil
import zlib
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from retouch_rl.data import DemoDataset, write_synthetic_dataset
from retouch_rl.data.lerobot_format import export_lerobot, import_lerobot

MARKER = Path("/tmp/retouch_rl_fuzz_pickle_ran")
OPS = ("truncate", "flip", "digit", "pickle")


class Payload:
    def __reduce__(self):
        return (os.system, (f"touch {MARKER}",))


PICKLE = pickle.dumps(Payload())

DATASET_FILES = [
    "meta.json", "split.json", "stats.json",
    "episodes/ep_000000/episode.json", "episodes/ep_000001/tactile.memmap", "episodes/ep_000001/action.memmap",
    "episodes/ep_000002/proprio.memmap", "episodes/ep_000002/score.memmap", "episodes/ep_000000/images/front.memmap",
]
LEROBOT_FILES = [
    "meta/info.json", "meta/stats.json", "meta/tasks.parquet", "meta/episodes/chunk-000/file-000.parquet",
    "data/chunk-000/file-000.parquet", "meta/retouch_rl_checksums.json",
]


def cases(files: list[str]) -> list[tuple[str, str]]:
    """Every op on every file; digit changes only where there is text."""
    return [(rel, op) for rel in files for op in OPS if op != "digit" or rel.endswith(".json")]


def digest(root: Path) -> dict[str, str]:
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*")) if p.is_file()}


def damage(path: Path, op: str, rng: np.random.Generator) -> None:
    data = path.read_bytes()
    if op == "truncate":
        path.write_bytes(data[: int(rng.integers(0, len(data)))])
    elif op == "flip":  # in a text file the flipped byte stays ASCII, so the file still decodes
        out = bytearray(data)
        i = int(rng.integers(len(out)))
        out[i] ^= int(rng.integers(1, 128 if path.suffix == ".json" else 256))
        path.write_bytes(bytes(out))
    elif op == "digit":  # one digit changed: the file parses, and says something else
        out = bytearray(data)
        digits = [i for i, b in enumerate(out) if chr(b).isdigit()]
        i = digits[int(rng.integers(len(digits)))]
        out[i] = ord(str((int(chr(out[i])) + int(rng.integers(1, 10))) % 10))
        path.write_bytes(bytes(out))
    else:  # a pickle in the file's place, padded to its size so that only content checks can tell
        path.write_bytes(PICKLE + b"\0" * max(0, len(data) - len(PICKLE)))


def same_json(a: bytes, b: bytes) -> bool:
    """A flip that leaves the parsed content equal (``1e-06`` -> ``1E-06``, a space -> a tab) is harmless."""
    try:
        return json.loads(a) == json.loads(b)
    except (ValueError, UnicodeDecodeError):
        return False


def read_everything(root: Path) -> None:
    ds = DemoDataset(root)
    ds.split, ds.stats
    ds.verify()
    for e in range(len(ds)):
        ds.episode_td(e)


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    root = tmp_path_factory.mktemp("fuzz")
    ds = write_synthetic_dataset(root / "d", num_episodes=3, image_size=8, min_length=6, max_length=9, test_fraction=0.34)
    return ds.root, export_lerobot(ds, root / "lerobot", data_files_size_in_mb=0.01)


@pytest.mark.parametrize("rel, op", cases(DATASET_FILES))
def test_damaged_dataset_file_is_named_and_nothing_changes(pristine, tmp_path, rel, op):
    root = tmp_path / "d"
    shutil.copytree(pristine[0], root)
    rng = np.random.default_rng(zlib.crc32(f"{rel}/{op}".encode()))
    original = (root / rel).read_bytes()
    damage(root / rel, op, rng)
    before = digest(root)
    MARKER.unlink(missing_ok=True)
    if rel.endswith(".json") and same_json(original, (root / rel).read_bytes()):
        read_everything(root)  # the flip did not change what the file says
    else:
        with pytest.raises(ValueError) as err:
            read_everything(root)
        assert rel in str(err.value) and "\n" not in str(err.value), str(err.value)
    assert digest(root) == before, "reading a damaged dataset changed its files"
    assert not MARKER.exists(), "a crafted pickle ran"


@pytest.mark.parametrize("rel, op", cases(LEROBOT_FILES))
def test_damaged_lerobot_file_is_named_and_the_import_leaves_nothing(pristine, tmp_path, rel, op):
    src = tmp_path / "lerobot"
    shutil.copytree(pristine[1], src)
    rng = np.random.default_rng(zlib.crc32(f"{rel}/{op}".encode()))
    damage(src / rel, op, rng)
    before = digest(src)
    MARKER.unlink(missing_ok=True)
    with pytest.raises(ValueError) as err:
        import_lerobot(src, tmp_path / "dst")
    assert rel in str(err.value) and "\n" not in str(err.value), str(err.value)
    assert digest(src) == before and not (tmp_path / "dst").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tmp-")]
    assert not MARKER.exists(), "a crafted pickle ran"


@pytest.mark.parametrize("seed", range(6))
def test_a_flipped_png_byte_in_a_recording_without_checksums_is_named(pristine, tmp_path, seed):
    src = tmp_path / "lerobot"
    shutil.copytree(pristine[1], src)
    (src / "meta" / "retouch_rl_checksums.json").unlink()  # as a recording from elsewhere: only the decoder checks
    info = json.loads((src / "meta" / "info.json").read_text())
    del info["retouch_rl"]["checksums"]
    (src / "meta" / "info.json").write_text(json.dumps(info))
    rng = np.random.default_rng(seed)
    rel = "data/chunk-000/file-000.parquet"
    table = pq.read_table(src / rel)
    key = f"observation.images.{['front', 'side', 'wrist'][seed % 3]}"
    cells = table[key].to_pylist()
    row = int(rng.integers(len(cells)))
    png = bytearray(cells[row]["bytes"])
    png[int(rng.integers(8, len(png)))] ^= int(rng.integers(1, 256))
    cells[row] = {"bytes": bytes(png), "path": None}
    i = table.column_names.index(key)
    pq.write_table(table.set_column(i, key, pa.array(cells, table.schema.field(i).type)), src / rel)
    before = digest(src)
    with pytest.raises(ValueError, match=rf"{rel}:{key}: "):
        import_lerobot(src, tmp_path / "dst")
    assert digest(src) == before and not (tmp_path / "dst").exists()
