"""Exponential moving average of a model's weights (optional in stage 2).

``shadow = decay_t * shadow + (1 - decay_t) * param`` after each optimizer step, with the usual
warm start ``decay_t = min(decay, (1 + n) / (10 + n))`` so early averages are not dominated by the
random init. Integer buffers (counters) are copied, not averaged.
"""
from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch
from torch import nn


class EMA:
    def __init__(self, model: nn.Module, decay: float = 0.999, warm_start: bool = True):
        if not 0.0 <= decay < 1.0:
            raise ValueError(f"ema.decay: expected a value in [0, 1), got {decay}")
        self.decay, self.warm_start, self.num_updates = decay, warm_start, 0
        self.shadow = {k: v.detach().clone() for k, v in model.state_dict().items()}

    def current_decay(self) -> float:
        if not self.warm_start:
            return self.decay
        return min(self.decay, (1 + self.num_updates) / (10 + self.num_updates))

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        d = self.current_decay()
        for k, v in model.state_dict().items():
            s = self.shadow[k]
            if s.is_floating_point():
                s.lerp_(v.detach().to(s.dtype), 1.0 - d)
            else:
                s.copy_(v)
        self.num_updates += 1

    def state_dict(self) -> dict:
        return {"decay": self.decay, "warm_start": self.warm_start, "num_updates": self.num_updates,
                "shadow": {k: v.clone() for k, v in self.shadow.items()}}

    def load_state_dict(self, state: dict) -> None:
        missing = set(self.shadow) ^ set(state["shadow"])
        if missing:
            raise ValueError(f"ema: state keys differ from the model's: {sorted(missing)[:5]}")
        self.decay, self.warm_start, self.num_updates = state["decay"], state["warm_start"], state["num_updates"]
        for k, v in state["shadow"].items():
            self.shadow[k].copy_(v)

    @contextlib.contextmanager
    def swapped_into(self, model: nn.Module) -> Iterator[nn.Module]:
        """Temporarily load the averaged weights into ``model`` (for evaluation or export)."""
        backup = {k: v.detach().clone() for k, v in model.state_dict().items()}
        model.load_state_dict(self.shadow)
        try:
            yield model
        finally:
            model.load_state_dict(backup)
