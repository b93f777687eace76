"""`retouch-rl train` end to end on a tiny generated dataset: losses fall, resume is exact, bad
input fails before compute, every variant trains, stage-1 weights initialise and stay frozen."""
from __future__ import annotations

import pytest
import torch
from hydra import compose, initialize_config_module

from retouch_rl.data.synthetic import write_synthetic_dataset
from retouch_rl.modules.configuration import VARIANTS, PolicyConfig
from retouch_rl.modules.tactile_encoder import TactilePatchEncoder, TPEConfig
from retouch_rl.recipes import train
from retouch_rl.training.checkpoint import CheckpointMismatchError
from retouch_rl.training.nan_guard import NonFiniteLossError


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("demos")
    write_synthetic_dataset(root, num_episodes=10, min_length=20, max_length=40, image_size=32, seed=0)
    return root


def config(data_dir, out_dir, *overrides):
    with initialize_config_module("retouch_rl.configs", version_base="1.3"):
        return compose("train", overrides=[
            "model=tiny", "optim=tiny", "logger=csv", f"data.dir={data_dir}", f"out_dir={out_dir}",
            "device=cpu", "num_threads=1", "batch_size=4", "steps=8", "log_every=1", "ckpt_every=4", "eval_every=0",
            "eval_batches=1", "freeze_tpe_steps=0", "progress=false", *overrides])


def history(run_dir, name="final.pt"):
    ckpt = torch.load(run_dir / "checkpoints" / name, weights_only=True)
    return {k: v.tolist() for k, v in ckpt["history"].items() if not k.startswith("time/")}, ckpt


def test_tiny_run_losses_fall_and_writes_its_outputs(data_dir, tmp_path):
    train.main(config(data_dir, tmp_path, "steps=40", "ckpt_every=20", "eval_every=20"))
    hist, ckpt = history(tmp_path)
    loss = [v for _, v in hist["loss"]]
    assert sum(loss[-8:]) / 8 < 0.8 * sum(loss[:8]) / 8
    assert [s for s, _ in hist["eval/loss"]] == [20, 40]
    for name in ("config.yaml", "loss_curves.png", "policy.safetensors/model.safetensors", "checkpoints/last.pt"):
        assert (tmp_path / name).is_file(), name
    scalars = tmp_path / "csv" / "train-tiny-full" / "scalars"
    for term in ("loss_act_fore", "loss_act_hid", "loss_align", "loss_update", "grad_norm", "lr/policy"):
        assert (scalars / f"{term}.csv").is_file(), term
    assert ckpt["split_id"] and ckpt["layout"] and ckpt["model_config"]["name"] == "tiny"


def test_resume_matches_uninterrupted_run(data_dir, tmp_path, interrupt_at):
    overrides = ("ema.enabled=true", "freeze_tpe_steps=3")
    train.main(config(data_dir, tmp_path / "full", *overrides))
    interrupt_at(6)
    with pytest.raises(KeyboardInterrupt):
        train.main(config(data_dir, tmp_path / "part", *overrides))
    interrupt_at(None)
    assert torch.load(tmp_path / "part" / "checkpoints" / "last.pt", weights_only=True)["step"] == 4
    train.main(config(data_dir, tmp_path / "part", *overrides, "resume=true"))
    full, a = history(tmp_path / "full")
    part, b = history(tmp_path / "part")
    assert [v for _, v in full["loss"]] == [v for _, v in part["loss"]]
    assert full == part
    for k, v in a["model"].items():
        assert torch.equal(v, b["model"][k]), k
    csv = (tmp_path / "part" / "csv" / "train-tiny-full" / "scalars" / "loss.csv").read_text().split()
    assert [int(r.split(",")[0]) for r in csv] == list(range(1, 9))  # one row per step after the resume


def test_fresh_run_refuses_an_existing_run_dir(data_dir, tmp_path):
    train.main(config(data_dir, tmp_path, "steps=2", "ckpt_every=2"))
    with pytest.raises(FileExistsError, match="resume=true"):
        train.main(config(data_dir, tmp_path, "steps=2"))


def test_resume_with_another_preset_is_rejected(data_dir, tmp_path):
    train.main(config(data_dir, tmp_path, "steps=2", "ckpt_every=2"))
    with pytest.raises(CheckpointMismatchError, match="model config"):
        train.main(config(data_dir, tmp_path, "steps=4", "resume=true", "model.expert_dim=48"))


def test_resume_on_a_resplit_dataset_is_rejected(tmp_path):
    from retouch_rl.data.dataset import finalize_dataset

    write_synthetic_dataset(tmp_path / "d", num_episodes=10, min_length=20, max_length=30, image_size=32)
    train.main(config(tmp_path / "d", tmp_path / "run", "steps=2", "ckpt_every=2"))
    finalize_dataset(tmp_path / "d", seed=5)  # a different train/test split of the same episodes
    with pytest.raises(CheckpointMismatchError, match="data split"):
        train.main(config(tmp_path / "d", tmp_path / "run", "steps=4", "resume=true"))


def test_missing_dataset_fails_before_compute(tmp_path):
    with pytest.raises(FileNotFoundError, match="data.dir"):
        train.main(config(tmp_path / "nowhere", tmp_path / "run"))
    assert not (tmp_path / "run" / "checkpoints").exists()


def test_empty_split_fails_before_compute(tmp_path):
    write_synthetic_dataset(tmp_path / "d", num_episodes=2, test_fraction=0.0, image_size=32)
    with pytest.raises(ValueError, match="'test' split is empty"):
        train.main(config(tmp_path / "d", tmp_path / "run"))


def test_unknown_variant_is_a_config_error(data_dir, tmp_path):
    with pytest.raises(Exception, match="variant"):
        train.main(config(data_dir, tmp_path, "variant=not_a_variant"))


def test_nan_loss_stops_and_keeps_the_last_good_checkpoint(data_dir, tmp_path):
    # an absurd learning rate blows the weights up after the first update
    with pytest.raises(NonFiniteLossError, match=r"is (nan|inf) at step \d+") as err:
        train.main(config(data_dir, tmp_path, "steps=20", "ckpt_every=1", "optim.lr=1e30", "optim.lr_final=1e29",
                          "optim.warmup_steps=0"))
    kept = torch.load(tmp_path / "checkpoints" / "last.pt", weights_only=True)
    assert kept["step"] == err.value.step
    assert all(torch.isfinite(v).all() for v in kept["model"].values() if v.is_floating_point())


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_each_variant_trains_a_few_steps(data_dir, tmp_path, variant):
    train.main(config(data_dir, tmp_path, f"variant={variant}", "steps=2", "ckpt_every=2"))
    hist, ckpt = history(tmp_path)
    assert ckpt["model_config"]["variant"] == variant and len(hist["loss"]) == 2


def test_selected_tasks_only(data_dir, tmp_path):
    from retouch_rl.data.dataset import DemoDataset
    ds = DemoDataset(data_dir)
    task = ds.episodes[ds.split.train[0]].task
    train.main(config(data_dir, tmp_path, f"tasks=[{task}]", "steps=1", "ckpt_every=1"))
    with pytest.raises(ValueError, match="tasks"):
        train.main(config(data_dir, tmp_path / "b", "tasks=[NoSuchTask]", "steps=1"))


def test_stage1_weights_initialise_both_tpes_and_stay_frozen(data_dir, tmp_path):
    tpe_cfg = TPEConfig.preset(PolicyConfig.preset("tiny").tpe_preset)
    torch.manual_seed(7)
    encoder = TactilePatchEncoder(tpe_cfg)
    encoder.save(tmp_path / "encoder.safetensors")
    train.main(config(data_dir, tmp_path / "run", f"tpe_init={tmp_path / 'encoder.safetensors'}",
                      "steps=3", "ckpt_every=3", "freeze_tpe_steps=3"))
    _, ckpt = history(tmp_path / "run")
    learned = {k: v for k, v in encoder.state_dict().items() if not k.startswith("taxel_")}
    for expert in ("fae", "hae"):
        for k, v in learned.items():
            assert torch.equal(ckpt["model"][f"{expert}.tactile.{k}"], v), (expert, k)


def test_stage1_encoder_of_another_preset_is_rejected(data_dir, tmp_path):
    TactilePatchEncoder(TPEConfig.preset("small")).save(tmp_path / "small_encoder.safetensors")
    with pytest.raises(ValueError, match="do not fit"):
        train.main(config(data_dir, tmp_path / "run", f"tpe_init={tmp_path / 'small_encoder.safetensors'}"))
    assert not (tmp_path / "run" / "checkpoints").exists()
