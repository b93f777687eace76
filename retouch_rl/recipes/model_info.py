"""Print a policy preset's parameter counts per component, its token counts and deployable size.

``retouch-rl model-info model=<tiny|small|paper> variant=<name>``; ``policy=vitacformer`` counts the
ViTacFormer baseline's preset instead (``model.<shared vision field>`` overrides apply, as in train).
The model is built on PyTorch's ``meta`` device, so even the ``paper`` preset (billions of
parameters) is counted without memory.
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


def vitacformer_counts(policy) -> dict[str, int]:
    """Parameters of ViTacFormer's parts, in the order of its pass."""
    groups = {
        "image tokenizer": [policy.images],
        "task/proprio/touch embeddings": [policy.task, policy.proprio_in, policy.touch_in, policy.latent_in],
        "CVAE style encoder (training)": [policy.style_proprio, policy.style_action, policy.style_layers,
                                          policy.style_out],
        "cross-modal encoder": [policy.encoder, policy.encoder_norm],
        "future-touch branch": [policy.future_layers, policy.future_out, policy.future_in],
        "action decoder": [policy.action_layers, policy.action_out],
    }
    out = {name: sum(count(m) for m in modules) for name, modules in groups.items()}
    out["queries and positions"] = count(policy) - sum(out.values())
    return out


def describe_vitacformer(cfg) -> str:
    from retouch_rl.baseline_signals import HISTORY_FRAMES
    from retouch_rl.modules.vitacformer import ViTacFormerPolicy
    from retouch_rl.schema import HORIZON

    with torch.device("meta"):
        policy = ViTacFormerPolicy(cfg)
    lines = [
        f"model vitacformer {cfg.name}  width {cfg.dim}  heads {cfg.heads}  mlp {cfg.mlp}  layers encoder "
        f"{cfg.encoder_layers} / decoder {cfg.decoder_layers} / future touch {cfg.future_layers} / style "
        f"{cfg.style_layers}  z {cfg.latent_dim}",
        f"tokens: context {2 + HISTORY_FRAMES + cfg.image_tokens} (z, task, {HISTORY_FRAMES} proprio, "
        f"{len(cfg.views)} views x {cfg.image_tokens // len(cfg.views)} image)  touch {HISTORY_FRAMES}  "
        f"action queries {HORIZON}",
        f"{'component':<32}{'parameters':>16}",
    ]
    lines += [f"{k:<32}{v:>16,}" for k, v in vitacformer_counts(policy).items()]
    train = count(policy)
    lines += [f"{'total (training)':<32}{train:>16,}",
              f"{'used by full_pass (no style enc.)':<32}{train - vitacformer_counts(policy)['CVAE style encoder (training)']:>16,}"]
    return "\n".join(lines)


def _vitacformer(cfg: DictConfig) -> str:
    from retouch_rl.training.vitacformer_family import vitac_config

    return describe_vitacformer(vitac_config(cfg))


def _rdp(cfg: DictConfig) -> str:
    from retouch_rl.training.rdp_family import describe_rdp, rdp_config

    return describe_rdp(rdp_config(cfg))


# ``policy=<family>`` -> its description (the train recipe's families).
POLICIES = {"retouch": lambda cfg: describe(PolicyConfig.from_dict(cfg.model, cfg.variant)),
            "vitacformer": _vitacformer, "rdp": _rdp}


def main(cfg: DictConfig) -> None:
    policy = cfg.get("policy", "retouch")
    if policy not in POLICIES:
        raise ValueError(f"policy: expected one of {', '.join(POLICIES)}, got {policy!r}")
    print(POLICIES[policy](cfg))
