"""Stop a run at the first non-finite loss term or gradient norm, naming the step and the term.

The guard runs *before* the optimizer step, so the weights are never touched by a NaN update and
the last checkpoint on disk (written only from finite states) stays the last good one. Only a
checkpoint known to be good is called so: one this run saved, or the one it resumed from once a
step from it was finite.
"""
from __future__ import annotations

from collections.abc import Mapping

import torch


class NonFiniteLossError(FloatingPointError):
    """A loss term (or the gradient norm) went NaN/inf. ``step`` and ``term`` say where."""

    def __init__(self, step: int, term: str, value: float, checkpoint: str | None = None, note: str = ""):
        self.step, self.term, self.value = step, term, value
        kept = f"; the last good checkpoint is kept at {checkpoint}" if checkpoint else ""
        super().__init__(f"{term} is {value} at step {step}: stopping before the update{kept}{note}")


def check_finite(terms: Mapping[str, torch.Tensor | float], step: int, checkpoint: str | None = None,
                 note: str = "") -> None:
    """Raise :class:`NonFiniteLossError` for the first term (in key order) that is NaN or inf."""
    for name, value in terms.items():
        v = value.detach() if isinstance(value, torch.Tensor) else torch.tensor(float(value))
        if not torch.isfinite(v).all():
            bad = v[~torch.isfinite(v)].flatten()[0].item() if v.ndim else v.item()
            raise NonFiniteLossError(step, name, bad, checkpoint, note)
