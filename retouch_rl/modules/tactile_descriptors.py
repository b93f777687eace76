"""Patch statistics of the Tactile-Patch Encoder: soft contact gating and the 8-number descriptor.

These are the parameter-free equations of SPEC section 2 (paper eqs. tpe_gate, tpe_statistics).
They are plain functions so that the encoder and the pretraining targets share one definition.

Shapes: forces ``f`` are ``(..., F, N, 3)`` (fingers, taxels per finger, force axes), already
normalized per axis; ``masks`` is the layout's ``(F, P, N)`` patch membership as float.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

DESCRIPTOR_DIM = 8  # gated mean force (3) + component-wise max |f| (3) + area (1) + strength (1)


@dataclass
class PatchStatistics:
    """Per-patch statistics of one or more tactile frames; every field is ``(..., F, P[, 3])``."""

    weight_sum: torch.Tensor  # W_p = sum_j w_j, (..., F, P)
    mean_force: torch.Tensor  # sum_j w_j f_j / max(W_p, eps), (..., F, P, 3)
    max_abs_force: torch.Tensor  # max_j |f_j| component-wise, (..., F, P, 3)
    area: torch.Tensor  # a_p = W_p / |I_p|, (..., F, P)
    strength: torch.Tensor  # q_p = max_j ||f_j||, (..., F, P)

    def descriptor(self) -> torch.Tensor:
        """The 8-number patch descriptor ``u_p``, ``(..., F, P, 8)``."""
        return torch.cat(
            [self.mean_force, self.max_abs_force, self.area[..., None], self.strength[..., None]], dim=-1
        )


def contact_weights(f: torch.Tensor, theta_c: float, gamma_c: float) -> torch.Tensor:
    """Soft contact weight of every taxel, ``w_j = sigmoid((||f_j|| - theta_c) / gamma_c)``: (..., N, 3) -> (..., N)."""
    return _gate(torch.linalg.vector_norm(f, dim=-1), theta_c, gamma_c)


def _gate(norm: torch.Tensor, theta_c: float, gamma_c: float) -> torch.Tensor:
    return torch.sigmoid((norm - theta_c) / gamma_c)


def patch_statistics(
    f: torch.Tensor, masks: torch.Tensor, theta_c: float, gamma_c: float, eps: float
) -> PatchStatistics:
    """Aggregate each patch's taxels: ``(..., F, N, 3)`` forces, ``(F, P, N)`` masks -> PatchStatistics."""
    norm = torch.linalg.vector_norm(f, dim=-1)  # (..., F, N)
    w = _gate(norm, theta_c, gamma_c)  # contact_weights, reusing the norms
    weight_sum = torch.einsum("...fn,fpn->...fp", w, masks)
    gated_sum = torch.einsum("...fnc,fpn->...fpc", w[..., None] * f, masks)
    mean_force = gated_sum / weight_sum.clamp_min(eps)[..., None]
    max_abs = _patch_max(f.abs(), masks)  # (..., F, P, 3)
    strength = _patch_max(norm[..., None], masks).squeeze(-1)  # (..., F, P)
    area = weight_sum / masks.sum(-1)
    return PatchStatistics(weight_sum, mean_force, max_abs, area, strength)


def _patch_max(values: torch.Tensor, masks: torch.Tensor) -> torch.Tensor:
    """Per-patch max of non-negative ``values`` ``(..., F, N, C)`` -> ``(..., F, P, C)``.

    A scatter-max from zeros is exact because the values are >= 0 and no patch is empty; it is
    several times faster than masking an ``(F, P, N)`` broadcast.
    """
    F, P, _ = masks.shape
    index = masks.argmax(dim=-2)[:, :, None].expand(values.shape)  # patch of each taxel
    out = values.new_zeros(*values.shape[:-2], P, values.shape[-1])
    return out.scatter_reduce(-2, index, values, reduce="amax", include_self=True)
