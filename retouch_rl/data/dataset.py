"""``DemoDataset``: a memory-mapped demonstration folder with its metadata, split and statistics.

Opening a dataset reads only JSON and checks every episode file's size; the arrays are mapped
lazily (``np.memmap``) and never loaded whole. The first time a process maps an episode its
files' crc32 are checked (one read of the episode), so corrupt bytes fail the first use, in
training too, not only ``verify``. Nothing is ever unpickled: episodes are mapped from the fields
``episode.json`` lists, never through TensorDict's own metadata. Bad input raises ``ValueError``
naming the file: a truncated or corrupt episode, a schema-version mismatch, a tactile layout that
differs from the model's, NaN in stored taxels/actions/proprio (found by ``verify`` and by the
statistics pass), a stale split, invalid statistics.
"""
from __future__ import annotations

import os
import zlib
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tensordict import MemoryMappedTensor, TensorDict

from ..layout import TactileLayout
from ..schema import tactile_frame
from . import format as fmt
from .split import PAPER_TEST_FRACTION, SPLIT_KEYS, Split, make_split
from .stats import STATS_FILE_KEYS, DatasetStats, compute_stats, is_older_cache


@dataclass(frozen=True)
class EpisodeInfo:
    index: int
    task: str
    task_id: int
    setting: str
    length: int
    score: float
    success: bool
    seed: int | None
    path: Path
    files: dict


@dataclass(frozen=True)
class DatasetMeta:
    """What a recipe needs to know about a dataset without reading its arrays."""

    schema_version: int
    tasks: tuple[str, ...]
    instructions: dict[str, str]
    control_dt: float
    fps: float
    views: tuple[str, ...]
    image_shape: tuple[int, int, int]
    layout: TactileLayout
    layout_fingerprint: str
    episode_lengths: tuple[int, ...]
    episode_tasks: tuple[str, ...]

    def instruction(self, task: str) -> str:
        return self.instructions.get(task, task)


class DemoDataset:
    """A demonstration dataset folder (see ``format.py``).

    Args:
        root: the dataset folder.
        layout: the model's tactile layout; a dataset recorded with another layout is rejected.
        max_open_episodes: episodes whose memmaps stay open at once (an LRU bounds file handles;
            default: what half the process's open-file limit allows, at most 512).
    """

    def __init__(self, root: str | Path, *, layout: TactileLayout | None = None, max_open_episodes: int | None = None) -> None:
        if root is None or str(root) == "":
            raise ValueError("dataset root: expected a folder path, got none")
        self.root = Path(root)
        if not self.root.is_dir():
            raise ValueError(f"{self.root}: dataset folder does not exist")
        meta_path = self.root / fmt.META_FILE
        raw = fmt.parse_json(meta_path, "dataset metadata")
        fmt.check_schema_version(raw, meta_path)  # first: another version's keys are not corruption
        raw = fmt.check_json(raw, meta_path, "dataset metadata", keys=fmt.META_KEYS)
        layout_stored = _stored_layout(raw, meta_path)
        self.episodes = self._scan_episodes(raw, layout_stored)
        self.meta = DatasetMeta(
            schema_version=raw["schema_version"],
            tasks=tuple(raw["tasks"]),
            instructions=dict(raw.get("instructions", {})),
            control_dt=float(raw["control_dt"]),
            fps=float(raw["fps"]),
            views=tuple(raw["views"]),
            image_shape=tuple(raw["image_shape"]),
            layout=layout_stored,
            layout_fingerprint=raw["layout_fingerprint"],
            episode_lengths=tuple(e.length for e in self.episodes),
            episode_tasks=tuple(e.task for e in self.episodes),
        )
        if layout is not None:
            self.check_layout(layout)
        self._open: OrderedDict[int, dict[str, np.memmap]] = OrderedDict()
        if max_open_episodes is None:  # every mapped file holds a descriptor
            max_open_episodes = min(512, _fd_limit() // (2 * len(fmt.step_fields(self.meta.views))))
        self._max_open = max(1, int(max_open_episodes))
        self._checked: set[int] = set()  # episodes whose crc32 this process has checked
        self._split: Split | None = None
        self._stats: DatasetStats | None = None

    # ---- episodes --------------------------------------------------------------------------------
    def _scan_episodes(self, raw: dict, layout: TactileLayout) -> list[EpisodeInfo]:
        folder = self.root / fmt.EPISODES_DIR
        names = sorted(p.name for p in folder.iterdir() if p.name.startswith("ep_")) if folder.is_dir() else []
        fields = fmt.step_fields(raw["views"], raw["image_shape"], tactile_frame(layout))
        episodes = []
        for i, name in enumerate(names):
            if name != fmt.episode_name(i):
                raise ValueError(f"{folder / fmt.episode_name(i)}: missing episode (found {name} instead); episodes must be contiguous")
            episodes.append(_read_episode(folder / name, i, raw["tasks"], fields))
        return episodes

    def __len__(self) -> int:
        return len(self.episodes)

    @property
    def num_steps(self) -> int:
        return sum(self.meta.episode_lengths)

    @property
    def layout(self) -> TactileLayout:
        return self.meta.layout

    def arrays(self, index: int) -> dict[str, np.memmap]:
        """Read-only memmaps of episode ``index``: ``tactile`` (T,F,N,3) (``(T,5,120,3)`` for the built-in
        hand), ``proprio``/``action``
        (T,18), ``score`` (T,), ``images/<view>`` (T,H,W,3) uint8. The first call per episode
        checks every file's crc32."""
        if index in self._open:
            self._open.move_to_end(index)
            return self._open[index]
        ep = self.episodes[index]
        maps = _map_episode(ep)
        if index not in self._checked:
            _check_crc(ep, maps)
            self._checked.add(index)
        self._open[index] = maps
        if len(self._open) > self._max_open:
            self._open.popitem(last=False)
        return maps

    def episode_td(self, index: int) -> TensorDict:
        """Episode ``index`` as a memory-mapped TensorDict (``images`` nested), built from the files
        ``episode.json`` lists: TensorDict's own ``meta.json`` is never read, so nothing unpickles."""
        self.arrays(index)  # crc32 on first use, like every other reader
        ep = self.episodes[index]
        fields, images = {}, {}
        for name, f in ep.files.items():
            t = MemoryMappedTensor.from_filename(fmt.field_file(ep.path, name), dtype=getattr(torch, f["dtype"]), shape=torch.Size(f["shape"]))
            if name.startswith("images/"):
                images[name.split("/", 1)[1]] = t
            else:
                fields[name] = t
        return TensorDict({**fields, "images": TensorDict(images, batch_size=[ep.length])}, batch_size=[ep.length])

    def bytes_on_disk(self) -> int:
        return sum(f.stat().st_size for f in self.root.rglob("*") if f.is_file())

    # ---- checks ----------------------------------------------------------------------------------
    def check_layout(self, layout: TactileLayout) -> None:
        if layout.fingerprint() != self.meta.layout_fingerprint:
            raise ValueError(
                f"{self.root / fmt.META_FILE}: the dataset's tactile layout differs from the model's: "
                f"{self.meta.layout.difference(layout)}"
            )

    def verify(self) -> None:
        """Full scan: no unknown file in any episode folder, every file's crc32, finiteness of taxels,
        actions and proprio."""
        for ep in self.episodes:
            _check_no_unknown_files(ep)
            maps = _map_episode(ep)  # checked here whether or not an earlier use checked it
            _check_crc(ep, maps)
            self._checked.add(ep.index)
            _check_finite(ep, maps)

    # ---- split and statistics --------------------------------------------------------------------
    @property
    def split(self) -> Split:
        """The stored split; a dataset without one gets the default split, saved when writable."""
        if self._split is None:
            path = self.root / fmt.SPLIT_FILE
            if path.exists():
                split = Split.from_dict(fmt.read_json(path, "split", keys=SPLIT_KEYS), path)
                stored = sorted(split.train + split.test)
                if stored != list(range(len(self))):
                    raise ValueError(
                        f"{path}: stale split: it covers {len(stored)} episodes but the dataset has {len(self)}; "
                        "rerun the collection to its end or call retouch_rl.data.finalize_dataset(root)"
                    )
            else:
                split = make_split(self.meta.episode_tasks, PAPER_TEST_FRACTION, seed=0)
                _try_write(path, split.to_dict())
            self._split = split
        return self._split

    @property
    def split_id(self) -> str:
        return self.split.split_id

    @property
    def stats(self) -> DatasetStats:
        """Train-split statistics, cached in ``stats.json`` for the current ``split_id``."""
        if self._stats is None:
            path = self.root / fmt.STATS_FILE
            stats = None
            if path.exists():
                d = fmt.read_json(path, "statistics", keys=STATS_FILE_KEYS)
                if d.get("split_id") == self.split_id and not is_older_cache(d):
                    stats = DatasetStats.from_dict(d, path)
            if stats is None:  # none yet, another split's, or an older version's: recompute
                stats = self.compute_stats()
                _try_write(path, stats.to_dict())
            self._stats = stats
        return self._stats

    def compute_stats(self) -> DatasetStats:
        """Stream the train episodes into statistics; every episode is checked for NaN on the way."""
        for i in self.split.test:
            _check_finite(self.episodes[i], self.arrays(i))

        def train_arrays():
            for i in self.split.train:
                maps = self.arrays(i)
                _check_finite(self.episodes[i], maps)
                yield maps

        if not self.split.train:
            raise ValueError(f"{self.root / fmt.SPLIT_FILE}: the train split is empty")
        return compute_stats(train_arrays(), self.split_id)


def finalize_dataset(root: str | Path, *, test_fraction: float = PAPER_TEST_FRACTION, seed: int = 0) -> DemoDataset:
    """(Re)write ``split.json`` and ``stats.json`` for the episodes now in ``root``."""
    root = Path(root)
    ds = DemoDataset(root)
    split = make_split(ds.meta.episode_tasks, test_fraction, seed)
    fmt.write_json_atomic(root / fmt.SPLIT_FILE, split.to_dict(), seal=True)
    ds._split, ds._stats = split, None
    fmt.write_json_atomic(root / fmt.STATS_FILE, ds.compute_stats().to_dict(), seal=True)
    return DemoDataset(root)


def read_episode_json(path: Path) -> dict:
    """``episode.json`` of the episode folder ``path``, checked against its sha256 and key set."""
    return fmt.read_json(path / fmt.EPISODE_FILE, "episode metadata (truncated or corrupt episode)", keys=fmt.EPISODE_KEYS)


def _read_episode(path: Path, index: int, tasks: list[str], fields: dict) -> EpisodeInfo:
    info = read_episode_json(path)
    files = info.get("files", {})
    missing = sorted(set(fields) - set(files))
    if missing:
        raise ValueError(f"{path / fmt.EPISODE_FILE}: corrupt episode: no entry for fields {missing}")
    length = int(info.get("length", -1))
    for name, (shape, dtype) in fields.items():
        f = files[name]
        want_shape = [length, *shape]
        if f["shape"] != want_shape or f["dtype"] != dtype:
            raise ValueError(f"{fmt.field_file(path, name)}: corrupt episode: stored {f['dtype']}{f['shape']}, expected {dtype}{want_shape}")
        file = fmt.field_file(path, name)
        size = os.path.getsize(file) if file.exists() else None
        if size != f["nbytes"]:
            raise ValueError(f"{file}: truncated or corrupt episode: {size} bytes on disk, expected {f['nbytes']}")
    if info.get("task") not in tasks:
        raise ValueError(f"{path / fmt.EPISODE_FILE}: task {info.get('task')!r} is not one of the dataset's tasks {tasks}")
    return EpisodeInfo(
        index=index,
        task=info["task"],
        task_id=tasks.index(info["task"]),
        setting=info.get("setting", "standard"),
        length=length,
        score=float(info.get("score", 0.0)),
        success=bool(info.get("success", False)),
        seed=info.get("seed"),
        path=path,
        files={k: files[k] for k in fields},
    )


def _stored_layout(raw: dict, meta_path: Path) -> TactileLayout:
    """The dataset's layout; it must still hash to the fingerprint stored beside it."""
    try:
        layout = TactileLayout.from_dict(raw["layout"])
    except ValueError as e:
        raise ValueError(f"{meta_path}: {e}") from None
    if layout.fingerprint() != raw.get("layout_fingerprint"):
        raise ValueError(f"{meta_path}: corrupt dataset metadata: the stored layout hashes to {layout.fingerprint()}, "
                         f"its layout_fingerprint says {raw.get('layout_fingerprint')!r}")
    return layout


def _map_episode(ep: EpisodeInfo) -> dict[str, np.memmap]:
    return {name: np.memmap(fmt.field_file(ep.path, name), dtype=f["dtype"], mode="r", shape=tuple(f["shape"]))
            for name, f in ep.files.items()}


def _check_crc(ep: EpisodeInfo, maps: dict[str, np.ndarray]) -> None:
    for name, f in ep.files.items():
        crc = zlib.crc32(np.ascontiguousarray(maps[name]).data) & 0xFFFFFFFF
        if crc != f["crc32"]:
            raise ValueError(f"{fmt.field_file(ep.path, name)}: corrupt episode data (crc32 {crc:08x}, expected {f['crc32']:08x})")


def _check_no_unknown_files(ep: EpisodeInfo) -> None:
    """An episode folder holds its field files, ``episode.json`` and TensorDict's metadata, nothing
    else: an extra file (a planted pickle, a stray copy) is reported, never read."""
    expected = {fmt.EPISODE_FILE, fmt.TENSORDICT_META}
    for name in ep.files:
        expected.add(fmt.field_file(Path(), name).as_posix())
        if "/" in name:
            expected.add(f"{name.rsplit('/', 1)[0]}/{fmt.TENSORDICT_META}")
    folders = {Path(e).parent.as_posix() for e in expected} - {"."}
    for p in sorted(ep.path.rglob("*")):
        rel = p.relative_to(ep.path).as_posix()
        if rel not in (folders if p.is_dir() and not p.is_symlink() else expected):
            raise ValueError(f"{p}: unknown file in episode folder {ep.path.name} (expected only {sorted(expected)})")


def _check_finite(ep: EpisodeInfo, maps: dict[str, np.ndarray]) -> None:
    for name in fmt.FINITE_FIELDS:
        bad = int((~np.isfinite(maps[name])).sum())
        if bad:
            raise ValueError(f"{fmt.field_file(ep.path, name)}: {bad} NaN/inf values in stored {name} of episode {ep.index}")


def _fd_limit() -> int:
    try:
        import resource

        return int(resource.getrlimit(resource.RLIMIT_NOFILE)[0])
    except (ImportError, ValueError, OSError):
        return 1024


def _try_write(path: Path, data: dict) -> None:
    # Derived files (split, stats) are a cache of pure functions of the data: a read-only
    # dataset still opens, it just recomputes them.
    try:
        fmt.write_json_atomic(path, data, seal=True)
    except OSError:
        pass
