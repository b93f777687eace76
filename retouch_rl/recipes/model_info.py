"""Print a policy preset's parameter counts per component, its token counts and deployable size.

``retouch-rl model-info model=<tiny|small|paper> variant=<name>``. The model is built on PyTorch's
``meta`` device, so even the ``paper`` preset (billions of parameters) is counted without memory.
"""
from __future__ import annotations

import torch
from omegaconf import DictConfig

from retouch_rl.modules.configuration import PolicyConfig
from retouch_rl.modules.policy import ReTouchPolicy


def count(module: torch.nn.Module | None) -> int:
    return 0 if module is None else sum(p.numel() for p in module.parameters())


def component_counts(policy: ReTouchPolicy) -> dict[str, int]:
    """Parameters of the backbone, each expert (and its tactile encoder) and the projector."""
    out = {"context backbone": count(policy.backbone)}
    for name in ("fae", "hae"):
        expert = getattr(policy, name)
        if expert is not None:
            out[f"{name.upper()} (total)"] = count(expert)
            out[f"  {name.upper()} tactile encoder"] = count(expert.tactile)
    out["alignment projector"] = count(policy.projector)
    return out


def describe(cfg: PolicyConfig) -> str:
    with torch.device("meta"):
        policy = ReTouchPolicy(cfg)
    parts = component_counts(policy)
    train = count(policy)
    deploy = train - count(policy.hae) - count(policy.projector)
    lines = [
        f"model {cfg.name}  variant {cfg.variant}  ({cfg.switches.description})",
        f"layers {cfg.num_layers}  context width {cfg.ctx_dim}  expert width {cfg.expert_dim}  "
        f"heads {cfg.ctx_heads}/{cfg.expert_heads} (kv {cfg.kv_heads}, head dim {cfg.head_dim})  align layer {cfg.align_layer}",
        f"context tokens {cfg.context_len} ({len(cfg.views)} views x {cfg.tokens_per_view} + {cfg.text_tokens} text + 1 task)  "
        f"expert tokens {policy.fae.num_prefix} prefix + 16 actions",
        f"{'component':<28}{'parameters':>16}",
    ]
    lines += [f"{k:<28}{v:>16,}" for k, v in parts.items()]
    lines += [f"{'total (training)':<28}{train:>16,}", f"{'deployable (no HAE/proj.)':<28}{deploy:>16,}"]
    return "\n".join(lines)


def main(cfg: DictConfig) -> None:
    print(describe(PolicyConfig.from_dict(cfg.model, cfg.variant)))
