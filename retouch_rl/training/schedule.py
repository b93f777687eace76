"""Learning-rate schedule of SPEC 6: linear warmup, then cosine decay from ``lr_peak`` to ``lr_final``.

*paper*: 1k warmup updates, cosine 2.5e-5 -> 2.5e-6 over the run (80k policy / 20k encoder steps).
``frozen_steps`` holds a parameter group at lr 0 for its first steps (the policy's TPE copies are
frozen for the first 5k steps): AdamW's decoupled weight decay scales by ``lr`` too, so an lr of 0
leaves those weights exactly unchanged while the group stays registered (DDP sees a fixed graph).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch


@dataclass
class WarmupCosine:
    """Multiplicative factor on ``lr_peak`` at a given step (a picklable ``LambdaLR`` lambda).

    Plain numbers only, so ``LambdaLR.state_dict()`` holds primitives and loads with
    ``weights_only=True``.
    """

    warmup_steps: int
    total_steps: int
    lr_peak: float
    lr_final: float
    frozen_steps: int = 0

    def __post_init__(self) -> None:
        if self.total_steps < 1:
            raise ValueError(f"schedule.total_steps: expected >= 1, got {self.total_steps}")
        if self.warmup_steps < 0 or self.frozen_steps < 0:
            raise ValueError(
                f"schedule: warmup_steps and frozen_steps must be >= 0, got {self.warmup_steps}, {self.frozen_steps}"
            )
        if not 0 <= self.lr_final <= self.lr_peak:
            raise ValueError(f"schedule: expected 0 <= lr_final <= lr_peak, got {self.lr_final}, {self.lr_peak}")

    def lr(self, step: int) -> float:
        if step < self.frozen_steps:
            return 0.0
        if step < self.warmup_steps:
            return self.lr_peak * (step + 1) / self.warmup_steps  # step 0 already moves
        span = max(1, self.total_steps - self.warmup_steps)
        progress = min(1.0, (step - self.warmup_steps) / span)
        return self.lr_final + 0.5 * (self.lr_peak - self.lr_final) * (1.0 + math.cos(math.pi * progress))

    def __call__(self, step: int) -> float:
        return self.lr(step) / self.lr_peak if self.lr_peak > 0 else 0.0


def make_scheduler(optimizer: torch.optim.Optimizer, schedules: list[WarmupCosine]) -> torch.optim.lr_scheduler.LambdaLR:
    """One schedule per parameter group; each group's ``lr`` must be set to its ``lr_peak``."""
    if len(schedules) != len(optimizer.param_groups):
        raise ValueError(
            f"schedules: expected one per parameter group ({len(optimizer.param_groups)}), got {len(schedules)}"
        )
    for group, sched in zip(optimizer.param_groups, schedules):
        group["lr"] = sched.lr_peak
        group["initial_lr"] = sched.lr_peak
    return torch.optim.lr_scheduler.LambdaLR(optimizer, lr_lambda=list(schedules))
