"""ViTacFormer, the ACT-style baseline: its touch signal, model, loss and training windows."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.distributions import Normal, kl_divergence

from retouch_rl.baseline_signals import HISTORY_FRAMES, ViTacKeys, tactile_features
from retouch_rl.data import write_synthetic_dataset
from retouch_rl.data.history_windows import HistoryWindows, history_frames, touch_stats
from retouch_rl.data.window_sampler import WindowIndex, WindowSampler
from retouch_rl.modules.vitacformer import ViTacFormerConfig, ViTacFormerPolicy
from retouch_rl.objectives.vitacformer_loss import ViTacFormerLoss
from retouch_rl.schema import HORIZON, STATE_DIM, Keys


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    root = tmp_path_factory.mktemp("vitac") / "demos"
    return write_synthetic_dataset(root, num_episodes=6, image_size=16, min_length=24, max_length=30, seed=3)


@pytest.fixture(scope="module")
def windows(demos):
    return HistoryWindows(demos)


def _policy(windows, **overrides) -> ViTacFormerPolicy:
    torch.manual_seed(0)
    cfg = ViTacFormerConfig.preset("tiny", num_tasks=len(windows.dataset.meta.tasks), **overrides)
    policy = ViTacFormerPolicy(cfg, windows.dataset.layout)
    policy.set_normalization(windows.dataset.stats, touch_stats(windows))
    return policy


def _batch(windows, starts=(0, 5, 17, 23)):
    episodes = [i % len(windows.dataset) for i in range(len(starts))]
    return windows.read(episodes, list(starts))


# --- the touch signal -------------------------------------------------------------------------
def test_tactile_features_are_resultant_force_and_its_difference():
    frames = torch.zeros(2, 5, 120, 3)
    frames[0, 1, 0] = torch.tensor([1.0, 2.0, 3.0])
    frames[0, 1, 5] = torch.tensor([0.5, 0.0, 1.0])
    frames[1, 1, 0] = torch.tensor([2.0, 2.0, 2.0])
    frames[1, 4, 119] = torch.tensor([0.0, -1.0, 4.0])
    out = tactile_features(frames)
    assert out.shape == (2, 30)
    expected = torch.zeros(2, 30)
    expected[0, 3:6] = torch.tensor([1.5, 2.0, 4.0])  # finger 1: the sum of its two pressed taxels
    expected[1, 3:6] = torch.tensor([2.0, 2.0, 2.0])
    expected[1, 12:15] = torch.tensor([0.0, -1.0, 4.0])  # finger 4
    expected[1, 18:21] = torch.tensor([0.5, 0.0, -2.0])  # finger 1's difference; frame 0's is zero
    expected[1, 27:30] = torch.tensor([0.0, -1.0, 4.0])
    torch.testing.assert_close(out, expected)
    # Leading dims pass through: (B, T, 5, 120, 3) -> (B, T, 30).
    assert tactile_features(frames.expand(3, -1, -1, -1, -1)).shape == (3, 2, 30)


def test_tactile_features_refuse_a_frame_without_force_axes():
    with pytest.raises(ValueError, match="tactile frames: expected shape"):
        tactile_features(torch.zeros(2, 5, 120))


# --- the windows ------------------------------------------------------------------------------
def test_history_windows_pad_at_the_start_and_mask_past_the_end(windows):
    ds = windows.dataset
    ep = ds.episodes[0]
    maps, last = ds.arrays(0), ep.length - 1
    raw = tactile_features(torch.from_numpy(np.array(maps["tactile"], dtype=np.float64))).float()  # recomputed
    td = windows.read([0, 0, 0], [3, 20, last - 4])
    assert td[ViTacKeys.PROPRIO_HISTORY].shape == (3, HISTORY_FRAMES, STATE_DIM)
    assert td[ViTacKeys.TOUCH_HISTORY].shape == (3, HISTORY_FRAMES, 30)
    # t = 3: the 12 frames before the start repeat frame 0 (whose difference is zero), then 1..3.
    hist = torch.from_numpy(np.array(maps["proprio"]))[[0] * 12 + [0, 1, 2, 3]]
    torch.testing.assert_close(td[ViTacKeys.PROPRIO_HISTORY][0], hist)
    torch.testing.assert_close(td[ViTacKeys.TOUCH_HISTORY][0], raw[[0] * 13 + [1, 2, 3]])
    assert (td[ViTacKeys.TOUCH_HISTORY][0, :13, 15:] == 0).all()
    # t = 20: frames 5..20, the first keeping its real difference to frame 4.
    torch.testing.assert_close(td[ViTacKeys.TOUCH_HISTORY][1], raw[5:21])
    torch.testing.assert_close(td[ViTacKeys.TOUCH_HISTORY][1, 0, 15:], raw[5, :15] - raw[4, :15])
    # t = last - 4: 5 valid chunk steps and 4 valid future-touch steps; the rest repeat the last frame.
    assert td[Keys.ACTION_MASK][2].tolist() == [True] * 5 + [False] * 11
    assert td[ViTacKeys.FUTURE_TOUCH_MASK][2].tolist() == [True] * 4 + [False] * 12
    action = torch.from_numpy(np.array(maps["action"]))
    torch.testing.assert_close(td[Keys.ACTION_CHUNK][2], action[[*range(last - 4, last + 1)] + [last] * 11])
    torch.testing.assert_close(td[ViTacKeys.FUTURE_TOUCH][2], raw[[*range(last - 3, last + 1)] + [last] * 12])
    assert td[Keys.ACTION_MASK][0].all() and td[ViTacKeys.FUTURE_TOUCH_MASK][0].all()  # 3 + 16 < 24 frames


def test_history_frames_refuse_a_start_outside_the_episode():
    with pytest.raises(ValueError, match="chunk start: expected 0 <= t < 5"):
        history_frames(5, 5)


# --- the model --------------------------------------------------------------------------------
def test_full_pass_writes_an_absolute_chunk_and_the_predicted_touch(windows):
    policy = _policy(windows).eval()
    td = _batch(windows)
    out = policy(td)
    assert out[Keys.CHUNK].shape == (4, HORIZON, STATE_DIM)
    assert out[ViTacKeys.PREDICTED_TOUCH].shape == (4, HORIZON, 30)
    # Absolute joint targets: the normalized output scaled back by the dataset's action statistics.
    assert (out[Keys.CHUNK] - policy.action_mean).abs().mean() > 0
    with pytest.raises(ValueError, match=r"touch_history: expected shape \(B, 16, 30\)"):
        policy(_batch(windows).set(ViTacKeys.TOUCH_HISTORY, torch.zeros(4, 10, 30)))


def test_cross_attention_mixes_touch_and_vision_in_the_encoder(windows):
    policy = _policy(windows).eval()
    td = _batch(windows)
    images, task_id, proprio, touch = policy.normalized_inputs(td)
    z = torch.zeros(4, policy.cfg.latent_dim)
    lc = 2 + HISTORY_FRAMES + policy.cfg.image_tokens
    with torch.no_grad():
        base = policy.encode(*policy.embed_observation(images, task_id, proprio, touch, z))
        other_touch = policy.encode(*policy.embed_observation(images, task_id, proprio, touch + 1.0, z))
        other_images = {v: 255 - x for v, x in images.items()}
        other_view = policy.encode(*policy.embed_observation(other_images, task_id, proprio, touch, z))
    assert base.shape == (4, lc + HISTORY_FRAMES, policy.cfg.dim)
    assert (other_touch[:, :lc] - base[:, :lc]).abs().max() > 1e-4  # touch reached the visual/proprio tokens
    assert (other_view[:, lc:] - base[:, lc:]).abs().max() > 1e-4  # and vision the touch tokens


def test_config_and_statistics_refuse_bad_values(windows):
    with pytest.raises(ValueError, match="vitacformer.heads: expected a divisor of dim=32"):
        ViTacFormerConfig.preset("tiny", heads=3)
    policy = _policy(windows)
    with pytest.raises(ValueError, match=r"stats: missing touch_mean, expected shape \(30,\)"):
        policy.set_normalization(windows.dataset.stats, {})


# --- the loss ---------------------------------------------------------------------------------
def test_kl_and_future_touch_terms_equal_direct_computations(windows):
    policy = _policy(windows).eval()
    loss = ViTacFormerLoss(policy, seed=7)
    td = _batch(windows, starts=(0, 12, 23, 26))  # the last windows run past their episodes' ends
    out = loss.validation_loss(td)
    actions = policy.normalize_actions(td[Keys.ACTION_CHUNK])
    future = policy.normalize_touch(td[ViTacKeys.FUTURE_TOUCH])
    mask, future_mask = td[Keys.ACTION_MASK], td[ViTacKeys.FUTURE_TOUCH_MASK]
    assert not future_mask.all()
    with torch.no_grad():
        mu, log_var = policy.encode_style(actions, policy.normalize_proprio(td[Keys.PROPRIO]), mask)
        kl = kl_divergence(Normal(mu, (0.5 * log_var).exp()), Normal(0.0, 1.0)).sum(-1).mean()
        pred = policy.train_pass(td, actions, mask, None, torch.Generator().manual_seed(7))
    torch.testing.assert_close(out["kl"], kl)
    torch.testing.assert_close(out["loss_kl"], 10.0 * kl)
    direct = torch.stack([(pred["future_touch"][i, j] - future[i, j]).abs().mean()
                          for i in range(4) for j in range(HORIZON) if future_mask[i, j]]).mean()
    torch.testing.assert_close(out["loss_future_touch"], direct)
    direct_action = torch.stack([(pred["actions"][i, j] - actions[i, j]).abs().mean()
                                 for i in range(4) for j in range(HORIZON) if mask[i, j]]).mean()
    torch.testing.assert_close(out["loss_action"], direct_action)


def test_teacher_forcing_switches_at_the_set_step(windows):
    policy = _policy(windows, teacher_forcing_steps=2).train()
    loss = ViTacFormerLoss(policy)
    td = _batch(windows)
    assert [loss(td)["teacher_forcing"].item() for _ in range(3)] == [1.0, 1.0, 0.0]
    assert policy.train_updates.item() == 3 and "train_updates" in policy.state_dict()

    def action_loss(batch, update: int) -> torch.Tensor:
        policy.train_updates.fill_(update)
        loss.generator.manual_seed(0)
        with torch.no_grad():
            return loss(batch)["loss_action"]

    shifted = td.clone().set(ViTacKeys.FUTURE_TOUCH, td[ViTacKeys.FUTURE_TOUCH] + 5.0)
    # Update 1: the decoder reads the ground-truth future touch, so changing it changes the actions.
    assert (action_loss(shifted, 1) - action_loss(td, 1)).abs() > 1e-5
    # Update 2: it reads its own prediction, which the ground truth does not enter.
    torch.testing.assert_close(action_loss(shifted, 2), action_loss(td, 2))
    assert loss.validation_loss(td)["teacher_forcing"].item() == 0.0
    assert policy.train_updates.item() == 3  # validation does not advance the clock


def test_tiny_vitacformer_trains_on_a_synthetic_dataset(windows):
    policy = _policy(windows, teacher_forcing_steps=20).train()
    loss = ViTacFormerLoss(policy, seed=1)
    index = WindowIndex.build(windows.dataset, windows.dataset.split.ids("train"))
    sampler = WindowSampler(index, batch_size=16, seed=0)
    opt = torch.optim.AdamW(policy.parameters(), lr=3e-3)
    totals, actions = [], []
    for k in range(40):
        out = loss(windows.batch(sampler, k))
        total = out["loss_action"] + out["loss_kl"] + out["loss_future_touch"]
        opt.zero_grad()
        total.backward()
        opt.step()
        totals.append(total.item())
        actions.append(out["loss_action"].item())
    assert np.mean(totals[-5:]) < 0.6 * np.mean(totals[:3]), totals
    assert np.mean(actions[-5:]) < 0.5 * np.mean(actions[:3]), actions  # not only the KL term falling
    val = loss.validation_loss(windows.batch(sampler, 1000))
    assert torch.isfinite(torch.stack([val[k] for k in ("loss_action", "loss_kl", "loss_future_touch")])).all()


# --- export ----------------------------------------------------------------------------------
def test_export_round_trips_weights_config_and_family(windows, tmp_path):
    import json

    policy = _policy(windows, tasks=tuple(windows.dataset.meta.tasks)).eval()
    policy.export_deployable(tmp_path / "export")
    meta = json.loads((tmp_path / "export" / "config.json").read_text())
    assert meta["family"] == "vitacformer" and "sha256" in json.dumps(meta)
    loaded = ViTacFormerPolicy.load_deployable(tmp_path / "export")
    assert loaded.cfg == policy.cfg and loaded.cfg.task_names == tuple(windows.dataset.meta.tasks)
    td = _batch(windows)
    torch.testing.assert_close(loaded(td.clone())[Keys.CHUNK], policy(td.clone())[Keys.CHUNK], rtol=0, atol=0)


def test_export_of_another_family_is_refused_by_name(windows, tmp_path):
    from retouch_rl.modules.configuration import PolicyConfig
    from retouch_rl.modules.policy import ReTouchPolicy

    ReTouchPolicy(PolicyConfig.preset("tiny")).export_deployable(tmp_path / "retouch")
    with pytest.raises(ValueError, match="an export of a retouch policy, expected vitacformer"):
        ViTacFormerPolicy.load_deployable(tmp_path / "retouch")
    with pytest.raises(ValueError, match="compile: ViTacFormer runs eagerly"):
        _policy(windows).set_inference("fp32", "default")
