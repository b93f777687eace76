"""EpisodeWriter: a kill mid-write never leaves a partial episode, and a new writer resumes."""
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np

from retouch_rl.data import DemoDataset, EpisodeWriter
from retouch_rl.data.synthetic import synthetic_episode

WRITER = textwrap.dedent(
    """
    import sys, numpy as np
    from retouch_rl.data import EpisodeWriter
    from retouch_rl.data.synthetic import synthetic_episode
    w = EpisodeWriter(sys.argv[1], tasks=["A"], control_dt=0.02, image_shape=(64, 64, 3))
    rng = np.random.default_rng(0)
    while True:  # until killed
        w.write(synthetic_episode(rng, 120, 64), task="A", success=True)
    """
)


def test_kill_mid_write_leaves_only_whole_episodes_and_resume_appends(tmp_path):
    root = tmp_path / "d"
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(root)])
    try:
        deadline = time.time() + 60
        while time.time() < deadline:
            done = [p for p in (root / "episodes").glob("ep_*")] if (root / "episodes").exists() else []
            if len(done) >= 3:
                break
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
    ds = DemoDataset(root)
    n = len(ds)
    assert n >= 3
    ds.verify()  # every visible episode is whole: sizes and crc32 of every file
    w = EpisodeWriter(root, tasks=["A"], control_dt=0.02, image_shape=(64, 64, 3))
    assert not [p for p in (root / "episodes").iterdir() if p.name.startswith(".tmp-")]
    assert w.write(synthetic_episode(np.random.default_rng(1), 7, 64), task="A", success=True) == n
    again = DemoDataset(root)
    assert len(again) == n + 1 and again.episodes[n].length == 7


def test_written_episode_is_a_tensordict_memmap(tmp_path):
    w = EpisodeWriter(tmp_path / "d", tasks=["A"], control_dt=0.02, image_shape=(8, 8, 3))
    steps = synthetic_episode(np.random.default_rng(0), 5, 8)
    w.write(steps, task="A", success=True, score=0.9, setting="standard", seed=3)
    ds = DemoDataset(tmp_path / "d")
    td = ds.episode_td(0)
    assert td.batch_size == (5,)
    assert (td["images", "front"] == steps["images/front"]).all()
    assert (td["tactile"] == steps["tactile"]).all()
    ep = ds.episodes[0]
    assert (ep.task, ep.score, ep.success, ep.seed, ep.length) == ("A", 0.9, True, 3, 5)
