"""Tactile inputs of the ablations and baselines [SPEC 9]; every other part is the ReTouch code.

- ``FlatTactileEncoder`` (``no_tpe``): the TPE's temporal structure, but each frame is flattened
  (5 x 120 x 3 = 1800 numbers) and an MLP emits the 5 frame tokens, so no finger-wise or patch
  structure is imposed ("w/o Tactile-Patch Encoder").
- ``HistoryTokenEncoder`` (``tactile_vla``): the 10-frame window through an MLP into one token.
- ``CurrentFrameState`` (``pi0_tactile``): the current frame, normalized and flattened, appended to
  the proprio state.
- ``force_targets`` (``tactile_vla``): per-step, per-finger mean force that the 16 auxiliary force
  queries regress.
"""
from __future__ import annotations

import torch
from torch import nn

from retouch_rl.layout import TactileLayout, builtin_layout
from retouch_rl.modules.tactile_encoder import TactilePatchEncoder, TPEConfig
from retouch_rl.modules.taxel_normalization import TaxelNormalization
from retouch_rl.schema import FORCE_AXES, HISTORY, Keys, check_tensor


class FlatTactileEncoder(TactilePatchEncoder):
    """``no_tpe``: the per-frame tokens come from an MLP on the flattened frame; pooling over time is the TPE's.

    Same shapes as the TPE: ``(B, T, F, N, 3) -> (B, T, F, D)``, so the rest of the model is unchanged.
    """

    def __init__(self, cfg: TPEConfig, layout: TactileLayout | None = None, hidden: int = 128) -> None:
        super().__init__(cfg, layout)
        # The patch descriptor path is what this ablation removes.
        self.descriptor_mlp = self.finger_embedding = self.patch_embedding = self.pool_score = None  # type: ignore[assignment]
        f, n, c = self.frame_shape
        self.flat_mlp = nn.Sequential(nn.Linear(f * n * c, hidden), nn.SiLU(), nn.Linear(hidden, f * cfg.dim))

    def _tokens(self, x: torch.Tensor) -> torch.Tensor:
        """The TPE's per-frame hook (inputs already checked): ``(..., F, N, 3) -> (..., F, D)``."""
        lead = x.shape[:-3]
        z = self.flat_mlp(self.normalize(x).flatten(-3))  # (..., F*N*3) -> (..., F*D)
        return self.norm(z.view(*lead, self.layout.num_fingers, self.cfg.dim))


class HistoryTokenEncoder(TaxelNormalization):
    """``tactile_vla``: ``(B, 10, F, N, 3) -> (B, 1, D)``, one prefix token for the whole window.

    The MLP's first layer is shared by the frames (1800 -> hidden), then the 10 frame features are
    concatenated and projected; a factorized MLP on the flattened window.
    """

    def __init__(self, dim: int, layout: TactileLayout | None = None, hidden: int = 128) -> None:
        super().__init__()
        layout = layout or builtin_layout()
        self.frame_shape = (layout.num_fingers, layout.taxels_per_finger, FORCE_AXES)
        f, n, c = self.frame_shape
        self.frame = nn.Sequential(nn.Linear(f * n * c, hidden), nn.SiLU())
        self.mix = nn.Sequential(nn.Linear(HISTORY * hidden, dim), nn.SiLU(), nn.Linear(dim, dim))
        self.norm = nn.LayerNorm(dim)

    def observed_tokens(self, window: torch.Tensor) -> torch.Tensor:
        check_tensor(Keys.TACTILE_WINDOW, window, (HISTORY, *self.frame_shape), batch_dims=1)
        h = self.frame(self.normalize(window).flatten(-3))  # (B, 10, hidden)
        return self.norm(self.mix(h.flatten(1)))[:, None]


class CurrentFrameState(TaxelNormalization):
    """``pi0_tactile``: the window's current frame, normalized and flattened: ``(B, 10, F, N, 3) -> (B, F*N*3)``."""

    def __init__(self, layout: TactileLayout | None = None) -> None:
        super().__init__()
        layout = layout or builtin_layout()
        self.frame_shape = (layout.num_fingers, layout.taxels_per_finger, FORCE_AXES)
        self.dim = layout.num_fingers * layout.taxels_per_finger * FORCE_AXES

    def forward(self, window: torch.Tensor) -> torch.Tensor:
        check_tensor(Keys.TACTILE_WINDOW, window, (HISTORY, *self.frame_shape), batch_dims=1)
        return self.normalize(window[:, -1]).flatten(1)


def force_targets(future: torch.Tensor, norm: TaxelNormalization) -> torch.Tensor:
    """Tactile-VLA's force targets: mean normalized force per finger and step, ``(B, 16, F, N, 3) -> (B, 16, F*3)``."""
    return norm.normalize(future).mean(-2).flatten(-2)
