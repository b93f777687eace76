"""The Tactile-Patch Encoder follows SPEC section 2 exactly."""
from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict

from retouch_rl.layout import TactileLayout, builtin_layout
from retouch_rl.modules.tactile_encoder import TactilePatchEncoder, TPEConfig, history_window, tpe_module
from retouch_rl.schema import Keys

LAYOUT = builtin_layout()
F, N = LAYOUT.num_fingers, LAYOUT.taxels_per_finger


def make_encoder(seed: int = 0, **overrides) -> TactilePatchEncoder:
    torch.manual_seed(seed)
    return TactilePatchEncoder(TPEConfig.preset("tiny", **overrides), LAYOUT).eval()


def contact_frames(batch: int, seed: int = 0, density: float = 0.2) -> torch.Tensor:
    """Random frames: most taxels near zero, a random subset pressed with forces up to ~3 N."""
    g = torch.Generator().manual_seed(seed)
    x = 0.05 * torch.randn(batch, F, N, 3, generator=g)
    pressed = torch.rand(batch, F, N, 1, generator=g) < density
    return torch.where(pressed, 3.0 * torch.randn(batch, F, N, 3, generator=g), x)


def reference_statistics(x, mean, std, theta_c, gamma_c, eps):
    """SPEC 2 written out patch by patch in float64: returns (W, mean force, max |f|, area, strength)."""
    f = (x.double() - mean.double()) / std.double()
    index = LAYOUT.patch_index()
    P = LAYOUT.num_patches
    W = torch.zeros(*f.shape[:-2], P, dtype=torch.float64)
    mean_force = torch.zeros(*f.shape[:-2], P, 3, dtype=torch.float64)
    max_abs, area, strength = torch.zeros_like(mean_force), torch.zeros_like(W), torch.zeros_like(W)
    for i in range(F):
        for p in range(P):
            taxels = f[..., i, index[i] == p, :]  # (B, |I_p|, 3)
            norm = taxels.pow(2).sum(-1).sqrt()
            w = 1.0 / (1.0 + torch.exp(-(norm - theta_c) / gamma_c))
            W[..., i, p] = w.sum(-1)
            mean_force[..., i, p, :] = (w[..., None] * taxels).sum(-2) / torch.clamp(w.sum(-1), min=eps)[..., None]
            max_abs[..., i, p, :] = taxels.abs().max(-2).values
            area[..., i, p] = w.sum(-1) / taxels.shape[-2]
            strength[..., i, p] = norm.max(-1).values
    return W, mean_force, max_abs, area, strength


def single_taxel(batch: int = 1) -> torch.Tensor:
    x = torch.zeros(batch, F, N, 3)
    x[:, 2, 57] = torch.tensor([0.3, -0.4, 2.5])
    return x


@pytest.mark.parametrize(
    "case",
    ["random", "no_contact", "single_taxel", "all_active"],
)
def test_gating_and_statistics_match_float64_reference(case):
    frames = {
        "random": contact_frames(4, seed=1),
        "no_contact": torch.zeros(2, F, N, 3),
        "single_taxel": single_taxel(),
        "all_active": 2.0 + torch.rand(2, F, N, 3, generator=torch.Generator().manual_seed(3)),
    }[case]
    enc = make_encoder(theta_c=0.5)
    mean, std = torch.tensor([0.01, -0.02, 0.05]), torch.tensor([0.9, 1.1, 1.3])
    enc.set_normalization(mean, std)
    got = enc.statistics(frames)
    want = reference_statistics(frames, mean, std, 0.5, 0.5, 1e-6)
    for name, g, w in zip(
        ("weight_sum", "mean_force", "max_abs_force", "area", "strength"),
        (got.weight_sum, got.mean_force, got.max_abs_force, got.area, got.strength),
        want,
    ):
        torch.testing.assert_close(g.double(), w, atol=2e-5, rtol=1e-5, msg=f"{case}: {name}")
    assert got.descriptor().shape == (frames.shape[0], F, LAYOUT.num_patches, 8)


def test_no_contact_gives_zero_force_and_resting_area():
    stats = make_encoder(theta_c=0.5).statistics(torch.zeros(1, F, N, 3))
    assert torch.all(stats.mean_force == 0) and torch.all(stats.strength == 0)
    resting = 1.0 / (1.0 + math.exp(0.5 / 0.5))  # sigmoid(-theta_c / gamma_c) per taxel
    torch.testing.assert_close(stats.area, torch.full_like(stats.area, resting))


def test_single_active_taxel_sets_only_its_patch_strength():
    stats = make_encoder(theta_c=0.5).statistics(single_taxel())
    patch = LAYOUT.patch_index()[2, 57]
    expected = torch.zeros(F, LAYOUT.num_patches)
    expected[2, patch] = torch.tensor([0.3, -0.4, 2.5]).norm()
    torch.testing.assert_close(stats.strength[0], expected)
    torch.testing.assert_close(stats.max_abs_force[0, 2, patch], torch.tensor([0.3, 0.4, 2.5]))


def test_all_active_area_is_one_and_mean_is_plain_average():
    x = torch.full((1, F, N, 3), 4.0)
    stats = make_encoder(theta_c=0.5).statistics(x)
    torch.testing.assert_close(stats.area, torch.ones_like(stats.area), atol=1e-4, rtol=0)
    torch.testing.assert_close(stats.mean_force, torch.full_like(stats.mean_force, 4.0))


def test_token_shapes_follow_the_contract():
    enc = make_encoder()
    D = enc.cfg.dim
    assert enc.frame_tokens(contact_frames(3)).shape == (3, F, D)
    assert enc.frame_tokens(contact_frames(6).reshape(2, 3, F, N, 3)).shape == (2, 3, F, D)
    assert enc.observed_tokens(contact_frames(20).reshape(2, 10, F, N, 3)).shape == (2, 10, D)
    assert enc.future_tokens(contact_frames(32).reshape(2, 16, F, N, 3)).shape == (2, 20, D)


def test_paper_preset_descriptor_mlp_is_8_256_1024():
    cfg = TPEConfig.preset("paper")
    enc = TactilePatchEncoder(cfg)
    shapes = [tuple(m.weight.shape) for m in enc.descriptor_mlp if isinstance(m, torch.nn.Linear)]
    assert shapes == [(256, 8), (1024, 256)]
    assert isinstance(enc.descriptor_mlp[1], torch.nn.SiLU)
    assert cfg.gamma_c == 0.5 and cfg.eps == 1e-6 and cfg.theta_c == 1.0


def test_permuting_taxels_inside_one_patch_leaves_the_finger_token_unchanged():
    enc = make_encoder()
    x = contact_frames(2, seed=4, density=0.4)
    members = torch.nonzero(LAYOUT.patch_index()[1] == 0).flatten()  # index finger, tip patch
    perm = torch.arange(N)
    perm[members] = members[torch.randperm(len(members), generator=torch.Generator().manual_seed(0))]
    y = x.clone()
    y[:, 1] = x[:, 1, perm]
    assert not torch.equal(x, y)
    torch.testing.assert_close(enc.frame_tokens(y), enc.frame_tokens(x), atol=1e-5, rtol=1e-5)


@settings(max_examples=15, deadline=None)
@given(finger=st.integers(0, F - 1), patch=st.integers(0, LAYOUT.num_patches - 1), seed=st.integers(0, 2**16))
def test_any_within_patch_permutation_leaves_every_token_unchanged(finger, patch, seed):
    enc = make_encoder()
    x = contact_frames(1, seed=seed, density=0.5)
    members = torch.nonzero(LAYOUT.patch_index()[finger] == patch).flatten()
    perm = torch.arange(N)
    perm[members] = members[torch.randperm(len(members), generator=torch.Generator().manual_seed(seed))]
    y = x.clone()
    y[:, finger] = x[:, finger, perm]
    torch.testing.assert_close(enc.frame_tokens(y), enc.frame_tokens(x), atol=1e-5, rtol=1e-5)


def test_moving_a_contact_to_another_patch_changes_the_finger_token():
    enc = make_encoder()
    index = LAYOUT.patch_index()[1]
    tip, base = int(torch.nonzero(index == 0)[0]), int(torch.nonzero(index == 2)[0])
    x, y = torch.zeros(1, F, N, 3), torch.zeros(1, F, N, 3)
    x[0, 1, tip] = torch.tensor([0.5, 0.5, 3.0])
    y[0, 1, base] = torch.tensor([0.5, 0.5, 3.0])
    zx, zy = enc.frame_tokens(x), enc.frame_tokens(y)
    assert (zx[0, 1] - zy[0, 1]).abs().max() > 1e-3
    torch.testing.assert_close(zx[0, [0, 2, 3, 4]], zy[0, [0, 2, 3, 4]])


@pytest.mark.parametrize("finger_embedding", [False, True])
def test_swapping_two_fingers_swaps_tokens_only_without_finger_embeddings(finger_embedding):
    enc = make_encoder(finger_embedding=finger_embedding)
    x = contact_frames(2, seed=5, density=0.3)
    swapped = x[:, [0, 2, 1, 3, 4]]  # index <-> middle, which share the T16 map
    z, zs = enc.frame_tokens(x), enc.frame_tokens(swapped)
    same = torch.allclose(zs, z[:, [0, 2, 1, 3, 4]], atol=1e-5)
    assert same is (not finger_embedding)


def test_history_padding_repeats_the_earliest_frame():
    frames = contact_frames(3, seed=6)
    window = history_window(frames, 10)
    assert window.shape == (10, F, N, 3)
    assert all(torch.equal(window[i], frames[0]) for i in range(8))
    assert torch.equal(window[8:], frames[1:])
    assert torch.equal(history_window(contact_frames(12), 10), contact_frames(12)[-10:])


def test_padded_episode_start_pools_history_to_the_first_frame_token():
    enc = make_encoder()
    with torch.no_grad():
        enc.history_logits.normal_()  # any learned weights: pooling identical frames is the identity
    first = contact_frames(1, seed=7)
    window = history_window(first, 10)[None]  # (1, 10, F, N, 3), all copies of the first frame
    tokens = enc.observed_tokens(window)
    frame = enc.frame_tokens(first)[0]
    torch.testing.assert_close(tokens[0, :F], frame + enc.type_embedding[0], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(tokens[0, F:], frame + enc.type_embedding[1], atol=1e-5, rtol=1e-5)


def test_current_frame_tokens_ignore_history_and_history_tokens_ignore_current():
    enc = make_encoder()
    window = contact_frames(10, seed=8).reshape(1, 10, F, N, 3)
    changed = window.clone()
    changed[:, -1] = contact_frames(1, seed=9)
    a, b = enc.observed_tokens(window), enc.observed_tokens(changed)
    torch.testing.assert_close(a[:, :F], b[:, :F])
    assert (a[:, F:] - b[:, F:]).abs().max() > 1e-3


def test_future_segment_tokens_depend_only_on_their_four_frames():
    enc = make_encoder()
    future = contact_frames(16, seed=10).reshape(1, 16, F, N, 3)
    changed = future.clone()
    changed[:, 5] = contact_frames(1, seed=11)  # a frame of segment 1
    a, b = enc.future_tokens(future), enc.future_tokens(changed)
    for seg in range(4):
        moved = (a[:, seg * F:(seg + 1) * F] - b[:, seg * F:(seg + 1) * F]).abs().max()
        assert (moved > 1e-3) if seg == 1 else (moved == 0)


def test_normalization_uses_stored_statistics():
    enc = make_encoder()
    x = contact_frames(2, seed=12)
    mean, std = torch.tensor([0.2, -0.1, 0.3]), torch.tensor([2.0, 0.5, 1.5])
    before = enc.frame_tokens((x - mean) / std)
    enc.set_normalization(mean, std)
    torch.testing.assert_close(enc.frame_tokens(x), before, atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="taxel_std"):
        enc.set_normalization(mean, torch.tensor([1.0, 0.0, 1.0]))
    with pytest.raises(ValueError, match=r"taxel_mean: expected shape \(3\)"):
        enc.set_normalization(torch.zeros(18), std)


@pytest.mark.parametrize(
    "method, key, shape",
    [
        ("observed_tokens", "tactile_window", (2, 10, 5, 120, 2)),
        ("observed_tokens", "tactile_window", (10, 5, 120, 3)),  # missing batch dim: not broadcast
        ("observed_tokens", "tactile_window", (2, 9, 5, 120, 3)),
        ("future_tokens", "future_tactile", (2, 12, 5, 120, 3)),
        ("frame_tokens", "tactile", (5, 120, 3)),
        ("frame_tokens", "tactile", (2, 4, 120, 3)),
    ],
)
def test_wrong_shape_is_a_value_error_naming_key_and_shapes(method, key, shape):
    with pytest.raises(ValueError) as err:
        getattr(make_encoder(), method)(torch.zeros(shape))
    msg = str(err.value)
    assert msg.startswith(key) and "expected shape" in msg and str(tuple(shape)).replace(",)", ")") in msg


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_taxels_are_a_value_error(bad):
    window = torch.zeros(1, 10, F, N, 3)
    window[0, 3, 2, 7, 1] = bad
    with pytest.raises(ValueError, match="tactile_window: 1 non-finite"):
        make_encoder().observed_tokens(window)


def test_tensordict_wrapper_has_configurable_keys():
    enc = make_encoder()
    window = contact_frames(20, seed=13).reshape(2, 10, F, N, 3)
    td = TensorDict({"obs": {"touch": window}}, batch_size=[2])
    out = tpe_module(enc, "observed", in_key=("obs", "touch"), out_key="z")(td)
    torch.testing.assert_close(out["z"], enc.observed_tokens(window))
    default = tpe_module(enc, "future")
    assert default.in_keys == [Keys.FUTURE_TACTILE] and default.out_keys == [Keys.FUTURE_TACTILE_TOKENS]
    with pytest.raises(ValueError, match="unknown mode"):
        tpe_module(enc, "past")


def test_saved_weights_reload_into_a_fresh_encoder(tmp_path):
    enc = make_encoder(seed=1)
    enc.set_normalization(torch.tensor([0.1, 0.2, 0.3]), torch.tensor([1.5, 1.5, 2.0]))
    path = enc.save(tmp_path / "tpe.safetensors")
    fresh = make_encoder(seed=2).load_pretrained(path)
    window = contact_frames(10, seed=14).reshape(1, 10, F, N, 3)
    torch.testing.assert_close(fresh.observed_tokens(window), enc.observed_tokens(window))
    with pytest.raises(ValueError, match="do not fit"):
        TactilePatchEncoder(TPEConfig.preset("small"), LAYOUT).load_pretrained(path)


def test_weights_for_another_layout_are_rejected(tmp_path):
    other = LAYOUT.to_dict()
    other["name"] = "other_hand"
    enc = TactilePatchEncoder(TPEConfig.preset("tiny"), TactileLayout.from_dict(other))
    path = enc.save(tmp_path / "other.safetensors")
    with pytest.raises(ValueError, match="layout fingerprint"):
        make_encoder().load_pretrained(path)


def test_gradients_reach_every_parameter():
    enc = make_encoder().train()
    enc.observed_tokens(contact_frames(10).reshape(1, 10, F, N, 3)).sum().backward()
    enc.future_tokens(contact_frames(16).reshape(1, 16, F, N, 3)).sum().backward()
    for name, p in enc.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
