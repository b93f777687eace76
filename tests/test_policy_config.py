"""Policy presets and variants: dataclass, Hydra groups and the model-info recipe agree."""
import dataclasses

import pytest
import torch
from hydra import compose, initialize_config_module

from retouch_rl.modules.configuration import PRESETS, VARIANTS, PolicyConfig
from retouch_rl.modules.policy import ReTouchPolicy
from retouch_rl.recipes import model_info


def _compose(name, overrides=()):
    with initialize_config_module("retouch_rl.configs", version_base="1.3"):
        return compose(name, overrides=list(overrides))


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_model_yaml_equals_the_preset(preset):
    cfg = _compose("model_info", [f"model={preset}"])
    assert PolicyConfig.from_dict(cfg.model, cfg.variant) == PolicyConfig.preset(preset)


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_every_variant_has_a_hydra_config(variant):
    cfg = _compose("model_info", [f"variant={variant}", "model=tiny"])
    assert PolicyConfig.from_dict(cfg.model, cfg.variant).variant == variant


def test_paper_preset_has_the_papers_shapes():
    cfg = PolicyConfig.preset("paper")
    assert (cfg.num_layers, cfg.expert_dim, cfg.expert_heads, cfg.align_layer) == (18, 1024, 8, 12)
    assert cfg.projector_dim == 1024 and cfg.lambda_align == 0.1 and cfg.flow_steps == 10
    with torch.device("meta"):
        policy = ReTouchPolicy(cfg)
    mlp = policy.fae.tactile.descriptor_mlp
    assert (mlp[0].in_features, mlp[0].out_features, mlp[2].out_features) == (8, 256, 1024)


def test_small_preset_is_a_few_million_parameters_with_a_light_expert():
    policy = ReTouchPolicy(PolicyConfig.preset("small"))
    total = sum(p.numel() for p in policy.parameters())
    backbone = sum(p.numel() for p in policy.backbone.parameters())
    fae = sum(p.numel() for p in policy.fae.parameters())
    assert 2e6 < total < 1e7 and backbone > 5 * fae


def test_model_info_prints_the_parameter_count(capsys):
    model_info.main(_compose("model_info", ["model=tiny"]))
    out = capsys.readouterr().out
    total = sum(p.numel() for p in ReTouchPolicy(PolicyConfig.preset("tiny")).parameters())
    assert f"{total:,}" in out and "deployable" in out


def test_config_round_trips_through_a_dict():
    cfg = PolicyConfig.preset("small", variant="no_tpe")
    assert PolicyConfig(**cfg.to_dict()) == cfg
    assert dataclasses.replace(cfg) == cfg


def test_invalid_config_names_the_field():
    with pytest.raises(ValueError, match="align_layer"):
        PolicyConfig.preset("tiny", align_layer=5)
    with pytest.raises(ValueError, match="preset"):
        PolicyConfig.preset("huge")
    with pytest.raises(ValueError, match="unknown PolicyConfig fields"):
        PolicyConfig.from_dict({"widht": 3})


def test_backbone_plugs_in_through_the_protocol_and_must_match_the_experts():
    from retouch_rl.modules.context_backbone import ContextBackbone, ScratchContextBackbone

    cfg = PolicyConfig.preset("tiny")
    backbone = ScratchContextBackbone(cfg)
    assert isinstance(backbone, ContextBackbone)
    assert ReTouchPolicy(cfg, backbone=backbone).backbone is backbone
    other = ScratchContextBackbone(PolicyConfig.preset("tiny", head_dim=8))
    with pytest.raises(ValueError, match="head_dim"):
        ReTouchPolicy(cfg, backbone=other)


def test_backbone_as_a_tensordict_module_writes_the_cache():
    from retouch_rl.modules.context_backbone import ScratchContextBackbone
    from retouch_rl.modules.policy import example_inputs
    from retouch_rl.schema import Keys

    cfg = PolicyConfig.preset("tiny")
    backbone = ScratchContextBackbone(cfg)
    td = example_inputs(cfg, batch=2)
    td.set_non_tensor(Keys.INSTRUCTION, "wipe")
    td = backbone(td)
    assert backbone.out_keys == [Keys.CONTEXT]
    ctx = td[Keys.CONTEXT]
    assert ctx["k"].shape == (2, cfg.num_layers, cfg.kv_heads, cfg.context_len, cfg.head_dim)
    assert ctx["valid"].shape == (2, cfg.context_len) and ctx["valid"][:, : 3 * cfg.tokens_per_view].all()
    assert not ctx["valid"].all()  # the short instruction leaves padded byte patches
