"""Image tokenizers of the context backbone: camera views -> context tokens [SPEC 3].

Two options, chosen by ``PolicyConfig.vision``; both map ``images[view]`` ``(B, H, W, 3)`` uint8 to
``(B, V * tokens_per_view, ctx_dim)`` tokens, so the backbone's per-layer K/V contract is the same:

- ``"patch"`` (``ImageTokenizer``): pi0's shape, a ViT patch embedding shared by the views; the
  ``paper`` preset's path. Many tokens (144 per 96 px view at patch 8), little inductive bias.
- ``"keypoints"`` (``KeypointTokenizer``): the visual encoder that small-data imitation learning uses
  (Diffusion Policy, robomimic): a conv stem with GroupNorm, then spatial-softmax keypoints. Each
  of ``keypoints`` attention maps gives one token: its expected image position and the stem's
  feature there. Few tokens, translation-equivariant features, cheap on a CPU.
"""
from __future__ import annotations

from collections.abc import Mapping

import torch
import torch.nn.functional as F
from torch import nn

from retouch_rl.modules.configuration import PolicyConfig
from retouch_rl.schema import check_tensor


def preprocess_image(img: torch.Tensor, size: int, name: str) -> torch.Tensor:
    """``(B, H, W, 3)`` uint8 -> ``(B, 3, size, size)`` in ``[-1, 1]``; non-square inputs are padded
    (aspect-preserving, as the paper does) before resizing."""
    check_tensor(name, img, (None, None, 3), batch_dims=1, dtype=torch.uint8)
    x = img.permute(0, 3, 1, 2).float() / 127.5 - 1.0
    h, w = x.shape[-2:]
    if h != w:
        side = max(h, w)
        x = F.pad(x, (0, side - w, 0, side - h), value=-1.0)
    if x.shape[-1] != size:
        x = F.interpolate(x, size=(size, size), mode="bilinear", align_corners=False, antialias=True)
    return x


class ImageTokenizer(nn.Module):
    """Per-view patch embedding: ``(B, H, W, 3)`` uint8 per view -> ``(B, V * P, D)`` tokens."""

    def __init__(self, cfg: PolicyConfig) -> None:
        super().__init__()
        self.views, self.size = cfg.views, cfg.image_size
        self.patch = nn.Conv2d(3, cfg.ctx_dim, kernel_size=cfg.patch_size, stride=cfg.patch_size)
        self.pos = nn.Parameter(torch.randn(cfg.tokens_per_view, cfg.ctx_dim) * 0.02)
        self.view = nn.Parameter(torch.randn(len(cfg.views), cfg.ctx_dim) * 0.02)

    def forward(self, images: Mapping[str, torch.Tensor]) -> torch.Tensor:
        tokens = []
        for i, view in enumerate(self.views):
            if view not in images:
                raise ValueError(f"images: missing view {view!r}; expected views {self.views}")
            x = preprocess_image(images[view], self.size, f"images/{view}")
            t = self.patch(x).flatten(2).transpose(1, 2)  # (B, D, h, w) -> (B, P, D)
            tokens.append(t + self.pos + self.view[i])
        return torch.cat(tokens, dim=1)


class KeypointTokenizer(nn.Module):
    """Per-view conv stem (GroupNorm, SiLU) and spatial-softmax keypoints, shared by the views:
    ``(B, H, W, 3)`` uint8 per view -> ``(B, V * K, D)`` tokens, ``K = cfg.keypoints``."""

    def __init__(self, cfg: PolicyConfig) -> None:
        super().__init__()
        self.views, self.size = cfg.views, cfg.image_size
        c = cfg.conv_channels
        self.stem = nn.Sequential(
            nn.Conv2d(3, c // 2, 5, stride=2, padding=2), nn.GroupNorm(8, c // 2), nn.SiLU(),
            nn.Conv2d(c // 2, c, 3, stride=2, padding=1), nn.GroupNorm(8, c), nn.SiLU(),
            nn.Conv2d(c, c, 3, padding=1), nn.GroupNorm(8, c), nn.SiLU(),
        )
        self.attend = nn.Conv2d(c, cfg.keypoints, 1)  # one softmax map per keypoint
        self.proj = nn.Linear(c + 2, cfg.ctx_dim)
        self.keypoint = nn.Parameter(torch.randn(cfg.keypoints, cfg.ctx_dim) * 0.02)
        self.view = nn.Parameter(torch.randn(len(cfg.views), cfg.ctx_dim) * 0.02)

    def keypoints(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(B, 3, S, S)`` image -> ``(B, K, C)`` features and ``(B, K, 2)`` positions in [-1, 1]."""
        f = self.stem(x)  # (B, C, h, w)
        h, w = f.shape[-2:]
        a = self.attend(f).flatten(2).softmax(-1)  # (B, K, h * w)
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, h, device=x.device), torch.linspace(-1, 1, w, device=x.device),
                                indexing="ij")
        grid = torch.stack([xs, ys], -1).reshape(h * w, 2)
        return a @ f.flatten(2).transpose(1, 2), a @ grid

    def forward(self, images: Mapping[str, torch.Tensor]) -> torch.Tensor:
        tokens = []
        for i, view in enumerate(self.views):
            if view not in images:
                raise ValueError(f"images: missing view {view!r}; expected views {self.views}")
            feat, xy = self.keypoints(preprocess_image(images[view], self.size, f"images/{view}"))
            tokens.append(self.proj(torch.cat([feat, xy], -1)) + self.keypoint + self.view[i])
        return torch.cat(tokens, dim=1)


def image_tokenizer(cfg: PolicyConfig) -> nn.Module:
    """The tokenizer ``cfg.vision`` names."""
    return KeypointTokenizer(cfg) if cfg.vision == "keypoints" else ImageTokenizer(cfg)
