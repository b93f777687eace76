"""collect and evaluate through the TorchRL collectors chosen on the command line (collector=, workers=)."""
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

from retouch_rl.collectors.builders import EnvConfig
from retouch_rl.collectors.evaluation import collector_rollouts, worker_quotas
from retouch_rl.collectors.latency import LatencyConfig
from retouch_rl.collectors.multirate_policy import MultiRatePolicy
from retouch_rl.modules.configuration import PolicyConfig
from retouch_rl.modules.policy import ReTouchPolicy
from retouch_rl.schema import Keys

CONFIGS = str(Path(__file__).resolve().parents[1] / "configs")
CLI = str(Path(sys.executable).with_name("retouch-rl"))


def tiny_multirate():
    torch.manual_seed(0)
    return MultiRatePolicy(ReTouchPolicy(PolicyConfig.preset("tiny")).eval(), "blocking",
                           latency=LatencyConfig.preset("paper"), seed=3)


def test_worker_quotas_count_every_rollout_once():
    assert worker_quotas(5, 2) == [3, 2] and worker_quotas(1, 2) == [1, 0] and sum(worker_quotas(7, 3)) == 7


def test_collector_rollouts_are_worker_major_and_do_not_depend_on_arrival_order():
    """multi_async hands out batches as workers finish them; the rollouts still come out in the
    worker-major order, the same episodes as multi_sync's, each worker's first from its own seed."""
    from retouch_rl.envs import make_env

    env_cfg = EnvConfig(task="ButtonPress", render=True, image_size=32)
    runs = {kind: collector_rollouts(tiny_multirate(), env_cfg, kind=kind, workers=2, rollouts=3, seed=5,
                                     max_steps=12, keep=3, batch_steps=8)
            for kind in ("multi_sync", "multi_async")}
    (scores, kept), (scores_async, kept_async) = runs["multi_sync"], runs["multi_async"]
    assert len(scores) == 3 and scores == scores_async
    assert [td.batch_size[0] for td in kept] == [12, 12, 12]  # max_steps ends each episode
    for a, b in zip(kept, kept_async):
        torch.testing.assert_close(a[Keys.PROPRIO], b[Keys.PROPRIO], rtol=0, atol=0)
        torch.testing.assert_close(a[Keys.CHUNK], b[Keys.CHUNK], rtol=0, atol=0)
    assert [int(td["worker"][0]) for td in kept] == [0, 0, 1]  # quotas [2, 1]
    for i, seed in ((0, 5), (2, 6)):  # rollout 0: worker 0's first episode, rollout 2: worker 1's
        start = make_env("ButtonPress", render=True, image_size=32, seed=seed).reset()
        assert torch.equal(kept[i][Keys.IMAGES, "front"][0], start[Keys.IMAGES, "front"])
    assert not torch.equal(kept[0][Keys.IMAGES, "front"][0], kept[1][Keys.IMAGES, "front"][0])  # a new draw


def evaluate_cfg(tmp_path, *overrides):
    with initialize_config_dir(config_dir=CONFIGS, version_base="1.3"):
        return compose("evaluate", overrides=["tasks=ButtonPress", "image_size=32", f"out_dir={tmp_path}", *overrides])


def test_evaluate_a_checkpoint_on_two_workers_counts_exactly_the_rollouts_in_the_same_files(tmp_path):
    """The multi-rate policy's primer is on each worker's env (a policy without its state fails at its
    first step); the table, JSON and videos are those of collector=single."""
    from retouch_rl.recipes import evaluate

    export = ReTouchPolicy(PolicyConfig.preset("tiny")).export_deployable(tmp_path / "policy.safetensors")
    evaluate.main(evaluate_cfg(tmp_path / "run", f"checkpoint={export}", "collector=multi_sync", "workers=2",
                               "rollouts=3", "max_steps=10", "videos=1"))
    scores = json.loads((tmp_path / "run" / "scores.json").read_text())
    assert scores["label"] == "full-blocking" and len(scores["scores"]["standard"]["ButtonPress"]) == 3
    assert (tmp_path / "run" / "scores.md").read_text().startswith("| policy | setting | ButtonPress | Avg |")
    (video,) = (tmp_path / "run" / "videos").glob("*.mp4")
    assert video.name == "full-blocking_standard_ButtonPress_0.mp4" and video.stat().st_size > 1000


@pytest.mark.parametrize("override, field", [("collector=threads", "collector"), ("workers=0", "workers"),
                                             ("workers=2", "workers: collector=single runs 1 worker"),
                                             ("collector=multi_async workers=1", "needs >= 2 workers")])
def test_evaluate_refuses_a_bad_collector_before_loading_or_writing(tmp_path, override, field):
    from retouch_rl.recipes import evaluate

    with pytest.raises(ValueError, match=field) as err:
        evaluate.main(evaluate_cfg(tmp_path / "out", "policy=expert", *override.split()))
    assert "\n" not in str(err.value) and not (tmp_path / "out").exists()


@pytest.mark.slow
def test_cli_collect_on_two_multisync_workers_then_evaluate_on_ray(tmp_path):
    collect = subprocess.run([CLI, "collect", "task=ButtonPress", "episodes=2", "collector=multi_sync", "workers=2",
                              "image_size=32", "frames_per_batch=40", "progress=false", f"out_dir={tmp_path / 'demos'}"],
                             capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert collect.returncode == 0, collect.stderr[-2000:]
    assert "2 episodes" in collect.stdout
    evaluate = subprocess.run([CLI, "evaluate", "policy=expert", "tasks=ButtonPress", "collector=ray", "workers=2",
                               "rollouts=4", "image_size=32", "videos=0", f"out_dir={tmp_path / 'eval'}"],
                              capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert evaluate.returncode == 0, evaluate.stderr[-2000:]
    scores = json.loads((tmp_path / "eval" / "scores.json").read_text())
    assert len(scores["scores"]["standard"]["ButtonPress"]) == 4
