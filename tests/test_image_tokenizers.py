"""The context backbone's image tokenizers: patch (pi0's shape) and conv + spatial-softmax keypoints."""
import pytest
import torch
from torch import nn

from retouch_rl.modules.configuration import PolicyConfig
from retouch_rl.modules.image_tokenizers import ImageTokenizer, KeypointTokenizer, image_tokenizer
from retouch_rl.modules.policy import ReTouchPolicy


def _images(cfg, batch=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {v: torch.randint(0, 256, (batch, cfg.image_size, cfg.image_size, 3), dtype=torch.uint8, generator=g)
            for v in cfg.views}


@pytest.mark.parametrize("vision, cls", [("patch", ImageTokenizer), ("keypoints", KeypointTokenizer)])
def test_each_tokenizer_gives_the_configured_tokens_per_view(vision, cls):
    cfg = PolicyConfig.preset("tiny", vision=vision, keypoints=5, conv_channels=16)
    tok = image_tokenizer(cfg)
    assert isinstance(tok, cls)
    out = tok(_images(cfg))
    assert out.shape == (2, len(cfg.views) * cfg.tokens_per_view, cfg.ctx_dim)
    assert cfg.tokens_per_view == (5 if vision == "keypoints" else (cfg.image_size // cfg.patch_size) ** 2)


def test_a_keypoint_is_the_softmax_weighted_position_and_feature_of_its_map():
    """With the stem an identity and one map that is 50 x the red channel, the keypoint sits on the
    one red pixel: x along the columns, y along the rows, both in [-1, 1]."""
    cfg = PolicyConfig.preset("tiny", vision="keypoints", keypoints=1, conv_channels=16, image_size=32)
    tok = KeypointTokenizer(cfg)
    tok.stem = nn.Identity()
    tok.attend = nn.Conv2d(3, 1, 1, bias=False)
    with torch.no_grad():
        tok.attend.weight.copy_(torch.tensor([50.0, 0.0, 0.0]).view(1, 3, 1, 1))
    x = -torch.ones(1, 3, 32, 32)
    x[0, 0, 8, 24] = 1.0  # row 8, column 24
    feat, xy = tok.keypoints(x)
    grid = torch.linspace(-1, 1, 32)
    assert xy[0, 0].tolist() == pytest.approx([grid[24].item(), grid[8].item()], abs=1e-3)
    assert feat[0, 0].tolist() == pytest.approx([1.0, -1.0, -1.0], abs=1e-3)


def test_the_policy_trains_through_the_keypoint_context_and_keeps_the_kv_contract():
    cfg = PolicyConfig.preset("tiny", vision="keypoints", keypoints=4, conv_channels=16)
    policy = ReTouchPolicy(cfg)
    ctx = policy.backbone.encode(_images(cfg), None, torch.zeros(2, dtype=torch.long))
    assert ctx["k"].shape == (2, cfg.num_layers, cfg.kv_heads, cfg.context_len, cfg.head_dim)
    ctx["k"].sum().backward()
    assert policy.backbone.images.stem[0].weight.grad.abs().sum() > 0


def test_a_bad_vision_setting_is_named():
    with pytest.raises(ValueError, match="vision"):
        PolicyConfig.preset("tiny", vision="resnet")
    with pytest.raises(ValueError, match="conv_channels"):
        PolicyConfig.preset("tiny", vision="keypoints", conv_channels=20)
