"""Stage-1 TPE pretraining: targets, the three-head loss, its single-head switch, the diagnostics."""
from __future__ import annotations

import math

import pytest
import torch
from safetensors import safe_open
from tensordict import TensorDict

from retouch_rl.layout import builtin_layout
from retouch_rl.modules.tactile_descriptors import PatchStatistics
from retouch_rl.modules.tactile_encoder import TactilePatchEncoder, TPEConfig
from retouch_rl.objectives import tactile_diagnostics as diag
from retouch_rl.objectives.tpe_pretraining import (
    PatchTargets,
    TPEPretrainConfig,
    TPEPretrainLoss,
    patch_targets,
    synthetic_contact_frames,
)

LAYOUT = builtin_layout()
F, P, N = LAYOUT.num_fingers, LAYOUT.num_patches, LAYOUT.taxels_per_finger


def build(cfg: TPEPretrainConfig | None = None, seed: int = 0) -> TPEPretrainLoss:
    torch.manual_seed(seed)
    return TPEPretrainLoss.build(TPEConfig.preset("tiny"), cfg, LAYOUT)


def batch(x: torch.Tensor) -> TensorDict:
    return TensorDict({"tactile": x}, batch_size=[x.shape[0]])


def test_targets_follow_the_paper_definitions():
    strength = torch.tensor([[0.2, 1.0, 3.0, 0.0, 0.6]])
    mean_force = torch.randn(1, 5, 3)
    zeros = torch.zeros(1, 5)
    t = patch_targets(PatchStatistics(zeros, mean_force, mean_force.abs(), zeros, strength), theta_c=0.5)
    assert t.active.tolist() == [[False, True, True, False, True]]
    torch.testing.assert_close(t.distribution, torch.tensor([[0.0, 1.0, 3.0, 0.0, 0.6]]) / 4.6)
    assert torch.equal(t.force, mean_force)
    idle = patch_targets(PatchStatistics(zeros, mean_force, mean_force, zeros, torch.full((1, 5), 0.4)), 0.5)
    torch.testing.assert_close(idle.distribution, torch.full((1, 5), 0.2))  # uniform when nothing is active


def test_three_head_loss_returns_weighted_loss_terms():
    x = synthetic_contact_frames(8, LAYOUT, seed=1)
    out = build()(batch(x))
    assert {"loss_distribution", "loss_contact", "loss_force"} <= set(out.keys())
    assert all(out[k].shape == () and torch.isfinite(out[k]) for k in out.keys())
    unit = build(TPEPretrainConfig(weight_contact=1.0))(batch(x))
    torch.testing.assert_close(out["loss_contact"], 0.5 * unit["loss_contact"])


def test_balanced_force_averages_active_and_inactive_patches_separately():
    loss = build()
    active = torch.zeros(2, F, P, dtype=torch.bool)
    active[0, 1, 2] = True  # one active patch among 50
    target = torch.zeros(2, F, P, 3)
    target[0, 1, 2] = torch.tensor([0.0, 0.0, 2.0])
    pred = torch.full((2, F, P, 3), 0.1)
    pred[0, 1, 2] = torch.tensor([0.0, 0.0, 1.0])
    targets = PatchTargets(active, torch.full((2, F, P), 0.2), target)
    terms = loss.force_loss(pred, targets)

    def sl1(d):  # Smooth-L1 with beta 1, elementwise
        d = abs(d)
        return 0.5 * d * d if d < 1 else d - 0.5

    active_term = (sl1(0.0 - 0.0) + sl1(0.0) + sl1(1.0 - 2.0)) / 3
    magnitude_term = sl1(1.0 - 2.0)
    inactive_term = sl1(0.1)  # every inactive patch predicts 0.1 on each axis
    assert terms["force_active"].item() == pytest.approx(active_term)
    assert terms["force_magnitude"].item() == pytest.approx(magnitude_term)
    assert terms["force_inactive"].item() == pytest.approx(inactive_term)
    expected = active_term + 0.5 * magnitude_term + 0.25 * inactive_term
    assert terms["loss_force"].item() == pytest.approx(expected, rel=1e-6)


def test_no_active_patch_gives_a_finite_force_loss():
    loss = build()
    out = loss(batch(torch.zeros(2, F, N, 3)))
    assert all(torch.isfinite(out[k]) for k in out.keys())
    assert out["force_active"] == 0 and out["force_magnitude"] == 0


def test_single_head_is_a_config_switch_with_force_only():
    loss = build(TPEPretrainConfig.single_head())
    assert loss.heads.contact is None and loss.heads.distribution is None
    x = synthetic_contact_frames(4, LAYOUT, seed=2)
    out = loss(batch(x))
    assert [k for k in out.keys() if k.startswith("loss_")] == ["loss_force"] == loss.out_keys
    pred, targets = loss.predict(x)
    torch.testing.assert_close(out["loss_force"], torch.nn.functional.smooth_l1_loss(pred.force, targets.force))


def test_frames_key_is_configurable_and_takes_several_frames_per_example():
    loss = build()
    loss.set_keys(tactile="frames")
    assert loss.in_keys == ["frames"]
    x = synthetic_contact_frames(8, LAYOUT, seed=3).reshape(2, 4, F, N, 3)  # 2 history + 2 future frames
    out = loss(TensorDict({"frames": x}, batch_size=[2]))
    assert torch.isfinite(out["loss_force"])


def test_pretraining_gate_must_match_the_encoder():
    with pytest.raises(ValueError, match="theta_c"):
        TPEPretrainLoss(TactilePatchEncoder(TPEConfig.preset("tiny", theta_c=1.0), LAYOUT), TPEPretrainConfig())


def train(loss: TPEPretrainLoss, frames: torch.Tensor, steps: int, seed: int = 0) -> dict[str, list[float]]:
    """AdamW on random batches of 32; returns the history of every ``loss_*`` term."""
    opt = torch.optim.AdamW(loss.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(seed)
    history: dict[str, list[float]] = {k: [] for k in loss.out_keys}
    for _ in range(steps):
        out = loss(batch(frames[torch.randint(len(frames), (32,), generator=g)]))
        total = sum(out[k] for k in loss.out_keys)
        opt.zero_grad()
        total.backward()
        opt.step()
        for k in loss.out_keys:
            history[k].append(out[k].item())
    return history


@pytest.mark.parametrize("heads", ["three_head", "single_head"])
def test_loss_decreases_and_diagnostics_improve_on_synthetic_contacts(heads):
    cfg = TPEPretrainConfig() if heads == "three_head" else TPEPretrainConfig.single_head()
    loss = build(cfg)
    train_frames = synthetic_contact_frames(384, LAYOUT, seed=10)
    test_frames = synthetic_contact_frames(128, LAYOUT, seed=11)
    before = loss.diagnostics(test_frames)
    history = train(loss, train_frames, steps=200)
    after = loss.diagnostics(test_frames)
    for term, values in history.items():  # cross entropy keeps the targets' entropy: compare to start
        first, last = sum(values[:5]) / 5, sum(values[-20:]) / 20
        assert last < (0.9 if term == "loss_distribution" else 0.5) * first, term
    assert after["active_force_l2"] < before["active_force_l2"]
    assert after["active_force_cosine"] > before["active_force_cosine"]
    assert after["inactive_force_magnitude"] < before["inactive_force_magnitude"]
    assert after["force_strength_pearson"] > before["force_strength_pearson"]
    assert after["contact_f1"] > before["contact_f1"]
    assert after["patch_distribution_kl"] < before["patch_distribution_kl"]
    if heads == "three_head":
        assert after["contact_f1"] > 0.9 and after["patch_distribution_kl"] < 0.1


def test_heads_are_dropped_when_the_encoder_is_exported(tmp_path):
    loss = build()
    train(loss, synthetic_contact_frames(64, LAYOUT, seed=12), steps=3)
    path = loss.export_encoder(tmp_path / "tpe.safetensors")
    with safe_open(str(path), framework="pt") as fh:
        names = set(fh.keys())
    assert names == set(loss.encoder.state_dict()) and not any(n.startswith("heads") for n in names)
    policy_tpe = TactilePatchEncoder(TPEConfig.preset("tiny"), LAYOUT).load_pretrained(path)  # theta_c = 1.0
    assert policy_tpe.cfg.theta_c == 1.0
    for name, value in policy_tpe.state_dict().items():
        assert torch.equal(value, loss.encoder.state_dict()[name]), name


def test_synthetic_contacts_are_seeded_and_touch_patches():
    a, b = synthetic_contact_frames(16, LAYOUT, seed=5), synthetic_contact_frames(16, LAYOUT, seed=5)
    assert torch.equal(a, b) and not torch.equal(a, synthetic_contact_frames(16, LAYOUT, seed=6))
    active = patch_targets(build().encoder.statistics(a), 0.5).active
    assert 0.05 < active.float().mean() < 0.6  # some patches touched, most not


# ---- the diagnostics on hand-made cases -----------------------------------------------------------
def test_contact_f1_counts_hits_misses_and_false_alarms():
    target = torch.tensor([True, True, False, False])
    assert diag.contact_f1(target, target) == 1.0
    assert diag.contact_f1(torch.tensor([True, False, True, False]), target) == pytest.approx(0.5)
    assert diag.contact_f1(torch.zeros(4, dtype=torch.bool), torch.zeros(4, dtype=torch.bool)) == 1.0


def test_patch_distribution_kl_is_zero_for_a_match_and_matches_the_formula():
    t = torch.tensor([[0.5, 0.5, 0.0, 0.0, 0.0]])
    assert diag.patch_distribution_kl(t, t) == pytest.approx(0.0, abs=1e-9)
    p = torch.full((1, 5), 0.2)
    assert diag.patch_distribution_kl(p, t) == pytest.approx(math.log(0.5 / 0.2))


def test_force_diagnostics_on_known_vectors():
    target = torch.tensor([[[0.0, 0.0, 2.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]]])
    pred = torch.tensor([[[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [0.0, 0.3, 0.4]]])
    active = torch.tensor([[True, True, False]])
    assert diag.active_force_l2(pred, target, active) == pytest.approx((1.0 + math.sqrt(2)) / 2)
    assert diag.active_force_cosine(pred, target, active) == pytest.approx(0.5)
    assert diag.inactive_force_magnitude(pred, active) == pytest.approx(0.5)
    assert diag.force_strength_pearson(2 * target, target) == pytest.approx(1.0)
    assert math.isnan(diag.active_force_l2(pred, target, torch.zeros_like(active)))
