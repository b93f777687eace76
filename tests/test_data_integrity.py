"""Data integrity: nothing is unpickled from a dataset, corrupt bytes fail the first use by name,
statistics and JSON files are validated, and LeRobot import/export never leave half a folder."""
from __future__ import annotations

import json
import os
import pickle
import shutil
import signal
import subprocess
import sys
import textwrap
import time
import zlib
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from omegaconf import OmegaConf

from retouch_rl.data import DatasetStats, DemoDataset, write_synthetic_dataset
from retouch_rl.data import format as fmt
from retouch_rl.data.lerobot_format import export_lerobot, import_lerobot
from retouch_rl.data.png import decode_png, encode_png
from retouch_rl.schema import STD_FLOOR

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


class Payload:
    """Unpickling this runs a shell command that creates ``marker``."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def plant_pickle(episode: Path, marker: Path) -> None:
    """A ``pickle.pkl`` in an episode folder, and TensorDict metadata that makes ``load_memmap``
    unpickle it (a NonTensorStack whose data is the pickle)."""
    (episode / "pickle.pkl").write_bytes(pickle.dumps(Payload(marker)))
    meta = {"_type": "<class 'tensordict.tensorclass.NonTensorStack'>", "data": "pickle.pkl", "device": None}
    (episode / "meta.json").write_text(json.dumps(meta))


def small(root: Path, n: int = 6) -> DemoDataset:
    return write_synthetic_dataset(root, num_episodes=n, image_size=8, min_length=12, max_length=16)


def data_cfg(root: Path):
    cfg = OmegaConf.load(CONFIGS / "data" / "default.yaml")
    cfg.dir, cfg.batch_size = str(root), 4
    return cfg


def test_the_planted_pickle_would_run_through_tensordict(tmp_path):
    """The attack is real: TensorDict's loader, without allow_pickle=False, runs it."""
    from tensordict import TensorDict

    ds = small(tmp_path / "d", 3)
    marker = tmp_path / "RAN"
    plant_pickle(ds.episodes[0].path, marker)
    with pytest.warns(FutureWarning), pytest.raises(Exception):  # noqa: B017  the payload's return value is no list; which error depends on TensorDict
        TensorDict.load_memmap(ds.episodes[0].path)
    assert marker.exists()


def test_no_api_path_ever_unpickles_a_planted_file(tmp_path):
    from retouch_rl.training.data import open_dataset, train_loader

    src = small(tmp_path / "d")
    marker = tmp_path / "RAN"
    for ep in src.episodes:
        plant_pickle(ep.path, marker)
    (tmp_path / "d" / "stats.json").unlink()  # the statistics pass reads every episode
    ds = DemoDataset(tmp_path / "d")
    for e in range(len(ds)):
        ds.arrays(e)
        td = ds.episode_td(e)
        assert td.batch_size == (ds.episodes[e].length,) and (td["tactile"].numpy() == ds.arrays(e)["tactile"]).all()
        assert set(td["images"].keys()) == set(ds.meta.views)
    ds.stats
    dataset = open_dataset(data_cfg(tmp_path / "d"))
    loader = train_loader(data_cfg(tmp_path / "d"), dataset, batch_size=4, seed=0, tasks=None, rank=0, world_size=1)
    next(iter(loader.batches()))
    export_lerobot(ds, tmp_path / "lerobot")
    with pytest.raises(ValueError, match=r"ep_000000/pickle.pkl: unknown file in episode folder ep_000000"):
        ds.verify()
    assert not marker.exists(), "a pickle in the dataset was unpickled"


def test_dataset_info_verify_names_an_unknown_file(tmp_path):
    from hydra import compose, initialize_config_dir

    from retouch_rl.recipes import dataset_info

    ds = small(tmp_path / "d", 3)
    (ds.episodes[1].path / "images" / "stray.bin").write_bytes(b"x")
    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        cfg = compose("dataset_info", overrides=[f"data.dir={ds.root}", "verify=true"])
    with pytest.raises(ValueError, match=r"ep_000001/images/stray.bin: unknown file in episode folder"):
        dataset_info.main(cfg)


def test_a_flipped_byte_fails_trainings_first_use_of_the_episode(tmp_path):
    from retouch_rl.training.data import open_dataset, train_loader

    ds = small(tmp_path / "d")
    e = ds.split.train[0]
    f = ds.episodes[e].path / "tactile.memmap"
    data = bytearray(f.read_bytes())
    data[len(data) // 2] ^= 0x10  # still a finite float: only the crc32 can tell
    f.write_bytes(bytes(data))
    dataset = open_dataset(data_cfg(ds.root))  # metadata and cached statistics only: opens
    loader = train_loader(data_cfg(ds.root), dataset, batch_size=4, seed=0, tasks=None, rank=0, world_size=1)
    with pytest.raises(ValueError, match=rf"ep_{e:06d}/tactile.memmap: corrupt episode data \(crc32"):
        for _, _ in zip(range(20), loader.batches()):
            pass


def test_the_crc_is_checked_once_per_episode_per_process(tmp_path, monkeypatch):
    from retouch_rl.data import dataset as dataset_mod

    ds = DemoDataset(small(tmp_path / "d", 3).root, max_open_episodes=1)
    calls = []
    real = dataset_mod._check_crc
    monkeypatch.setattr(dataset_mod, "_check_crc", lambda ep, maps: (calls.append(ep.index), real(ep, maps)))
    for _ in range(3):
        for e in range(len(ds)):
            ds.arrays(e)  # the LRU of one closes and reopens every episode
    assert calls == [0, 1, 2]


def test_stored_statistics_are_validated_naming_file_and_entry(tmp_path):
    ds = small(tmp_path / "d", 3)
    good = json.loads((ds.root / "stats.json").read_text())
    good.pop("sha256")

    def refused(d, match):
        with pytest.raises(ValueError, match=match):
            DatasetStats.from_dict(d, ds.root / "stats.json")
        (ds.root / "stats.json").write_text(json.dumps(d))  # a hand-edited file, without a digest
        with pytest.raises(ValueError, match=match):
            DemoDataset(ds.root).stats

    refused({**good, "taxel_std": [0.0, 1.0, 1.0]}, r"stats.json: taxel_std: expected every std > 0")
    refused({**good, "action_std": [-1.0] * 18}, r"stats.json: action_std: expected every std > 0")
    refused({**good, "proprio_std": [float("nan")] * 18}, r"stats.json: proprio_std: expected finite values")
    refused({**good, "action_mean": [0.0] * 17}, r"stats.json: action_mean: expected a list of 18 numbers")
    refused({k: v for k, v in good.items() if k != "taxel_mean"}, r"stats.json: statistics miss the entries \['taxel_mean'\]")
    refused({**good, "num_frames": 0}, r"stats.json: num_frames: expected an integer >= 1")


def test_a_constant_dimension_keeps_a_floored_std_that_loads(tmp_path):
    from retouch_rl.data import EpisodeWriter, finalize_dataset
    from retouch_rl.data.synthetic import synthetic_episode

    w = EpisodeWriter(tmp_path / "d", tasks=["A"], control_dt=0.02, image_shape=(8, 8, 3))
    for i in range(4):
        steps = synthetic_episode(np.random.default_rng(i), 6, 8)
        steps["action"][:, 3] = 0.25  # a joint the expert never moves
        w.write(steps, task="A", success=True)
    ds = finalize_dataset(tmp_path / "d")
    assert float(DemoDataset(ds.root).stats.action_std[3]) == pytest.approx(STD_FLOOR)  # floored, not 0


def test_an_edited_json_file_is_refused_by_name(tmp_path):
    ds = small(tmp_path / "d", 3)
    meta = json.loads((ds.root / "meta.json").read_text())
    meta["fps"] = 25.0  # parses, and is wrong
    (ds.root / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"meta.json: corrupt dataset metadata: its content does not match its stored sha256"):
        DemoDataset(ds.root)


def test_json_read_errors_name_the_file(tmp_path):
    for path, content in [(tmp_path / "a.json", b"\xff\xfe"), (tmp_path / "b.json", b"[1, 2]"), (tmp_path / "c.json", b'{"x": ')]:
        path.write_bytes(content)
        with pytest.raises(ValueError, match=rf"{path.name}: corrupt thing"):
            fmt.read_json(path, "thing")
    (tmp_path / "folder.json").mkdir()
    with pytest.raises(ValueError, match=r"folder.json: cannot read thing"):
        fmt.read_json(tmp_path / "folder.json", "thing")
    with pytest.raises(ValueError, match=r"nope.json: missing thing"):
        fmt.read_json(tmp_path / "nope.json", "thing")


# ---- LeRobot -----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    root = tmp_path_factory.mktemp("lr")
    ds = small(root / "src", 4)
    return ds, export_lerobot(ds, root / "lerobot", data_files_size_in_mb=0.01)


def _without_checksums(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    (dst / "meta" / "retouch_rl_checksums.json").unlink()
    info = json.loads((dst / "meta" / "info.json").read_text())
    del info["retouch_rl"]["checksums"]
    (dst / "meta" / "info.json").write_text(json.dumps(info))
    return dst


def test_export_checksums_every_file_and_import_names_a_mismatch(exported, tmp_path):
    _, out = exported
    manifest = json.loads((out / "meta" / "retouch_rl_checksums.json").read_text())
    files = sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file())
    assert sorted(manifest["files"]) == [f for f in files if f != "meta/retouch_rl_checksums.json"]
    bad = tmp_path / "bad"
    shutil.copytree(out, bad)
    f = bad / "data" / "chunk-000" / "file-001.parquet"
    f.write_bytes(f.read_bytes()[:-9] + bytes([f.read_bytes()[-9] ^ 1]) + f.read_bytes()[-8:])
    with pytest.raises(ValueError, match=r"data/chunk-000/file-001.parquet: sha256 does not match the one in .*retouch_rl_checksums.json"):
        import_lerobot(bad, tmp_path / "dst")
    assert not (tmp_path / "dst").exists()
    (bad / "meta" / "retouch_rl_checksums.json").unlink()
    with pytest.raises(ValueError, match=r"retouch_rl_checksums.json: missing; .*info.json says the export carries it"):
        import_lerobot(bad, tmp_path / "dst")


def test_a_corrupt_png_is_a_value_error_naming_the_file(exported, tmp_path):
    _, out = exported
    plain = _without_checksums(out, tmp_path / "plain")  # only the PNG decoder can find it
    f = plain / "data" / "chunk-000" / "file-000.parquet"
    t = pq.read_table(f)
    col = t["observation.images.front"].to_pylist()
    png = bytearray(col[1]["bytes"])
    png[45] ^= 0xFF  # inside the IDAT chunk: zlib would raise zlib.error
    col[1] = {"bytes": bytes(png), "path": None}
    i = t.column_names.index("observation.images.front")
    pq.write_table(t.set_column(i, "observation.images.front", pa.array(col, t.schema.field(i).type)), f)
    with pytest.raises(ValueError, match=r"file-000.parquet:observation.images.front: corrupt PNG"):
        import_lerobot(plain, tmp_path / "dst")
    assert not (tmp_path / "dst").exists(), "a failed import left a folder"
    assert not list(tmp_path.glob(".tmp-*")), "a failed import left its temporary folder"


def test_png_decoder_names_any_damage():
    png = encode_png(np.random.default_rng(0).integers(0, 256, (6, 5, 3), dtype=np.uint8))
    for bad in (png[:30], png[:20] + bytes([png[20] ^ 0xFF]) + png[21:], b"\x89PNG\r\n\x1a\n" + b"\xff" * 12, None):
        with pytest.raises(ValueError, match="img.png: "):
            decode_png(bad, "img.png")


def _png(chunks: list[tuple[bytes, bytes]]) -> bytes:
    """PNG bytes from (type, body) chunks, each with a correct crc32."""
    out = b"\x89PNG\r\n\x1a\n"
    for kind, body in chunks:
        out += len(body).to_bytes(4, "big") + kind + body + zlib.crc32(kind + body).to_bytes(4, "big")
    return out


def _ihdr(w: int, h: int, depth: int, colour: int) -> bytes:
    return w.to_bytes(4, "big") + h.to_bytes(4, "big") + bytes([depth, colour, 0, 0, 0])


def test_png_decoder_names_a_stream_with_good_checksums_that_does_not_inflate():
    bad = _png([(b"IHDR", _ihdr(5, 6, 8, 2)), (b"IDAT", b"\x78\x01not deflate at all"), (b"IEND", b"")])
    with pytest.raises(ValueError, match=r"img.png: corrupt PNG \(") as err:
        decode_png(bad, "img.png")
    assert "\n" not in str(err.value)


def test_png_decoder_refuses_16_bit_rgb_instead_of_reading_8_bits_of_it():
    rows = b"".join(b"\x00" + bytes(range(5 * 6)) for _ in range(6))  # filter 0, 5 px x 3 x 2 bytes
    png16 = _png([(b"IHDR", _ihdr(5, 6, 16, 2)), (b"IDAT", zlib.compress(rows)), (b"IEND", b"")])
    with pytest.raises(ValueError, match="img.png: unsupported PNG \\(bit depth 16\\)"):
        decode_png(png16, "img.png")


def test_png_decoder_reads_gray_and_rgba_as_rgb_it_may_edit():
    rgb = np.random.default_rng(1).integers(0, 256, (7, 4, 3), dtype=np.uint8)
    gray = rgb[:, :, 0]
    rgba = np.concatenate([rgb, np.full((7, 4, 1), 9, np.uint8)], axis=2)
    for src, want in ((gray, np.repeat(gray[:, :, None], 3, axis=2)), (rgba, rgb)):
        rows = b"".join(b"\x00" + r.tobytes() for r in src)
        colour = 0 if src.ndim == 2 else 6
        out = decode_png(_png([(b"IHDR", _ihdr(4, 7, 8, colour)), (b"IDAT", zlib.compress(rows)), (b"IEND", b"")]))
        assert out.shape == (7, 4, 3) and (out == want).all()
        out[0, 0] = 0  # callers may edit a decoded image in place


def test_a_failed_import_leaves_nothing_that_opens_as_a_dataset(exported, tmp_path):
    _, out = exported
    plain = _without_checksums(out, tmp_path / "plain")
    f = plain / "data" / "chunk-000" / "file-001.parquet"  # episodes in file 000 import first
    f.write_bytes(f.read_bytes()[:100])
    with pytest.raises(ValueError, match=r"file-001.parquet: corrupt parquet file"):
        import_lerobot(plain, tmp_path / "dst")
    assert not (tmp_path / "dst").exists()
    with pytest.raises(ValueError, match="dataset folder does not exist"):
        DemoDataset(tmp_path / "dst")
    back = import_lerobot(out, tmp_path / "dst")  # the corrected import then works
    assert len(back) == 4


EXPORT = textwrap.dedent(
    """
    import sys, time
    import retouch_rl.data.lerobot_format as lf
    write = lf.pq.ParquetWriter.write_table
    def slow(self, table, *a, **k):  # slow enough to be killed between files
        time.sleep(0.5)
        return write(self, table, *a, **k)
    lf.pq.ParquetWriter.write_table = slow
    lf.export_lerobot(sys.argv[1], sys.argv[2], data_files_size_in_mb=0.01)
    """
)


def test_kill_during_export_leaves_the_target_absent_then_the_rerun_completes(exported, tmp_path):
    ds, _ = exported
    target = tmp_path / "lerobot"
    proc = subprocess.Popen([sys.executable, "-c", EXPORT, str(ds.root), str(target)])
    try:
        deadline = time.time() + 60
        while time.time() < deadline and proc.poll() is None and not list(tmp_path.rglob("*.parquet")):
            time.sleep(0.05)
        assert proc.poll() is None, "the export finished before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
    assert not target.exists(), "a killed export left a partial target"
    export_lerobot(ds, target, data_files_size_in_mb=0.01)
    assert not list(tmp_path.glob(".tmp-*")), "the killed export's temporary folder was not cleaned"
    back = import_lerobot(target, tmp_path / "back")  # complete: every checksum verifies
    assert back.meta.episode_lengths == ds.meta.episode_lengths
