"""LeRobot v3 interchange: the export follows the v3 layout and round-trips into an identical dataset."""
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
