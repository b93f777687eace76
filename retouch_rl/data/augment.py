"""Image augmentation of SPEC 6, in plain torch ops (torchvision is not a dependency).

- colour jitter on every view: brightness 0.3, contrast 0.4, saturation 0.5, each factor drawn
  uniformly in ``[1 - x, 1 + x]`` per image, applied in that order as torchvision defines them;
- on the base external view only: a random crop keeping 95% of the area (same aspect ratio,
  random position) and a random rotation within +-5 degrees, done as one affine resampling back
  to the stored size.

Inputs and outputs are ``(B, H, W, 3)`` uint8; every draw comes from the given generator, so the
same seed gives the same images.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

_GRAY = torch.tensor([0.299, 0.587, 0.114])  # ITU-R 601 luma, as torchvision's rgb_to_grayscale


@dataclass(frozen=True)
class AugmentConfig:
    brightness: float = 0.3
    contrast: float = 0.4
    saturation: float = 0.5
    crop_area: float = 0.95  # fraction of the image area the crop keeps
    rotation_deg: float = 5.0
    base_view: str = "front"


def _factor(b: int, x: float, g: torch.Generator) -> torch.Tensor:
    return (1.0 + (torch.rand(b, generator=g) * 2.0 - 1.0) * x).view(b, 1, 1, 1)


def color_jitter(img: torch.Tensor, cfg: AugmentConfig, g: torch.Generator) -> torch.Tensor:
    """``(B, H, W, 3)`` float in [0, 1] -> same (in place), per-image brightness/contrast/saturation.

    Each step blends the image with a degenerate one (black, its mean gray, its gray image) by a
    random factor ``f``: ``f * img + (1 - f) * degenerate``, clamped to [0, 1].
    """
    b = img.shape[0]
    img = img.mul_(_factor(b, cfg.brightness, g)).clamp_(0, 1)
    f = _factor(b, cfg.contrast, g)
    mean = (img @ _GRAY).mean((1, 2)).view(b, 1, 1, 1)
    img = img.mul_(f).add_((1 - f) * mean).clamp_(0, 1)
    f = _factor(b, cfg.saturation, g)
    gray = (img @ _GRAY).unsqueeze(-1)
    return img.mul_(f).add_(gray.mul_(1 - f)).clamp_(0, 1)


def crop_rotate(img: torch.Tensor, cfg: AugmentConfig, g: torch.Generator) -> torch.Tensor:
    """``(B, 3, H, W)`` float -> same: random 95%-area crop + rotation, resampled bilinearly."""
    b, _, h, w = img.shape
    s = math.sqrt(cfg.crop_area)  # side scale of a crop with the image's aspect ratio
    angle = (torch.rand(b, generator=g) * 2 - 1) * math.radians(cfg.rotation_deg)
    shift = (torch.rand(b, 2, generator=g) * 2 - 1) * (1 - s)  # keeps the crop inside the image
    cos, sin = torch.cos(angle) * s, torch.sin(angle) * s
    # Rotation in pixel space, written in normalized coordinates (x spans W, y spans H).
    theta = torch.stack(
        [
            torch.stack([cos, -sin * h / w, shift[:, 0]], -1),
            torch.stack([sin * w / h, cos, shift[:, 1]], -1),
        ],
        1,
    )
    grid = F.affine_grid(theta, (b, 3, h, w), align_corners=False)
    return F.grid_sample(img, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


def augment_images(images: dict[str, torch.Tensor], cfg: AugmentConfig, g: torch.Generator) -> dict[str, torch.Tensor]:
    """Augment a batch of views ``{view: (B, H, W, 3) uint8}``; returns new uint8 tensors."""
    views = sorted(images)
    b = images[views[0]].shape[0]
    x = torch.stack([images[v] for v in views]).flatten(0, 1).float().div_(255.0)  # (V*B, H, W, 3)
    if cfg.base_view in views:
        k = views.index(cfg.base_view)
        base = x[k * b : (k + 1) * b].permute(0, 3, 1, 2)  # grid_sample wants (B, 3, H, W)
        x[k * b : (k + 1) * b] = crop_rotate(base, cfg, g).permute(0, 2, 3, 1)
    x = color_jitter(x, cfg, g)
    x = x.mul_(255.0).add_(0.5).to(torch.uint8).unflatten(0, (len(views), b))  # round half up
    return {v: x[i] for i, v in enumerate(views)}
