"""show-env and expert-video recipes write real images and videos."""
from pathlib import Path

import imageio.v2 as imageio
from hydra import compose, initialize_config_dir

from retouch_rl.recipes import expert_video, show_env

CONFIGS = str(Path(__file__).resolve().parents[1] / "configs")


def cfg(name, **kw):
    with initialize_config_dir(config_dir=CONFIGS, version_base="1.3"):
        return compose(name, overrides=[f"{k}={v}" for k, v in kw.items()])


def test_show_env_writes_views_and_heatmaps(tmp_path):
    out = tmp_path / "show.png"
    show_env.main(cfg("show_env", task="ButtonPress", expert_steps=80, image_size=64, out_file=str(out)))
    img = imageio.imread(out)
    assert img.ndim == 3 and img.shape[0] > 300 and img.shape[1] > 600
    assert not list(tmp_path.glob("*.tmp*"))


def test_expert_video_shows_the_rollout_until_success(tmp_path, capsys):
    out = tmp_path / "v.mp4"
    expert_video.main(cfg("expert_video", task="ButtonPress", seed=1, image_size=48, every=5, out_file=str(out)))
    frames = [f for f in imageio.get_reader(out)]  # the ffmpeg reader has no finite len()
    assert len(frames) >= 10
    assert frames[0].shape[1] == 3 * 48
    assert "final score 1.00 (success)" in capsys.readouterr().out


def test_without_out_the_picture_lands_in_the_run_folder(tmp_path, monkeypatch):
    from retouch_rl.cli import main

    monkeypatch.chdir(tmp_path)
    assert main(["show-env", "task=ButtonPress", "image_size=32", "expert_steps=2"]) == 0
    assert [p.name for p in tmp_path.iterdir()] == ["runs"]
    (png,) = tmp_path.glob("runs/show_env/*/*/show_env_ButtonPress_standard.png")
    assert png.stat().st_size > 0
