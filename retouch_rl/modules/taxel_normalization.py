"""Per-axis taxel normalization, shared by every tactile encoder (the TPE and the baselines')."""
from __future__ import annotations

import torch
from torch import nn

from retouch_rl.schema import FORCE_AXES, check_tensor


class TaxelNormalization(nn.Module):
    """Training-set per-axis taxel statistics as buffers: ``(..., 3) -> (..., 3)`` normalized."""

    taxel_mean: torch.Tensor
    taxel_std: torch.Tensor

    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("taxel_mean", torch.zeros(FORCE_AXES))
        self.register_buffer("taxel_std", torch.ones(FORCE_AXES))

    def set_normalization(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        """Store ``mean`` and ``std``, each of shape (3,); every std must be > 0."""
        mean = check_tensor("taxel_mean", torch.as_tensor(mean, dtype=torch.float32), (FORCE_AXES,), batch_dims=0)
        std = check_tensor("taxel_std", torch.as_tensor(std, dtype=torch.float32), (FORCE_AXES,), batch_dims=0)
        if (std <= 0).any():
            raise ValueError(f"taxel_std: every axis must be > 0, got {std.tolist()}")
        self.taxel_mean.copy_(mean)
        self.taxel_std.copy_(std)

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.taxel_mean) / self.taxel_std
