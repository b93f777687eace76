"""dataset-info, dataset-plot, export-lerobot and import-lerobot recipes on a small generated dataset."""
from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize_config_dir

from retouch_rl.cli import main as cli
from retouch_rl.data import DemoDataset, write_synthetic_dataset
from retouch_rl.data.contact import contact_onset, finger_force_norm
from retouch_rl.recipes import dataset_info, dataset_plot

CONFIGS = str(Path(__file__).resolve().parents[1] / "configs")


def cfg(name, **kw):
    with initialize_config_dir(config_dir=CONFIGS, version_base="1.3"):
        return compose(name, overrides=[f"{k}={v}" for k, v in kw.items()])


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    root = tmp_path_factory.mktemp("rec") / "d"
    write_synthetic_dataset(root, num_episodes=6, image_size=8, min_length=20, max_length=30)
    return root


def test_dataset_info_reports_counts_split_and_statistics(root, capsys):
    dataset_info.main(cfg("dataset_info", **{"data.dir": root, "verify": True}))
    out = capsys.readouterr().out
    assert "episodes     6, steps" in out and "bytes/step" in out
    assert "train 3 / test 3" in out
    for task in ("PipettePress", "BottleGrasp", "CobGrasp"):
        assert f"  {task}" in out
    assert "taxel   mean" in out and "action  mean" in out and "proprio mean" in out
    assert "verify       every file's crc32 and finiteness checked: ok" in out


def test_dataset_info_without_a_folder_is_a_clear_error():
    with pytest.raises(ValueError, match="data.dir: no dataset given"):
        dataset_info.main(cfg("dataset_info"))


def test_dataset_plot_writes_one_png_per_task(root, tmp_path):
    dataset_plot.main(cfg("dataset_plot", **{"data.dir": root, "out_dir": tmp_path, "episodes_per_task": 2}))
    pngs = sorted(p.name for p in tmp_path.glob("*.png"))
    assert pngs == ["BottleGrasp_tactile.png", "CobGrasp_tactile.png", "PipettePress_tactile.png"]
    assert all((tmp_path / p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in pngs)


def test_contact_onset_is_the_first_frame_over_one_newton():
    tactile = np.zeros((6, 5, 120, 3), np.float32)
    tactile[3, 2, 7] = [0.0, 0.6, 0.9]  # norm 1.08 > 1.0
    tactile[2, 1, 0] = [0.0, 0.0, 0.99]
    assert contact_onset(tactile) == 3
    assert contact_onset(np.zeros((4, 5, 120, 3))) is None
    assert finger_force_norm(tactile)[3, 2] == pytest.approx(np.hypot(0.6, 0.9))


def test_export_then_import_from_the_cli_gives_back_the_same_dataset(root, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert cli(["export-lerobot", f"data.dir={root}", f"out_dir={tmp_path / 'lerobot'}"]) == 0
    assert (tmp_path / "lerobot" / "meta" / "retouch_rl_checksums.json").is_file()
    assert cli(["import-lerobot", f"data.dir={tmp_path / 'lerobot'}", f"out_dir={tmp_path / 'back'}"]) == 0
    a, b = DemoDataset(root), DemoDataset(tmp_path / "back")
    assert len(a) == len(b) and a.meta.layout_fingerprint == b.meta.layout_fingerprint
    for e in range(len(a)):
        assert all(np.array_equal(a.arrays(e)[k], b.arrays(e)[k]) for k in a.arrays(e))
    assert a.split.split_id == b.split.split_id
