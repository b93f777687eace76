"""Attention structure as data: block flags and their cumulative sum (the openpi convention).

Every token carries a flag; a flag of 1 opens a new block. Token ``i`` may attend to token ``j``
when ``cumsum(flags)[j] <= cumsum(flags)[i]``: a block sees itself and every earlier block, never a
later one. Prefix-LM, causal and ReTouch's directional mask [SPEC 3] are all this one function.

The expert's own tokens are laid out as blocks (see ``action_expert.py``)::

    [chunk state + observed tactile] [foresight queries] [action tokens] [aux force queries]
            block 1                       block 2            block 3          block 4

so the queries and everything before them never see action tokens, and action tokens see all.
"""
from __future__ import annotations

import torch


def block_flags(*blocks: tuple[int, bool]) -> torch.Tensor:
    """Flags for consecutive groups ``(length, opens_block)``: ``(N,)`` long, 1 at each block start."""
    flags = []
    for length, opens in blocks:
        if length:
            flags += [int(opens)] + [0] * (length - 1)
    return torch.tensor(flags, dtype=torch.long)


def block_mask(flags: torch.Tensor, pad: torch.Tensor | None = None) -> torch.Tensor:
    """``(N,)`` or ``(B, N)`` flags -> ``(..., N, N)`` bool, ``mask[i, j]`` True when ``i`` may attend ``j``.

    ``pad`` (same shape as ``flags``, True = real token) removes padded keys.
    """
    rank = torch.cumsum(flags, dim=-1)
    mask = rank[..., None, :] <= rank[..., :, None]
    if pad is not None:
        mask = mask & pad[..., None, :]
    return mask


def joint_mask(own: torch.Tensor, context_valid: torch.Tensor) -> torch.Tensor:
    """Mask for expert tokens attending to ``[context keys, own keys]``.

    ``own`` is the ``(N, N)`` block mask of the expert's tokens; ``context_valid`` is ``(B, Lc)``
    (True = real context token). Every expert token sees every real context token, since the
    context is block 0. Returns ``(B, 1, N, Lc + N)`` for scaled_dot_product_attention.
    """
    b, n = context_valid.shape[0], own.shape[-1]
    ctx = context_valid[:, None, :].expand(b, n, -1)
    return torch.cat([ctx, own.expand(b, n, n)], dim=-1)[:, None]
