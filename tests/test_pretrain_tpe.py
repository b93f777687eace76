"""`retouch-rl pretrain_tpe` on a tiny generated dataset: the sampled frames, falling losses and
improving held-out diagnostics, the exported encoder feeding stage 2, and resume."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_module

from retouch_rl.data.dataset import DemoDataset
from retouch_rl.data.synthetic import write_synthetic_dataset
from retouch_rl.recipes import pretrain_tpe, train
from retouch_rl.schema import HISTORY, HORIZON, Keys
from retouch_rl.training.tpe_frames import TPEFrameLoader


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("demos")
    write_synthetic_dataset(root, num_episodes=10, min_length=6, max_length=40, image_size=32, seed=1)
    return root


def config(name, data_dir, out_dir, *overrides):
    with initialize_config_module("retouch_rl.configs", version_base="1.3"):
        return compose(name, overrides=[
            "model=tiny", "optim=tiny", "logger=csv", f"data.dir={data_dir}", f"out_dir={out_dir}", "device=cpu", "num_threads=1",
            "log_every=1", "eval_batches=2", "progress=false", *overrides])


def test_examples_are_two_history_and_two_future_frames_of_their_window(data_dir):
    ds = DemoDataset(data_dir)
    loader = TPEFrameLoader(ds, "train", batch_size=64, seed=3)
    for k in range(3):
        batch = loader.get_batch(k)
        episodes, starts = loader.sampler.index.locate(loader.sampler.batch(k))
        picks = loader.frame_indices(k, episodes, starts)
        assert batch[Keys.TACTILE].shape == (64, 4, 5, 120, 3)
        for i, (e, t) in enumerate(zip(episodes, starts)):
            length = ds.episodes[int(e)].length
            assert all(max(0, t - HISTORY + 1) <= j <= t for j in picks[i, :2])
            assert all(t <= j <= min(t + HORIZON - 1, length - 1) for j in picks[i, 2:])
            stored = np.asarray(ds.arrays(int(e))["tactile"])[picks[i]]
            assert np.array_equal(batch[Keys.TACTILE][i].numpy(), stored)
        assert torch.equal(batch[Keys.TACTILE], loader.get_batch(k)[Keys.TACTILE])  # pure in (seed, k)


def test_ranks_draw_disjoint_shards_of_the_global_batch(data_dir):
    ds = DemoDataset(data_dir)
    whole = TPEFrameLoader(ds, batch_size=8, seed=0, world_size=1).sampler
    shards = [TPEFrameLoader(ds, batch_size=4, seed=0, rank=r, world_size=2).sampler for r in (0, 1)]
    sampler_whole = type(whole)(whole.index, batch_size=8, seed=0)
    assert np.array_equal(np.concatenate([s.batch(5) for s in shards]), sampler_whole.batch(5))


def test_nan_in_stored_tactile_names_the_episode(tmp_path, record_crc):
    from retouch_rl.data import format as fmt

    ds = write_synthetic_dataset(tmp_path, num_episodes=4, min_length=5, max_length=5, image_size=16)
    ep = ds.episodes[ds.split.train[0]]
    stored = np.memmap(fmt.field_file(ep.path, "tactile"), dtype=np.float32, mode="r+")
    stored[:] = np.nan  # every frame of that episode
    stored.flush()
    record_crc(ep.path, "tactile")  # as another writer would store it: only the NaN check finds it
    loader = TPEFrameLoader(DemoDataset(tmp_path), batch_size=16, seed=0)
    with pytest.raises(ValueError, match=rf"NaN/inf in stored tactile of episode {ep.index}"):
        for k in range(20):
            loader.get_batch(k)


def test_tiny_pretraining_improves_and_its_encoder_starts_stage_two(data_dir, tmp_path):
    run = tmp_path / "stage1"
    pretrain_tpe.main(config("pretrain_tpe", data_dir, run, "steps=60", "batch_size=16", "ckpt_every=30",
                             "eval_every=30"))
    ckpt = torch.load(run / "checkpoints" / "final.pt", weights_only=True)
    hist = {k: [v for _, v in t.tolist()] for k, t in ckpt["history"].items()}
    for term in ("loss", "loss_force", "loss_distribution", "loss_contact"):
        assert np.mean(hist[term][-10:]) < np.mean(hist[term][:10]), term
    diag = json.loads((run / "diagnostics.json").read_text())
    assert set(diag) >= {"contact_f1", "patch_distribution_kl", "active_force_l2", "active_force_cosine",
                         "inactive_force_magnitude", "force_strength_pearson"}
    assert len(hist["diag/contact_f1"]) == 2  # every eval_every steps and at the end
    for name in ("encoder.safetensors", "loss_curves.png", "patch_reconstruction.png", "config.yaml"):
        assert (run / name).is_file(), name
    # stage 2 from these weights: both experts' encoders start equal to the exported one
    train.main(config("train", data_dir, tmp_path / "stage2", f"tpe_init={run / 'encoder.safetensors'}",
                      "steps=2", "batch_size=2", "ckpt_every=2", "freeze_tpe_steps=2", "eval_batches=1"))
    policy = torch.load(tmp_path / "stage2" / "checkpoints" / "final.pt", weights_only=True)["model"]
    for k, v in ckpt["model"].items():
        if k.startswith("encoder.") and "taxel_" not in k:
            for expert in ("fae", "hae"):
                assert torch.equal(policy[f"{expert}.tactile.{k[8:]}"], v), (expert, k)


def test_single_head_variant_trains(data_dir, tmp_path):
    pretrain_tpe.main(config("pretrain_tpe", data_dir, tmp_path, "pretrain_tpe_loss=single_head", "steps=3",
                             "batch_size=4", "ckpt_every=3", "eval_every=0"))
    diag = json.loads((tmp_path / "diagnostics.json").read_text())
    assert diag["heads"] == "single_head" and 0.0 <= diag["contact_f1"] <= 1.0


def test_pretraining_resume_matches_uninterrupted_run(data_dir, tmp_path, interrupt_at):
    args = ("steps=6", "batch_size=4", "ckpt_every=3", "eval_every=3")
    pretrain_tpe.main(config("pretrain_tpe", data_dir, tmp_path / "full", *args))
    interrupt_at(4)
    with pytest.raises(KeyboardInterrupt):
        pretrain_tpe.main(config("pretrain_tpe", data_dir, tmp_path / "part", *args))
    interrupt_at(None)
    pretrain_tpe.main(config("pretrain_tpe", data_dir, tmp_path / "part", *args, "resume=true"))
    a, b = (torch.load(tmp_path / r / "checkpoints" / "final.pt", weights_only=True) for r in ("full", "part"))
    drop = lambda h: {k: v for k, v in h.items() if not k.startswith("time/")}  # noqa: E731
    assert drop(a["history"]).keys() == drop(b["history"]).keys()
    for k, v in drop(a["history"]).items():
        assert torch.equal(v, b["history"][k]), k
    for k, v in a["model"].items():
        assert torch.equal(v, b["model"][k]), k


def test_pretraining_resume_with_another_config_is_refused_and_writes_nothing(data_dir, tmp_path):
    import hashlib

    from retouch_rl.training.checkpoint import CheckpointMismatchError

    run = tmp_path / "run"
    pretrain_tpe.main(config("pretrain_tpe", data_dir, run, "steps=2", "batch_size=4", "ckpt_every=2", "eval_every=0"))
    before = {p: hashlib.sha256(p.read_bytes()).hexdigest() for p in run.rglob("*") if p.is_file()}
    with pytest.raises(CheckpointMismatchError, match=r"batch_size: checkpoint 4 vs this run 8"):
        pretrain_tpe.main(config("pretrain_tpe", data_dir, run, "steps=2", "batch_size=8", "ckpt_every=2",
                                 "eval_every=0", "resume=true"))
    assert {p: hashlib.sha256(p.read_bytes()).hexdigest() for p in run.rglob("*") if p.is_file()} == before


@pytest.mark.parametrize("override, field", [("optim.grad_clip=-1", "optim.grad_clip"), ("eval_batches=0", "eval_batches"),
                                             ("log_every=0", "log_every"), ("frames.future=0", "frames.future")])
def test_pretraining_bad_values_are_refused_before_any_write(data_dir, tmp_path, override, field):
    with pytest.raises(ValueError, match=field):
        pretrain_tpe.main(config("pretrain_tpe", data_dir, tmp_path / "run", "steps=2", override))
    assert not (tmp_path / "run").exists()


def test_the_exported_encoder_carries_a_sha256_that_a_flipped_weight_fails(data_dir, tmp_path):
    from safetensors import safe_open

    from retouch_rl.integrity import IntegrityError
    from retouch_rl.modules.action_expert import tpe_config
    from retouch_rl.modules.configuration import PolicyConfig
    from retouch_rl.modules.policy import ReTouchPolicy
    from retouch_rl.objectives.tpe_pretraining import TPEPretrainLoss

    path = TPEPretrainLoss.build(tpe_config(PolicyConfig.preset("tiny"))).export_encoder(tmp_path / "e.safetensors")
    with safe_open(str(path), framework="pt") as fh:
        assert len(fh.metadata()["sha256"]) == 64
    ReTouchPolicy(PolicyConfig.preset("tiny")).load_pretrained_tpe(path)  # verifies
    blob = bytearray(path.read_bytes())
    blob[-2] ^= 0x01  # a low bit of the last float: still finite
    path.write_bytes(bytes(blob))
    with pytest.raises(IntegrityError, match=r"e\.safetensors: tensors do not match the sha256"):
        ReTouchPolicy(PolicyConfig.preset("tiny")).load_pretrained_tpe(path)
