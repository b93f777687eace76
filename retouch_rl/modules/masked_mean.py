"""The masked mean every loss and metric over padded chunks uses."""
from __future__ import annotations

import torch


def masked_mean(values: torch.Tensor, mask: torch.Tensor, dim: int | tuple[int, ...] | None = None) -> torch.Tensor:
    """Mean of ``values`` where ``mask`` (True = counted), over ``dim`` (None: every element).

    ``mask`` broadcasts against ``values`` from the left, e.g. ``(B, H)`` against ``(B, H, A)``. An
    empty selection gives 0, still with a gradient path to ``values``, so a batch with nothing
    supervised contributes nothing instead of NaN.
    """
    m = mask.to(values.dtype)
    m = m.reshape(*m.shape, *(1,) * (values.ndim - m.ndim)).expand_as(values)
    if dim is None:
        return (values * m).sum() / m.sum().clamp_min(1.0)
    return (values * m).sum(dim) / m.sum(dim).clamp_min(1.0)
