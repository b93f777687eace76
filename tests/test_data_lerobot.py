"""LeRobot v3 interchange: the export follows the v3 layout, round-trips into an identical dataset, reads
back through TorchRL's ``LeRobotExperienceReplay`` and carries LeRobot's statistics."""
import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from retouch_rl.data import DemoDataset, write_synthetic_dataset
from retouch_rl.data.lerobot_format import export_lerobot, import_lerobot, read_lerobot_episodes, read_lerobot_tasks
from retouch_rl.data.png import decode_png, encode_png


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    root = tmp_path_factory.mktemp("lr")
    ds = write_synthetic_dataset(root / "src", num_episodes=6, image_size=12, min_length=3, max_length=15)
    # tiny file limit: episodes spread over several data files
    return ds, export_lerobot(ds, root / "lerobot", data_files_size_in_mb=0.05)


def test_export_follows_the_v3_layout(exported):
    ds, out = exported
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == ds.meta.fps
    assert info["total_episodes"] == len(ds) and info["total_frames"] == ds.num_steps
    feats = info["features"]
    assert feats["observation.tactile"]["shape"] == [5, 120, 3]
    assert feats["observation.state"]["shape"] == [18] and feats["action"]["shape"] == [18]
    assert {f"observation.images.{v}" for v in ds.meta.views} <= set(feats)
    data_files = sorted((out / "data").rglob("*.parquet"))
    assert len(data_files) > 1 and data_files[0].relative_to(out).as_posix() == "data/chunk-000/file-000.parquet"
    # read back as TorchRL's LeRobot reader does: frames from data/*.parquet, episodes, tasks
    frames = [pq.read_table(f) for f in data_files]
    assert sum(t.num_rows for t in frames) == ds.num_steps
    index = np.concatenate([t["index"].to_numpy() for t in frames])
    assert (index == np.arange(ds.num_steps)).all()
    episodes = read_lerobot_episodes(out)
    assert [r["length"] for r in episodes] == list(ds.meta.episode_lengths)
    assert [r["dataset_from_index"] for r in episodes] == list(np.cumsum([0, *ds.meta.episode_lengths[:-1]]))
    tasks = read_lerobot_tasks(out)
    assert [tasks[i] for i in range(len(tasks))] == [ds.meta.instructions[t] for t in ds.meta.tasks]
    first = frames[0].slice(0, 1).to_pylist()[0]
    img = decode_png(first["observation.images.front"]["bytes"])
    assert (img == np.asarray(ds.arrays(0)["images/front"][0])).all()
    tac = np.asarray(first["observation.tactile"], dtype=np.float32)
    assert (tac == np.asarray(ds.arrays(0)["tactile"][0])).all()
    stats = json.loads((out / "meta" / "stats.json").read_text())
    assert np.asarray(stats["observation.tactile"]["mean"]).shape == (5, 120, 3)


def test_round_trip_gives_an_identical_dataset(exported, tmp_path):
    ds, out = exported
    back = import_lerobot(out, tmp_path / "back")
    assert isinstance(back, DemoDataset)
    for field in ("tasks", "instructions", "fps", "views", "image_shape", "layout_fingerprint", "episode_lengths", "episode_tasks"):
        assert getattr(back.meta, field) == getattr(ds.meta, field), field
    assert back.split == ds.split
    for k in ds.stats.keys():
        assert (back.stats[k] == ds.stats[k]).all(), k
    for a, b in zip(ds.episodes, back.episodes):
        assert (a.task, a.setting, a.score, a.success, a.seed, a.length) == (b.task, b.setting, b.score, b.success, b.seed, b.length)
        assert {k: v["crc32"] for k, v in a.files.items()} == {k: v["crc32"] for k, v in b.files.items()}
        for name in a.files:
            assert (np.asarray(ds.arrays(a.index)[name]) == np.asarray(back.arrays(b.index)[name])).all()


def test_import_rejects_a_wrong_tactile_shape(exported, tmp_path):
    _, out = exported
    bad = tmp_path / "bad"
    (bad / "meta").mkdir(parents=True)
    info = json.loads((out / "meta" / "info.json").read_text())
    info["features"]["observation.tactile"]["shape"] = [5, 16, 3]
    del info["retouch_rl"]["checksums"]  # a hand-made folder: no checksums
    (bad / "meta" / "info.json").write_text(json.dumps(info))
    with pytest.raises(ValueError, match=r"info.json: feature 'observation.tactile' has shape \[5, 16, 3\], expected \[5, 120, 3\]"):
        import_lerobot(bad, tmp_path / "dst")


def test_png_codec_is_lossless():
    img = np.random.default_rng(0).integers(0, 256, (7, 9, 3), dtype=np.uint8)
    assert (decode_png(encode_png(img)) == img).all()


def test_png_decoder_reads_other_encoders_files(tmp_path):
    import matplotlib.image as mimage

    img = np.random.default_rng(1).integers(0, 256, (20, 30, 3), dtype=np.uint8)
    img[:, :15] = 100  # flat areas make libpng choose the predictive row filters
    mimage.imsave(tmp_path / "x.png", img)  # RGBA, filtered rows
    assert (decode_png((tmp_path / "x.png").read_bytes()) == img).all()


def test_video_export_round_trips_losslessly(exported, tmp_path):
    ds, _ = exported
    out = export_lerobot(ds, tmp_path / "lerobot_video", video=True, data_files_size_in_mb=0.05)
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["features"]["observation.images.front"]["dtype"] == "video"
    files = sorted((out / "videos" / "observation.images.front").rglob("*.mp4"))
    assert files and files[0].relative_to(out).as_posix() == "videos/observation.images.front/chunk-000/file-000.mp4"
    rows = read_lerobot_episodes(out)
    assert {"videos/observation.images.front/from_timestamp", "videos/observation.images.front/to_timestamp"} <= set(rows[0])
    back = import_lerobot(out, tmp_path / "back")
    for e in range(len(ds)):
        for v in ds.meta.views:
            assert (np.asarray(back.arrays(e)[f"images/{v}"]) == np.asarray(ds.arrays(e)[f"images/{v}"])).all(), (e, v)


def test_a_recording_without_retouch_metadata_imports_with_defaults(exported, tmp_path):
    import shutil

    ds, out = exported
    plain = tmp_path / "plain"
    shutil.copytree(out, plain)
    info = json.loads((plain / "meta" / "info.json").read_text())
    del info["retouch_rl"]
    (plain / "meta" / "info.json").write_text(json.dumps(info))
    (plain / "meta" / "retouch_rl_checksums.json").unlink()
    for f in (plain / "meta" / "episodes").rglob("*.parquet"):
        t = pq.read_table(f)
        pq.write_table(t.select([c for c in t.column_names if not c.startswith("retouch_rl/")]), f)
    back = import_lerobot(plain, tmp_path / "back")
    texts = [ds.meta.instructions[t] for t in ds.meta.tasks]
    assert back.meta.tasks == tuple(texts)  # no short names: the task text names the task
    assert back.meta.episode_lengths == ds.meta.episode_lengths
    assert all(e.success and e.setting == "standard" for e in back.episodes)
    assert (np.asarray(back.arrays(2)["tactile"]) == np.asarray(ds.arrays(2)["tactile"])).all()
    assert len(back.split.train) + len(back.split.test) == len(ds)


def _frame_columns(out) -> dict[str, np.ndarray]:
    """Every frame of the export's data files, sorted by ``index``, as ``(N, *shape)`` arrays: read the
    way TorchRL's LeRobot snapshot reader reads them (all ``data/*.parquet``, then the rows by index)."""
    import pyarrow as pa

    table = pa.concat_tables([pq.read_table(f) for f in sorted((out / "data").rglob("*.parquet"))]).sort_by("index")
    info = json.loads((out / "meta" / "info.json").read_text())
    cols = {}
    for name, feat in info["features"].items():
        if feat["dtype"] in ("image", "video"):
            continue
        dims = [] if feat["shape"] == [1] else feat["shape"]  # a scalar is a plain column, an array nested lists
        arr = table[name].combine_chunks()
        for _ in dims:
            arr = arr.flatten()
        cols[name] = arr.to_numpy().reshape(table.num_rows, *dims)
    return cols


def test_torchrl_lerobot_replay_reads_the_export(exported):
    import torch
    from torchrl.data.datasets import LeRobotExperienceReplay

    ds, out = exported
    cols = _frame_columns(out)
    tasks = {r["task_index"]: r["__index_level_0__"] for r in pq.read_table(out / "meta" / "tasks.parquet").to_pylist()}
    columns = {k: torch.from_numpy(np.array(v)) for k, v in cols.items()}
    columns["task"] = [tasks[int(i)] for i in cols["task_index"]]  # TorchRL joins task_index to the task table
    columns["observation.images.front"] = torch.stack([
        torch.from_numpy(decode_png(r["bytes"]))
        for f in sorted((out / "data").rglob("*.parquet")) for r in pq.read_table(f)["observation.images.front"].to_pylist()
    ])
    rb = LeRobotExperienceReplay.from_columns(columns, slice_len=3, batch_size=12)
    data = rb[:]
    assert len(rb) == ds.num_steps
    want = {k: np.concatenate([np.asarray(ds.arrays(e)[k]) for e in range(len(ds))]) for k in ("proprio", "action", "tactile", "images/front")}
    assert (data["episode"].numpy() == np.repeat(np.arange(len(ds)), ds.meta.episode_lengths)).all()
    assert (data["frame"].numpy() == np.concatenate([np.arange(n) for n in ds.meta.episode_lengths])).all()
    assert (data["observation", "state"].numpy() == want["proprio"]).all()
    assert (data["action"].numpy() == want["action"]).all()
    assert (data["observation", "tactile"].numpy() == want["tactile"]).all()
    assert (data["observation", "image", "front"].numpy() == want["images/front"]).all()
    texts = [ds.meta.instruction(ds.episodes[e].task) for e in np.repeat(np.arange(len(ds)), ds.meta.episode_lengths)]
    assert data.get("language_instruction").tolist() == texts
    # TorchRL's SliceSampler cuts slices of 3 consecutive frames of one episode out of the export
    batch = rb.sample().reshape(4, 3)
    assert (batch["episode"] == batch["episode"][:, :1]).all()
    assert (batch["frame"].diff(dim=1) == 1).all()


def test_stats_are_lerobots_and_match_numpy_on_the_exported_columns(exported, monkeypatch):
    from retouch_rl.data import lerobot_format

    ds, out = exported
    cols = _frame_columns(out)
    stats = json.loads((out / "meta" / "stats.json").read_text())
    names = {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}
    quantiles = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}

    def direct(x: np.ndarray) -> dict:
        x = x.astype(np.float64)
        return {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0), "count": [len(x)],
                **{k: np.quantile(x, q, axis=0) for k, q in quantiles.items()}}

    features = ("observation.state", "observation.tactile", "action")
    assert set(stats) == set(features)
    for feature in features:
        assert set(stats[feature]) == names
        for k, v in direct(cols[feature]).items():
            assert np.allclose(stats[feature][k], v, rtol=1e-9, atol=1e-9), (feature, k)
    assert not np.allclose(stats["action"]["q10"], stats["action"]["q90"])  # real spread, not a constant
    # the dataset-wide quantiles in column blocks (a big dataset's tactile frames) are the same numbers
    monkeypatch.setattr(lerobot_format, "_QUANTILE_BLOCK_BYTES", 8 * ds.num_steps * 7)
    blocked = lerobot_format.dataset_stats(ds, "tactile")
    for k in names:
        assert np.allclose(blocked[k], stats["observation.tactile"][k], rtol=1e-9, atol=1e-9), k
    # per episode: LeRobot v3's stats/<feature>/<stat> columns of meta/episodes
    rows = read_lerobot_episodes(out)
    for row in rows:
        frames = cols["episode_index"] == row["episode_index"]
        assert frames.sum() == row["length"]
        for feature in features:
            for k, v in direct(cols[feature][frames]).items():
                assert np.allclose(row[f"stats/{feature}/{k}"], v, rtol=1e-9, atol=1e-9), (row["episode_index"], feature, k)
