"""The keys and signals the baselines' windows add to ``schema.Keys``: ViTacFormer's touch signal
(per finger the resultant force and its temporal difference, over a 16-frame history [App. B]) and
its history keys, and RDP's chunk and deployment-state keys.

Data (``data/history_windows.py``, ``data/rdp_windows.py``) and model (``modules/vitacformer.py``,
``modules/rdp.py``) share it, so neither imports the other.
"""
from __future__ import annotations

import torch

from retouch_rl.schema import FORCE_AXES, check_tensor

HISTORY_FRAMES = 16  # frames of proprio and touch history ViTacFormer reads [App. B]


class ViTacKeys:
    """The entries ViTacFormer's windows and passes add to the schema's (``Keys``)."""

    PROPRIO_HISTORY = "proprio_history"  # (16, 18) float32, proprio at t-15 .. t, oldest first
    TOUCH_HISTORY = "touch_history"  # (16, 6F) float32, tactile_features at t-15 .. t
    FUTURE_TOUCH = "future_touch"  # (16, 6F) float32, tactile_features at t+1 .. t+16
    FUTURE_TOUCH_MASK = "future_touch_mask"  # (16,) bool, False where t+1+j ran past the episode end
    PREDICTED_TOUCH = ("policy", "future_touch")  # (16, 6F) float32, the branch's prediction, normalized


class RDPKeys:
    """The entries RDP's windows and its deployment state add to the schema's (``Keys``)."""

    TACTILE_CHUNK = "tactile_chunk"  # (16, F, N, 3) float32, the raw taxel frames at t .. t+15
    LATENT = ("policy", "rdp_latent")  # (S, C) float32, the AT latent the slow level last sampled
    HIDDEN = ("policy", "rdp_hidden")  # (L, H) float32, the AT decoder's GRU state after the last step
    # The step index within the latent's window is Keys.PHASE: () int64, steps decoded from it so far.


def touch_dim(num_fingers: int) -> int:
    """Width of one frame's touch signal: per finger a 3-D force and its 3-D difference."""
    return 2 * FORCE_AXES * num_fingers


def tactile_features(frames: torch.Tensor) -> torch.Tensor:
    """``(..., T, F, N, 3)`` taxel frames -> ``(..., T, 6F)`` touch signal, oldest frame first.

    Columns ``[0, 3F)``: each finger's resultant force, the sum over its ``N`` taxels (finger-major:
    ``f0x f0y f0z f1x ...``); columns ``[3F, 6F)``: that force minus the previous frame's, zero at
    the first frame (a sensor at rest before the sequence starts).
    """
    check_tensor("tactile frames", frames, (None, None, None, FORCE_AXES))
    force = frames.sum(-2).flatten(-2)  # (..., T, F, N, 3) -> (..., T, F, 3) -> (..., T, 3F)
    diff = torch.cat([torch.zeros_like(force[..., :1, :]), force[..., 1:, :] - force[..., :-1, :]], -2)
    return torch.cat([force, diff], -1)
