"""collect: real scripted experts through a TorchRL collector; successful episodes only; resumable."""
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from retouch_rl.data import DemoDataset

CONFIGS = str(Path(__file__).resolve().parents[1] / "configs")
TASK = "ButtonPress"  # the quickest expert


def collect_cfg(out, episodes, **kw):
    over = [f"task={TASK}", f"episodes={episodes}", f"out={out}", "image_size=32", "num_workers=1", "frames_per_batch=64", "progress=false"]
    over += [f"{k}={v}" for k, v in kw.items()]
    with initialize_config_dir(config_dir=CONFIGS, version_base="1.3"):
        return compose("collect", overrides=over)


def run_collect(out, episodes):
    from retouch_rl.recipes import collect

    collect.main(collect_cfg(out, episodes))


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    out = tmp_path_factory.mktemp("col") / "d"
    run_collect(out, 2)
    return out


def test_collect_stores_successful_expert_episodes(collected):
    ds = DemoDataset(collected)
    ds.verify()
    assert len(ds) == 2 and all(e.success and e.task == TASK and e.score == 1.0 for e in ds.episodes)
    assert ds.meta.instructions[TASK]
    assert ds.meta.image_shape == (32, 32, 3) and ds.meta.fps == pytest.approx(50.0)
    a = ds.arrays(0)
    assert a["score"][-1] == 1.0 and a["images/front"].dtype.name == "uint8"
    state = json.loads((collected / "collect_state.json").read_text())
    assert state[f"{TASK}/standard"]["attempts"] >= 2
    assert (collected / "split.json").exists() and ds.stats.split_id == ds.split_id


def test_setting_params_fix_what_the_cameras_see(collected, tmp_path):
    import numpy as np

    from retouch_rl.recipes import collect

    def first_views(root):
        ds = DemoDataset(root)
        return [np.asarray(ds.arrays(i)["images/front"][0]) for i in range(len(ds))]

    drawn = first_views(collected)
    assert not np.array_equal(drawn[0], drawn[1])  # the pedestal is drawn anew per episode
    collect.main(collect_cfg(tmp_path / "fixed", 2, setting_params="{x:0.56,y:0.0,height:0.06}"))
    fixed = first_views(tmp_path / "fixed")
    assert np.array_equal(fixed[0], fixed[1])  # held in place: only the hidden actuation force differs
    with pytest.raises(ValueError, match="unknown setting_params"):
        collect.main(collect_cfg(tmp_path / "bad", 1, setting_params="{heigth:0.06}"))


def test_collect_again_with_the_same_target_adds_nothing(collected):
    before = sorted(p.name for p in (collected / "episodes").iterdir())
    run_collect(collected, 2)
    assert sorted(p.name for p in (collected / "episodes").iterdir()) == before


KILLED = textwrap.dedent(
    """
    import sys
    sys.path.insert(0, {tests!r})
    from test_data_collect import run_collect
    run_collect(sys.argv[1], 4)
    """
)


def test_resume_after_a_kill_mid_collection(tmp_path):
    out = tmp_path / "d"
    env = {**os.environ, "RL_WARNINGS": "False"}
    proc = subprocess.Popen([sys.executable, "-c", KILLED.format(tests=str(Path(__file__).parent)), str(out)], env=env)
    try:
        deadline = time.time() + 120
        while time.time() < deadline and proc.poll() is None:
            if (out / "episodes").exists() and len(list((out / "episodes").glob("ep_*"))) >= 1:
                break
            time.sleep(0.1)
        assert proc.poll() is None, "the collection finished before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
    n_killed = len(DemoDataset(out))
    assert 1 <= n_killed < 4
    run_collect(out, 4)
    ds = DemoDataset(out)
    ds.verify()
    assert len(ds) == 4
    crcs = [e.files["tactile"]["crc32"] for e in ds.episodes]
    assert len(set(crcs)) == 4, "a resumed run replayed an episode"
    runs = {e.seed for e in ds.episodes}
    assert len(runs) == 2  # episodes from the killed run and from the resumed run, each with its own seed
    assert json.loads((out / "collect_state.json").read_text())[f"{TASK}/standard"]["runs"] == 2


def test_two_workers_collect_through_multisync(tmp_path):
    from retouch_rl.recipes import collect

    collect.main(collect_cfg(tmp_path / "d", 2, num_workers=2, frames_per_batch=40))
    ds = DemoDataset(tmp_path / "d")
    ds.verify()
    assert len(ds) == 2 and all(e.success for e in ds.episodes)
