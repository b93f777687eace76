"""Export to and import from the LeRobot dataset layout, v3.0, with pyarrow only (no ``lerobot``).

Layout written (and read)::

    meta/info.json                              codebase_version "v3.0", fps, features, path templates
    meta/stats.json                             per feature: min/max/mean/std/count/q01/q10/q50/q90/q99
    meta/tasks.parquet                          task_index + the task text (the pandas index column)
    meta/episodes/chunk-000/file-000.parquet    one row per episode: length, tasks, data file, frame range,
                                                and the episode's own stats as stats/<feature>/<stat>
    data/chunk-000/file-000.parquet             one row per frame, episodes back to back

Features: ``observation.images.<view>`` (dtype ``image``: PNG bytes in a ``{bytes, path}`` struct,
lossless), ``observation.state`` (18), ``observation.tactile`` (5, 120, 3, its own feature),
``action`` (18), ``score``, and LeRobot's ``timestamp``/``frame_index``/``episode_index``/``index``/
``task_index``. With ``video=True`` the views are ``video`` features instead: one MP4 per view and
data file under ``videos/<key>/chunk-XXX/file-YYY.mp4``, episodes back to back, located by the
``videos/<key>/*`` episode columns (lossless H.264 RGB; import decodes whatever ffmpeg reads).
retouch-rl's own metadata (task names, layout, split, per-episode score/success) rides along in
``info.json["retouch_rl"]`` and ``retouch_rl/*`` episode columns; a dataset without them (a real
recording) imports with defaults.

Statistics are LeRobot's set for ``observation.state``, ``observation.tactile`` and ``action``: the
quantiles are exact (``np.quantile``, linear) where LeRobot estimates them from histograms, and the
dataset-wide ones are taken over all frames where LeRobot averages the episodes' quantiles.

Integrity: an export also writes ``meta/retouch_rl_checksums.json``, the SHA-256 of every other
file, and import checks them before reading anything else, so a flipped byte is named by file.
Both directions build their result in a hidden ``.tmp-`` folder beside the target and rename it
into place at the end: a killed or failed run leaves no target (nothing that opens as a smaller
dataset), only the hidden folder, which the next run to the same target removes.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import uuid
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from ..layout import TactileLayout, builtin_layout
from ..schema import SCHEMA_VERSION, STATE_DIM, TACTILE_FRAME
from . import format as fmt
from .dataset import DemoDataset, finalize_dataset
from .episode_writer import EpisodeWriter, _fsync_tree
from .png import decode_png, encode_png
from .split import Split
from .video import PIX_FMT, VideoCursor, VideoWriter

CODEBASE_VERSION = "v3.0"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
CHECKSUMS = "meta/retouch_rl_checksums.json"
IMAGE_PREFIX = "observation.images."
STATE, TACTILE, ACTION, SCORE = "observation.state", "observation.tactile", "action", "score"
JOINTS = [f"arm_{i}" for i in range(6)] + [f"hand_{i}" for i in range(12)]
_IMAGE_TYPE = pa.struct([("bytes", pa.binary()), ("path", pa.string())])


def _features(ds: DemoDataset, video: bool) -> dict:
    h, w, c = ds.meta.image_shape
    scalar = lambda dtype: {"dtype": dtype, "shape": [1], "names": None}  # noqa: E731
    image = {"dtype": "image", "shape": [h, w, c], "names": ["height", "width", "channels"]}
    if video:
        image = {**image, "dtype": "video", "info": {
            "video.fps": ds.meta.fps, "video.height": h, "video.width": w, "video.channels": c, "video.codec": "h264",
            "video.pix_fmt": PIX_FMT, "video.is_depth_map": False, "has_audio": False}}
    return {
        **{IMAGE_PREFIX + v: image for v in ds.meta.views},
        STATE: {"dtype": "float32", "shape": [STATE_DIM], "names": JOINTS},
        TACTILE: {"dtype": "float32", "shape": list(TACTILE_FRAME), "names": ["finger", "taxel", "axis"]},
        ACTION: {"dtype": "float32", "shape": [STATE_DIM], "names": JOINTS},
        SCORE: scalar("float32"),
        "timestamp": scalar("float32"),
        "frame_index": scalar("int64"),
        "episode_index": scalar("int64"),
        "index": scalar("int64"),
        "task_index": scalar("int64"),
    }


def _fixed_list(x: np.ndarray, dtype=np.float32) -> pa.Array:
    """(N, *shape) -> nested fixed-size lists of ``dtype``, the parquet form of an ArrayND feature."""
    arr = pa.array(np.ascontiguousarray(x, dtype).reshape(-1))
    for d in reversed(x.shape[1:]):
        arr = pa.FixedSizeListArray.from_arrays(arr, d)
    return arr


def _from_list(col: pa.ChunkedArray | pa.Array, shape: Sequence[int], name: str) -> np.ndarray:
    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    for _ in shape:
        arr = arr.flatten()
    flat = arr.to_numpy(zero_copy_only=False).astype(np.float32)
    n = len(col)
    if flat.size != n * int(np.prod(shape)):
        raise ValueError(f"{name}: expected {n} x {tuple(shape)} values, got {flat.size}")
    return flat.reshape(n, *shape)


def _task_texts(ds: DemoDataset) -> list[str]:
    return [ds.meta.instruction(t) for t in ds.meta.tasks]


def _episode_table(ds: DemoDataset, e: int, start_index: int, video: bool) -> pa.Table:
    ep, a = ds.episodes[e], ds.arrays(e)
    n = ep.length
    cols = {}
    if not video:  # video frames live in videos/, not in the parquet rows
        cols = {IMAGE_PREFIX + v: pa.array([{"bytes": encode_png(np.asarray(img)), "path": None} for img in a[fmt.image_field(v)]], _IMAGE_TYPE) for v in ds.meta.views}
    cols.update(
        {
            STATE: _fixed_list(np.asarray(a["proprio"])),
            TACTILE: _fixed_list(np.asarray(a["tactile"])),
            ACTION: _fixed_list(np.asarray(a["action"])),
            SCORE: pa.array(np.asarray(a["score"], np.float32)),
            "timestamp": pa.array((np.arange(n) / ds.meta.fps).astype(np.float32)),
            "frame_index": pa.array(np.arange(n, dtype=np.int64)),
            "episode_index": pa.array(np.full(n, e, np.int64)),
            "index": pa.array(np.arange(start_index, start_index + n, dtype=np.int64)),
            "task_index": pa.array(np.full(n, ep.task_id, np.int64)),
        }
    )
    return pa.table(cols)


def _tasks_table(texts: list[str]) -> pa.Table:
    # pandas' to_parquet of a DataFrame indexed by the task text, as LeRobot writes it.
    pandas_meta = {
        "index_columns": ["__index_level_0__"],
        "column_indexes": [],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": None},
            {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode", "numpy_type": "object", "metadata": None},
        ],
    }
    table = pa.table({"task_index": pa.array(range(len(texts)), pa.int64()), "__index_level_0__": pa.array(texts, pa.string())})
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})


QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)  # LeRobot v3's q01, q10, q50, q90, q99
STAT_FEATURES = {STATE: "proprio", TACTILE: "tactile", ACTION: "action"}  # feature -> stored field
QUANTILE_NAMES = tuple(f"q{round(q * 100):02d}" for q in QUANTILES)
STAT_NAMES = ("min", "max", "mean", "std", "count", *QUANTILE_NAMES)
_QUANTILE_BLOCK_BYTES = 64 << 20  # float64 frames x columns held at once for the dataset-wide stats


def feature_stats(x: np.ndarray) -> dict[str, np.ndarray]:
    """LeRobot's statistics of the frames ``x`` ``(N, *shape)``, N >= 1: each of ``STAT_NAMES`` of
    ``shape`` over the N frames (``std`` the population one), except ``count``, ``(1,)``."""
    x = np.asarray(x, dtype=np.float64)
    q = np.quantile(x, QUANTILES, axis=0)
    moments = {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0), "count": np.array([len(x)])}
    return {**moments, **dict(zip(QUANTILE_NAMES, q))}


def dataset_stats(ds: DemoDataset, field: str) -> dict[str, np.ndarray]:
    """``feature_stats`` of stored ``field`` over every frame of ``ds``, exact.

    Quantiles need all frames at once, so the columns go in blocks that fit
    ``_QUANTILE_BLOCK_BYTES``: the tactile frames of a whole dataset do not fit in memory.
    """
    shape = ds.arrays(0)[field].shape[1:]
    width = int(np.prod(shape))
    step = max(1, _QUANTILE_BLOCK_BYTES // (8 * ds.num_steps))
    blocks = []
    for c in range(0, width, step):
        frames = [np.asarray(ds.arrays(e)[field]).reshape(ep.length, width)[:, c : c + step] for e, ep in enumerate(ds.episodes)]
        blocks.append(feature_stats(np.concatenate(frames)))  # (N, step): one block of columns, every frame
    out = {k: np.concatenate([b[k] for b in blocks]).reshape(shape) for k in STAT_NAMES if k != "count"}
    return {**out, "count": blocks[0]["count"]}


def _stats_json(stats: dict[str, dict[str, np.ndarray]]) -> dict:
    return {feature: {k: np.asarray(v).tolist() for k, v in d.items()} for feature, d in stats.items()}


def _episode_stats_columns(per_episode: list[dict[str, dict[str, np.ndarray]]]) -> dict[str, pa.Array]:
    """LeRobot v3's per-episode stats columns ``stats/<feature>/<stat>``, one row per episode."""
    cols = {}
    for feature in STAT_FEATURES:
        for k in STAT_NAMES:
            stacked = np.stack([e[feature][k] for e in per_episode])
            cols[f"stats/{feature}/{k}"] = _fixed_list(stacked, np.int64 if k == "count" else np.float64)
    return cols


def export_lerobot(
    dataset: DemoDataset | str | Path,
    out: str | Path,
    *,
    video: bool = False,
    data_files_size_in_mb: float = 100,
    chunks_size: int = 1000,
    robot_type: str = "retouch_sim_hand",
) -> Path:
    """Write ``dataset`` as a LeRobot v3.0 folder at ``out`` (which must not exist yet).

    ``video=False``: images as lossless PNG ``image`` features in the parquet rows; ``video=True``:
    one lossless MP4 per view and data file under ``videos/`` (LeRobot's usual ``video`` features).
    """
    ds = dataset if isinstance(dataset, DemoDataset) else DemoDataset(dataset)
    out = Path(out)
    _check_target(out, "export")
    tmp = _staging(out)
    try:
        _write_export(ds, tmp, video=video, data_files_size_in_mb=data_files_size_in_mb, chunks_size=chunks_size, robot_type=robot_type)
        _write_checksums(tmp)
        _publish(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def _check_target(target: Path, what: str) -> None:
    if target.exists() and (not target.is_dir() or any(target.iterdir())):
        raise ValueError(f"{target}: {what} target exists and is not an empty folder")


def _staging(target: Path) -> Path:
    """A fresh hidden folder beside ``target``; leftovers of killed runs to the same target go."""
    target.parent.mkdir(parents=True, exist_ok=True)
    for old in target.parent.glob(f"{fmt.TMP_PREFIX}{target.name}-*"):
        shutil.rmtree(old, ignore_errors=True)
    tmp = target.parent / f"{fmt.TMP_PREFIX}{target.name}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    return tmp


def _publish(tmp: Path, target: Path) -> None:
    """Flush ``tmp`` and rename it to ``target`` (absent or an empty folder) in one step."""
    _fsync_tree(tmp)
    os.replace(tmp, target)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _write_checksums(root: Path) -> None:
    files = {p.relative_to(root).as_posix(): _sha256(p) for p in sorted(root.rglob("*")) if p.is_file()}
    fmt.write_json_atomic(root / CHECKSUMS, {"algorithm": "sha256", "files": files}, seal=True)


def verify_checksums(root: str | Path) -> bool:
    """Check every file of the LeRobot folder ``root`` against ``meta/retouch_rl_checksums.json``;
    False when there is none (a recording from elsewhere). A changed, missing or unlisted file is a
    ``ValueError`` naming it."""
    root = Path(root)
    path = root / CHECKSUMS
    if not path.exists():
        return False
    manifest = fmt.read_json(path, "LeRobot export checksums", keys=("algorithm", "files"))
    files = manifest.get("files")
    if manifest.get("algorithm") != "sha256" or not isinstance(files, dict):
        raise ValueError(f"{path}: corrupt LeRobot export checksums (expected algorithm sha256 and a files mapping)")
    for rel, want in sorted(files.items()):
        f = root / rel
        if not f.is_file():
            raise ValueError(f"{f}: listed in {path} but missing")
        if _sha256(f) != want:
            raise ValueError(f"{f}: sha256 does not match the one in {path} (corrupted or replaced)")
    listed = set(files) | {CHECKSUMS}
    unlisted = sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file() and p.relative_to(root).as_posix() not in listed)
    if unlisted:
        raise ValueError(f"{root / unlisted[0]}: not listed in {path}; an export holds only the files it lists")
    return True


def _write_export(ds: DemoDataset, out: Path, *, video: bool, data_files_size_in_mb: float, chunks_size: int, robot_type: str) -> None:
    (out / "meta").mkdir(parents=True, exist_ok=True)
    episodes, episode_stats, writer, chunk, file, written, index = [], [], None, 0, 0, 0, 0
    videos: dict[str, VideoWriter] = {}
    h, w, _ = ds.meta.image_shape
    limit = data_files_size_in_mb * 1024 * 1024
    for e in range(len(ds)):
        table = _episode_table(ds, e, index, video)
        frame_bytes = ds.episodes[e].length * h * w * 3 * len(ds.meta.views) if video else 0
        if writer is not None and written + table.nbytes + frame_bytes > limit:
            writer.close()
            for vw in videos.values():
                vw.close()
            writer, written, videos = None, 0, {}
            file += 1
            chunk, file = (chunk + 1, 0) if file >= chunks_size else (chunk, file)
        if writer is None:
            path = out / DATA_PATH.format(chunk_index=chunk, file_index=file)
            path.parent.mkdir(parents=True, exist_ok=True)
            writer = pq.ParquetWriter(path, table.schema)
            if video:
                videos = {v: VideoWriter(out / VIDEO_PATH.format(video_key=IMAGE_PREFIX + v, chunk_index=chunk, file_index=file), h, w, ds.meta.fps)
                          for v in ds.meta.views}
        writer.write_table(table)
        written += table.nbytes + frame_bytes
        video_cols = {}
        for v, vw in videos.items():
            key = IMAGE_PREFIX + v
            start = vw.frames / ds.meta.fps
            vw.append(np.asarray(ds.arrays(e)[fmt.image_field(v)]))
            video_cols.update({f"videos/{key}/chunk_index": chunk, f"videos/{key}/file_index": file,
                               f"videos/{key}/from_timestamp": start, f"videos/{key}/to_timestamp": vw.frames / ds.meta.fps})
        a = ds.arrays(e)
        episode_stats.append({feature: feature_stats(a[field]) for feature, field in STAT_FEATURES.items()})
        ep = ds.episodes[e]
        episodes.append(
            {
                "episode_index": e,
                "tasks": [ds.meta.instruction(ep.task)],
                "length": ep.length,
                "data/chunk_index": chunk,
                "data/file_index": file,
                "dataset_from_index": index,
                "dataset_to_index": index + ep.length,
                "meta/episodes/chunk_index": 0,
                "meta/episodes/file_index": 0,
                "retouch_rl/task": ep.task,
                "retouch_rl/setting": ep.setting,
                "retouch_rl/score": ep.score,
                "retouch_rl/success": ep.success,
                "retouch_rl/seed": -1 if ep.seed is None else int(ep.seed),
                **video_cols,
            }
        )
        index += ep.length
    if writer is not None:
        writer.close()
    for vw in videos.values():
        vw.close()
    ep_path = out / EPISODES_PATH.format(chunk_index=0, file_index=0)
    ep_path.parent.mkdir(parents=True, exist_ok=True)
    table = pa.Table.from_pylist(episodes)
    if episodes:
        for name, col in _episode_stats_columns(episode_stats).items():
            table = table.append_column(name, col)
    pq.write_table(table, ep_path)
    pq.write_table(_tasks_table(_task_texts(ds)), out / "meta" / "tasks.parquet")
    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": robot_type,
        "total_episodes": len(ds),
        "total_frames": index,
        "total_tasks": len(ds.meta.tasks),
        "chunks_size": chunks_size,
        "data_files_size_in_mb": data_files_size_in_mb,
        "video_files_size_in_mb": 200,
        "fps": ds.meta.fps,
        "splits": {"train": f"0:{len(ds)}"},
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH,
        "features": _features(ds, video),
        "retouch_rl": {
            "schema_version": SCHEMA_VERSION,
            "tasks": list(ds.meta.tasks),
            "instructions": dict(ds.meta.instructions),
            "views": list(ds.meta.views),
            "layout": ds.meta.layout.to_dict(),
            "layout_fingerprint": ds.meta.layout_fingerprint,
            "split": ds.split.to_dict(),
            "checksums": CHECKSUMS,
        },
    }
    fmt.write_json_atomic(out / "meta" / "info.json", info)
    stats = {feature: dataset_stats(ds, field) for feature, field in STAT_FEATURES.items()} if ds.num_steps else {}
    fmt.write_json_atomic(out / "meta" / "stats.json", _stats_json(stats))


def read_lerobot_tasks(root: Path) -> dict[int, str]:
    """``meta/tasks.parquet`` -> {task_index: task text}, as TorchRL's LeRobot reader parses it."""
    out = {}
    path = root / "meta" / "tasks.parquet"
    for row in _read_parquet(path).to_pylist():
        text = row.get("task", row.get("__index_level_0__"))
        if "task_index" not in row or text is None:
            raise ValueError(f"{path}: expected columns task_index and task (or the pandas index), got {sorted(row)}")
        out[int(row["task_index"])] = str(text)
    return out


def _read_parquet(path: Path) -> pa.Table:
    """``pq.read_table`` with a missing or undecodable file as a ValueError naming it."""
    if not path.is_file():
        raise ValueError(f"{path}: missing LeRobot file")
    try:
        return pq.read_table(path)
    except (pa.ArrowException, OSError) as e:
        raise ValueError(f"{path}: corrupt parquet file ({' '.join(str(e).split())[:200]})") from None


def read_lerobot_episodes(root: Path) -> list[dict]:
    rows = []
    for f in sorted((root / "meta" / "episodes").rglob("*.parquet")):
        file_rows = _read_parquet(f).to_pylist()
        if any(not isinstance(r.get("episode_index"), int) for r in file_rows):
            raise ValueError(f"{f}: every episode row needs an integer episode_index")
        rows.extend(file_rows)
    return sorted(rows, key=lambda r: int(r["episode_index"]))


def import_lerobot(
    src: str | Path,
    dst: str | Path,
    *,
    layout: TactileLayout | None = None,
    views: Sequence[str] | None = None,
    task_names: Mapping[str, str] | None = None,
) -> DemoDataset:
    """Read a LeRobot v3 folder ``src`` into a new retouch-rl dataset at ``dst`` (absent or empty).

    ``views``: which ``observation.images.<view>`` features to keep (default: all). ``task_names``:
    task text -> short task name (default: the names stored by ``export_lerobot``, else the text).
    The checksums of an ``export_lerobot`` folder are verified first.
    """
    src, dst = Path(src), Path(dst)
    info_path = src / "meta" / "info.json"
    info = fmt.read_json(info_path, "LeRobot info")
    extra = info.get("retouch_rl", {})
    if not verify_checksums(src) and isinstance(extra, dict) and "checksums" in extra:
        raise ValueError(f"{src / CHECKSUMS}: missing; {info_path} says the export carries it")
    _check_target(dst, "import")
    tmp = _staging(dst)
    try:
        _import_into(src, tmp, info, layout=layout, views=views, task_names=task_names)
        _publish(tmp, dst)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return DemoDataset(dst)


def _import_into(src: Path, dst: Path, info: dict, *, layout, views, task_names) -> None:
    info_path = src / "meta" / "info.json"
    version = str(info.get("codebase_version", ""))
    if not version.startswith("v3"):
        raise ValueError(f"{info_path}: codebase_version {version!r}; this reader expects the v3 layout")
    feats = info.get("features", {})
    extra = info.get("retouch_rl", {})
    if extra and extra.get("schema_version") != SCHEMA_VERSION:
        raise ValueError(f"{info_path}: schema version mismatch: retouch_rl.schema_version={extra.get('schema_version')!r}, expected {SCHEMA_VERSION}")
    _check_feature(feats, TACTILE, TACTILE_FRAME, info_path)
    _check_feature(feats, STATE, (STATE_DIM,), info_path)
    _check_feature(feats, ACTION, (STATE_DIM,), info_path)
    image_keys = [k for k in feats if k.startswith(IMAGE_PREFIX)]
    views = list(views) if views is not None else extra.get("views", [k[len(IMAGE_PREFIX):] for k in image_keys])
    for v in views:
        f = feats.get(IMAGE_PREFIX + v)
        if f is None or f.get("dtype") not in ("image", "video"):
            raise ValueError(f"{info_path}: feature {IMAGE_PREFIX + v!r} must exist with dtype 'image' or 'video' (got {None if f is None else f.get('dtype')!r})")
    texts = read_lerobot_tasks(src)
    name_of = dict(task_names or {}) or {extra["instructions"].get(t, t): t for t in extra.get("tasks", [])} or {t: t for t in texts.values()}
    tasks = list(extra.get("tasks") or [name_of.get(texts[i], texts[i]) for i in sorted(texts)])
    shape = [*_height_width(feats[IMAGE_PREFIX + views[0]]), 3] if views else [1, 1, 3]
    writer = EpisodeWriter(
        dst,
        tasks=tasks,
        control_dt=1.0 / float(info["fps"]),
        views=views,
        image_shape=shape,
        layout=layout or (TactileLayout.from_dict(extra["layout"]) if "layout" in extra else builtin_layout()),
        instructions={name_of.get(t, t): t for t in texts.values()},
    )
    tables: dict[Path, pa.Table] = {}
    cursors: dict[str, VideoCursor] = {}
    for row in read_lerobot_episodes(src):
        try:
            path = src / info.get("data_path", DATA_PATH).format(chunk_index=int(row["data/chunk_index"]), file_index=int(row["data/file_index"]))
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"{src / 'meta' / 'episodes'}: episode {row['episode_index']}: bad or missing data file columns ({e!r})") from None
        if path not in tables:
            tables.clear()  # one data file in memory at a time
            tables[path] = _read_parquet(path)
        steps, task = _episode_steps(src, info, row, tables[path], path, views, feats, shape, cursors, texts, name_of)
        seed = row.get("retouch_rl/seed", -1)
        writer.write(
            {k: np.asarray(x) for k, x in steps.items()},
            task=task,
            success=bool(row.get("retouch_rl/success", True)),
            score=row.get("retouch_rl/score"),
            setting=row.get("retouch_rl/setting") or "standard",
            seed=None if seed is None or seed < 0 else int(seed),
        )
    if "split" in extra:
        split = Split.from_dict(extra["split"], info_path)
        fmt.write_json_atomic(dst / fmt.SPLIT_FILE, split.to_dict(), seal=True)
        _ = DemoDataset(dst).stats  # computed on the imported train split and cached
    else:
        finalize_dataset(dst)


def _episode_steps(src, info, row, table, path, views, feats, shape, cursors, texts, name_of) -> tuple[dict, str]:
    """The stored arrays and task name of one episode row; a missing column names ``path``."""
    e = int(row["episode_index"])
    try:
        frames = table.filter(pc.equal(table["episode_index"], e))
        if frames.num_rows != int(row["length"]):
            raise ValueError(f"{path}: episode {e} has {frames.num_rows} frames, meta/episodes says {row['length']}")
        frames = frames.sort_by("frame_index")
        steps = {
            "tactile": _from_list(frames[TACTILE], TACTILE_FRAME, f"{path}:{TACTILE}"),
            "proprio": _from_list(frames[STATE], (STATE_DIM,), f"{path}:{STATE}"),
            "action": _from_list(frames[ACTION], (STATE_DIM,), f"{path}:{ACTION}"),
        }
        if SCORE in frames.column_names:
            steps["score"] = frames[SCORE].to_numpy().astype(np.float32)
        for v in views:
            key = IMAGE_PREFIX + v
            if feats[key]["dtype"] == "video":
                steps[f"images/{v}"] = _video_frames(src, info, row, key, cursors)
            else:
                steps[f"images/{v}"] = np.stack([_image(im, f"{path}:{key}", shape) for im in frames[key].to_pylist()])
        text = texts[int(frames["task_index"][0].as_py())]
    except (KeyError, TypeError, IndexError, pa.ArrowException) as err:
        raise ValueError(f"{path}: episode {e}: missing or malformed column ({type(err).__name__}: {' '.join(str(err).split())[:200]})") from None
    return steps, row.get("retouch_rl/task") or name_of.get(text, text)


def _image(cell, name: str, shape) -> np.ndarray:
    if not isinstance(cell, dict) or not isinstance(cell.get("bytes"), bytes):
        raise ValueError(f"{name}: expected an image struct with PNG bytes, got {type(cell).__name__}")
    img = decode_png(cell["bytes"], name)
    if list(img.shape) != list(shape):
        raise ValueError(f"{name}: image of shape {list(img.shape)}, the feature says {list(shape)}")
    return img


def _height_width(feature: dict) -> tuple[int, int]:
    """(H, W) of an image/video feature whose shape is (H, W, C) or, by its names, (C, H, W)."""
    shape, names = list(feature["shape"]), list(feature.get("names") or [])
    if names and names[0].startswith("channel"):
        return int(shape[1]), int(shape[2])
    return int(shape[0]), int(shape[1])


def _video_frames(src: Path, info: dict, row: dict, key: str, cursors: dict[str, VideoCursor]) -> np.ndarray:
    """The episode's frames of video feature ``key`` (episodes lie back to back in each file)."""
    path = src / info.get("video_path", VIDEO_PATH).format(
        video_key=key, chunk_index=int(row[f"videos/{key}/chunk_index"]), file_index=int(row[f"videos/{key}/file_index"])
    )
    if key not in cursors or cursors[key].path != path:
        cursors[key] = VideoCursor(path)
    start = int(round(float(row[f"videos/{key}/from_timestamp"]) * float(info["fps"])))
    return cursors[key].read(start, int(row["length"]))


def _check_feature(feats: dict, key: str, shape: Sequence[int], path: Path) -> None:
    f = feats.get(key)
    if f is None:
        raise ValueError(f"{path}: missing feature {key!r} with shape {list(shape)}")
    if [int(s) for s in f.get("shape", [])] != list(shape):
        raise ValueError(f"{path}: feature {key!r} has shape {f.get('shape')}, expected {list(shape)}")
