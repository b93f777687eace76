"""ViTacFormer through the framework: `retouch-rl train policy=vitacformer` keeps the lowest
validation loss and exports it, resumes exactly, loads back by family, rolls out under ACT's
temporal ensembling with the paper latency, and is deployed on the histories it was trained on."""
from __future__ import annotations

import json

import pytest
import torch
from hydra import compose, initialize_config_module
from torchrl.envs import Compose, TransformedEnv

from retouch_rl.baseline_signals import ViTacKeys
from retouch_rl.collectors.latency import LatencyConfig
from retouch_rl.collectors.multirate_policy import MultiRatePolicy
from retouch_rl.collectors.policy_loading import load_policy
from retouch_rl.data.synthetic import write_synthetic_dataset
from retouch_rl.modules.vitacformer import ViTacFormerPolicy
from retouch_rl.recipes import evaluate, model_info, train
from retouch_rl.schema import VIEWS, Keys
from retouch_rl.training.checkpoint import CheckpointMismatchError


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("vitac_demos")
    write_synthetic_dataset(root, num_episodes=6, min_length=20, max_length=30, image_size=32, seed=0)
    return root


def config(data_dir, out_dir, *overrides):
    with initialize_config_module("retouch_rl.configs", version_base="1.3"):
        return compose("train", overrides=[
            "policy=vitacformer", "model=tiny", "optim=tiny", "logger=csv", f"data.dir={data_dir}", f"out_dir={out_dir}",
            "device=cpu", "num_threads=1", "batch_size=4", "steps=6", "log_every=1", "ckpt_every=2", "eval_every=2",
            "eval_batches=1", "progress=false", *overrides])


@pytest.fixture(scope="module")
def run(data_dir, tmp_path_factory):
    """One tiny run, evaluated at steps 2, 4, 6."""
    out = tmp_path_factory.mktemp("vitac_run")
    train.main(config(data_dir, out))
    return out


def test_tiny_run_keeps_the_lowest_validation_loss_and_exports_it(run):
    best = torch.load(run / "checkpoints" / "best.pt", weights_only=True)
    final = torch.load(run / "checkpoints" / "final.pt", weights_only=True)
    steps, losses = zip(*final["history"]["eval/loss"].tolist())
    assert steps == (2, 4, 6)
    assert best["step"] == steps[losses.index(min(losses))]  # best.pt: the lowest eval/loss
    assert best["step"] != final["step"]  # in this run, so the export check below tells best from final
    assert best["model_config"]["family"] == "vitacformer"
    policy = load_policy(run / "policy.safetensors")
    assert isinstance(policy, ViTacFormerPolicy) and not policy.training
    for k, v in policy.state_dict().items():  # the export is best.pt's weights, not the final ones
        assert torch.equal(v, best["model"][k]), k
    meta = json.loads((run / "policy.safetensors" / "config.json").read_text())
    assert meta["family"] == "vitacformer" and meta["config"]["name"] == "tiny"
    assert isinstance(load_policy(run / "checkpoints" / "final.pt"), ViTacFormerPolicy)
    scalars = run / "csv" / "train-vitacformer-tiny" / "scalars"
    for term in ("loss_action", "loss_kl", "loss_future_touch", "eval/loss"):
        assert (scalars / f"{term}.csv").is_file(), term


def test_resume_matches_uninterrupted_run(data_dir, tmp_path, interrupt_at):
    overrides = ("ema.enabled=true", "tasks=[PipettePress,BottleGrasp]")
    train.main(config(data_dir, tmp_path / "full", *overrides))
    interrupt_at(5)
    with pytest.raises(KeyboardInterrupt):
        train.main(config(data_dir, tmp_path / "part", *overrides))
    interrupt_at(None)
    assert torch.load(tmp_path / "part" / "checkpoints" / "last.pt", weights_only=True)["step"] == 4
    train.main(config(data_dir, tmp_path / "part", *overrides, "resume=true"))
    full = torch.load(tmp_path / "full" / "checkpoints" / "final.pt", weights_only=True)
    part = torch.load(tmp_path / "part" / "checkpoints" / "final.pt", weights_only=True)
    hist = {k: v.tolist() for k, v in full["history"].items() if not k.startswith("time/")}
    assert hist == {k: v.tolist() for k, v in part["history"].items() if not k.startswith("time/")}
    for k, v in full["model"].items():
        assert torch.equal(v, part["model"][k]), k
    assert int(part["model"]["train_updates"]) == 6  # the teacher-forcing clock resumed with the weights


def test_resume_as_another_family_is_refused(run, data_dir):
    with pytest.raises(CheckpointMismatchError, match="another model config"):
        train.main(config(data_dir, run, "policy=retouch", "resume=true", "eval_every=0"))


def _evaluate_cfg(checkpoint, out_dir, *overrides):
    with initialize_config_module("retouch_rl.configs", version_base="1.3"):
        return compose("evaluate", overrides=[
            f"checkpoint={checkpoint}", "tasks=PipettePress", "rollouts=1", "max_steps=8", "videos=0",
            "image_size=32", f"out_dir={out_dir}", "schedule=temporal_ensemble", "latency.preset=paper", *overrides])


def test_evaluate_rolls_it_out_under_temporal_ensemble_with_the_paper_latency(run, tmp_path):
    out = evaluate.main(_evaluate_cfg(run, tmp_path / "eval"))
    scores = json.loads((out / "scores.json").read_text())
    assert scores["label"] == "vitacformer-temporal_ensemble" and len(scores["scores"]["standard"]["PipettePress"]) == 1
    # The same collector path, step by step: the arm holds its start pose until the first chunk
    # lands after the paper's full-pass latency, then executes the ensemble.
    from retouch_rl.envs import make_env

    model = load_policy(run)
    mr = MultiRatePolicy(model, "temporal_ensemble", latency=LatencyConfig.preset("paper"))
    env = make_env("PipettePress", render=True, image_size=32, seed=0, task_names=model.cfg.task_names)
    env = TransformedEnv(env, Compose(*mr.env_transforms()))
    td = env.rollout(8, mr, break_when_any_done=False)
    delay = mr.latency.steps(True, 0.0)
    assert delay == 3
    start = td[Keys.PROPRIO][0]
    assert all(torch.equal(td[Keys.ACTION][t], start) for t in range(delay))
    assert not torch.equal(td[Keys.ACTION][delay], start)
    assert td[ViTacKeys.PROPRIO_HISTORY].shape == (8, 16, 18)


def test_deployed_history_equals_the_training_windows(tmp_path):
    """An episode recorded through the deployed env transforms, stored as demonstrations and read
    back by HistoryWindows: the histories agree bit for bit at every step, the first 15 included."""
    from retouch_rl.data.dataset import DemoDataset, finalize_dataset
    from retouch_rl.data.episode_writer import EpisodeWriter
    from retouch_rl.data.history_windows import HistoryWindows
    from retouch_rl.envs import expert_policy, make_env
    from retouch_rl.envs.torchrl_env import observation_transforms

    env = make_env("ButtonPress", render=True, image_size=16, seed=1, expert_labels=True)
    env = TransformedEnv(env, Compose(*observation_transforms(ViTacFormerPolicy.observation_keys)))
    td = env.rollout(40, expert_policy(), break_when_any_done=False)
    length = td.shape[0]
    writer = EpisodeWriter(tmp_path / "rec", tasks=["ButtonPress"], control_dt=env.base_env.control_dt,
                           image_shape=(16, 16, 3))
    steps = {k: td[k] for k in (Keys.TACTILE, Keys.PROPRIO, Keys.ACTION)}
    steps.update({f"images/{v}": td[Keys.IMAGES, v] for v in VIEWS})
    for _ in range(2):  # the split holds one episode out
        writer.write(steps, task="ButtonPress", success=False)
    finalize_dataset(tmp_path / "rec")
    ds = DemoDataset(tmp_path / "rec")
    windows = HistoryWindows(ds).read([0] * length, list(range(length)))
    for key in (ViTacKeys.PROPRIO_HISTORY, ViTacKeys.TOUCH_HISTORY):
        assert torch.equal(td[key], windows[key]), key
    assert td[ViTacKeys.TOUCH_HISTORY][:, :, 15:].abs().sum() > 0  # the pressing steps have a touch difference


def test_model_info_counts_vitacformer(capsys):
    with initialize_config_module("retouch_rl.configs", version_base="1.3"):
        cfg = compose("model_info", overrides=["policy=vitacformer", "model=small"])
    model_info.main(cfg)
    text = capsys.readouterr().out
    total = int(next(line for line in text.splitlines() if line.startswith("total")).split()[-1].replace(",", ""))
    assert text.startswith("model vitacformer small")
    assert total == sum(p.numel() for p in ViTacFormerPolicy().parameters())


# --- bad input: one line, before compute --------------------------------------------------------
def _one_line(excinfo) -> str:
    message = str(excinfo.value)
    assert "\n" not in message
    return message


@pytest.mark.parametrize("override, match", [
    ("policy=rdp_typo", "policy: expected one of retouch, vitacformer, rdp"),
    ("model.ctx_dim=96", "model.ctx_dim: not a field of policy=vitacformer"),
    ("variant=pi0", "variant: policy=vitacformer has no variants"),
    ("state_noise=0.5", "state_noise: a ReTouch option"),
    ("data.key_names=torchrl", "data.key_names: policy=vitacformer reads its windows in our names"),
    ("data.tactile_augment.dropout=0.1", "data.tactile_augment: .* policy=vitacformer reads touch histories"),
])
def test_bad_train_config_fails_in_one_line(data_dir, tmp_path, override, match):
    cfg = config(data_dir, tmp_path / "bad", override)
    with pytest.raises(ValueError, match=match) as excinfo:
        train.check_config(cfg)
    _one_line(excinfo)
    assert not (tmp_path / "bad").exists()


def test_blocking_is_refused_for_vitacformer(run, tmp_path):
    with pytest.raises(ValueError, match="schedule: 'blocking' refines inside the chunk") as excinfo:
        evaluate.main(_evaluate_cfg(run, tmp_path / "eval", "schedule=blocking"))
    assert "temporal_ensemble" in _one_line(excinfo)


def test_reliance_probes_are_refused_for_vitacformer(run, tmp_path):
    with pytest.raises(ValueError, match="probes: change the observations") as excinfo:
        evaluate.main(_evaluate_cfg(run, tmp_path / "eval", "probes=[zero_taxels]"))
    _one_line(excinfo)


def test_damaged_export_fails_in_one_line(run, tmp_path):
    import shutil

    export = tmp_path / "export"
    shutil.copytree(run / "policy.safetensors", export)
    weights = export / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[-5] ^= 0xFF
    weights.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="model.safetensors") as excinfo:
        load_policy(export)
    _one_line(excinfo)
    meta = json.loads((export / "config.json").read_text())
    meta["family"] = "nosuch"
    (export / "config.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="config.json") as excinfo:
        load_policy(export)
    _one_line(excinfo)
