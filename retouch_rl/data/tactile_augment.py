"""Tactile augmentation: the sensor errors a deployed skin shows, applied to training windows.

Each effect is a switch with a strength (0 turns it off), drawn per sample from the batch's
generator, and applied alike to every observed window of a sample (``tactile_window`` and the
three ``offset_tactile_windows``), so a sample's windows stay one consistent stream:

| effect | per sample | strength |
|---|---|---|
| taxel dropout | each taxel of each frame reads 0 with this probability | ``dropout`` |
| per-finger gain drift | each finger's forces scaled by ``1 + N(0, gain_drift)`` | ``gain_drift`` |
| dead taxels | each taxel reads 0 in every frame with this probability | ``dead_taxels`` |
| additive noise | Gaussian noise of this std per taxel and axis, N | ``noise`` |
| time jitter | the tactile stream lags the rest by 0..``time_jitter`` frames (the first frame repeats) | ``time_jitter`` |

The future-tactile ground truth (the HAE's input and the alignment target) is left clean.
Windows are ``(B, T, F, N, 3)``; offset windows ``(B, O, T, F, N, 3)``.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import torch

from retouch_rl.schema import Keys


@dataclass(frozen=True)
class TactileAugmentConfig:
    dropout: float = 0.0
    gain_drift: float = 0.0
    dead_taxels: float = 0.0
    noise: float = 0.0
    time_jitter: int = 0

    def __post_init__(self) -> None:
        for name, v in asdict(self).items():
            if not v >= 0:
                raise ValueError(f"data.tactile_augment.{name}: expected >= 0, got {v}")
        for name in ("dropout", "dead_taxels"):
            if getattr(self, name) >= 1:
                raise ValueError(f"data.tactile_augment.{name}: expected a probability < 1, got {getattr(self, name)}")
        if int(self.time_jitter) != self.time_jitter:
            raise ValueError(f"data.tactile_augment.time_jitter: expected whole frames, got {self.time_jitter}")

    @property
    def active(self) -> bool:
        return any(asdict(self).values())


def augment_tactile(td, cfg: TactileAugmentConfig, g: torch.Generator) -> None:
    """Augment the observed tactile windows of batch ``td`` in place (see the module docstring)."""
    window = td.get(Keys.TACTILE_WINDOW)  # (B, T, F, N, 3)
    b, t, f, n, _ = window.shape
    streams = [window.unsqueeze(1)]  # (B, 1, T, F, N, 3)
    if Keys.OFFSET_TACTILE_WINDOWS in td.keys():
        streams.append(td.get(Keys.OFFSET_TACTILE_WINDOWS))  # (B, O, T, F, N, 3)
    x = torch.cat(streams, 1)  # (B, 1 + O, T, F, N, 3)
    if cfg.time_jitter:
        x = _lag(x, torch.randint(0, int(cfg.time_jitter) + 1, (b,), generator=g))
    scale = torch.ones(b, 1, 1, f, n, 1)
    if cfg.gain_drift:
        scale = scale * (1.0 + cfg.gain_drift * torch.randn(b, 1, 1, f, 1, 1, generator=g))
    if cfg.dead_taxels:
        scale = scale * (torch.rand(b, 1, 1, f, n, 1, generator=g) >= cfg.dead_taxels)
    x = x * scale
    if cfg.noise:
        x = x + cfg.noise * torch.randn(x.shape, generator=g)
    if cfg.dropout:
        x = x * (torch.rand(*x.shape[:-1], 1, generator=g) >= cfg.dropout)
    td.set(Keys.TACTILE_WINDOW, x[:, 0].contiguous())
    if len(streams) > 1:
        td.set(Keys.OFFSET_TACTILE_WINDOWS, x[:, 1:].contiguous())


def _lag(x: torch.Tensor, lag: torch.Tensor) -> torch.Tensor:
    """Each sample's windows ``(B, W, T, ...)`` delayed by ``lag[b]`` frames, the first frame held."""
    t = x.shape[2]
    src = (torch.arange(t)[None] - lag[:, None]).clamp(min=0)  # (B, T)
    index = src.view(src.shape[0], 1, t, *([1] * (x.dim() - 3))).expand(-1, x.shape[1], -1, *x.shape[3:])
    return torch.gather(x, 2, index)
