"""AdamW over named parameter groups, each with its own warmup + cosine schedule [SPEC 6]."""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import nn

from retouch_rl.training.schedule import WarmupCosine, make_scheduler


def build_optimizer(
    groups: Mapping[str, Sequence[nn.Parameter]],
    cfg: Mapping[str, Any],
    total_steps: int,
    frozen_steps: Mapping[str, int] | None = None,
) -> tuple[torch.optim.AdamW, torch.optim.lr_scheduler.LambdaLR]:
    """``cfg`` is the ``optim`` config group: ``lr``, ``lr_final``, ``warmup_steps``, ``weight_decay``,
    ``betas``, ``eps``. ``frozen_steps[name]`` holds group ``name`` at lr 0 for that many steps."""
    frozen_steps = dict(frozen_steps or {})
    unknown = set(frozen_steps) - set(groups)
    if unknown:
        raise ValueError(f"frozen_steps: unknown parameter groups {sorted(unknown)}; have {sorted(groups)}")
    param_groups, schedules = [], []
    for name, params in groups.items():
        params = [p for p in params if p.requires_grad]
        if not params:
            continue
        param_groups.append({"params": params, "name": name})
        schedules.append(WarmupCosine(
            warmup_steps=int(cfg["warmup_steps"]), total_steps=int(total_steps), lr_peak=float(cfg["lr"]),
            lr_final=float(cfg["lr_final"]), frozen_steps=int(frozen_steps.get(name, 0)),
        ))
    if not param_groups:
        raise ValueError("optimizer: no trainable parameters")
    opt = torch.optim.AdamW(param_groups, lr=float(cfg["lr"]), betas=tuple(float(b) for b in cfg["betas"]),
                            eps=float(cfg["eps"]), weight_decay=float(cfg["weight_decay"]))
    return opt, make_scheduler(opt, schedules)
