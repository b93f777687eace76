"""Deployable export: backbone + FAE only, safetensors + config json, same actions as training."""
import json

import pytest
import torch
from safetensors.torch import load_file

from retouch_rl.modules.configuration import PolicyConfig
from retouch_rl.modules.policy import ReTouchPolicy, example_inputs
from retouch_rl.schema import HORIZON, STATE_DIM, Keys


def _stats():
    g = torch.Generator().manual_seed(5)
    return {
        "action_mean": torch.randn(STATE_DIM, generator=g), "action_std": torch.rand(STATE_DIM, generator=g) + 0.5,
        "proprio_mean": torch.randn(STATE_DIM, generator=g), "proprio_std": torch.rand(STATE_DIM, generator=g) + 0.5,
        "taxel_mean": torch.tensor([0.1, -0.1, 0.5]), "taxel_std": torch.tensor([0.5, 0.5, 1.5]),
    }


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    torch.manual_seed(0)
    policy = ReTouchPolicy(PolicyConfig.preset("tiny")).eval()
    policy.set_normalization(_stats())
    path = policy.export_deployable(tmp_path_factory.mktemp("export") / "policy")
    return policy, path


def test_export_drops_the_hae_and_the_projector(exported):
    policy, path = exported
    tensors = load_file(str(path / "model.safetensors"))
    assert tensors and not any(k.startswith(("hae.", "projector.")) for k in tensors)
    assert any(k.startswith("fae.") for k in tensors) and any(k.startswith("backbone.") for k in tensors)
    deployed = ReTouchPolicy.load_deployable(path)
    assert deployed.hae is None and deployed.projector is None
    assert json.loads((path / "config.json").read_text())["config"]["name"] == "tiny"


def test_deployable_export_gives_the_training_models_actions(exported):
    policy, path = exported
    deployed = ReTouchPolicy.load_deployable(path)
    td = example_inputs(policy.cfg, batch=2, seed=1)
    td[Keys.NOISE] = torch.randn(2, HORIZON, STATE_DIM)
    with torch.no_grad():
        a, b = policy.full_pass(td.clone()), deployed.full_pass(td.clone())
        torch.testing.assert_close(a[Keys.CHUNK], b[Keys.CHUNK], rtol=0, atol=1e-6)
        ra, rb = policy.refine(a, 8), deployed.refine(b, 8)
    torch.testing.assert_close(ra[Keys.CHUNK], rb[Keys.CHUNK], rtol=0, atol=1e-6)
    torch.testing.assert_close(ra[Keys.LATENTS], rb[Keys.LATENTS], rtol=0, atol=1e-6)


def test_chunk_is_denormalized_with_the_action_statistics(exported):
    policy, _ = exported
    td = example_inputs(policy.cfg, batch=1, seed=2)
    with torch.no_grad():
        chunk = policy.full_pass(td)[Keys.CHUNK]
    s = _stats()
    policy.action_mean.zero_(), policy.action_std.fill_(1.0)
    try:
        with torch.no_grad():
            raw = policy.full_pass(td.clone().exclude(Keys.POLICY).set(Keys.NOISE, td[Keys.NOISE]))[Keys.CHUNK]
    finally:
        policy.set_normalization(s)
    torch.testing.assert_close(chunk, raw * s["action_std"] + s["action_mean"], rtol=1e-5, atol=1e-5)


def test_delta_actions_are_modelled_relative_to_the_chunk_start_state(tmp_path):
    from dataclasses import replace

    policy = ReTouchPolicy(replace(PolicyConfig.preset("tiny"), actions="delta"), deploy=True).eval()
    s = _stats()
    s["action_delta_mean"], s["action_delta_std"] = torch.full((STATE_DIM,), 0.01), torch.full((STATE_DIM,), 0.05)
    s["action_delta_std"][-1] = 10.0  # wider than the absolute spread: that joint stays absolute
    policy.set_normalization(s)
    torch.testing.assert_close(policy.action_std[:-1], s["action_delta_std"][:-1])  # the delta statistics
    assert policy.delta_mask[:-1].eq(1).all() and policy.delta_mask[-1] == 0
    state = torch.randn(2, STATE_DIM)
    chunk = state.unsqueeze(1) + 0.01 + 0.05 * torch.randn(2, HORIZON, STATE_DIM)
    normalized = policy.normalize_actions(chunk, state)
    torch.testing.assert_close(normalized[..., :-1], (chunk - state.unsqueeze(1) - 0.01)[..., :-1] / 0.05)
    torch.testing.assert_close(normalized[..., -1], (chunk[..., -1] - s["action_mean"][-1]) / s["action_std"][-1])
    torch.testing.assert_close(policy.denormalize_actions(normalized, state), chunk, rtol=0, atol=1e-5)
    td = example_inputs(policy.cfg, batch=2, seed=3)
    td[Keys.NOISE] = torch.randn(2, HORIZON, STATE_DIM)
    with torch.no_grad():
        start = policy.full_pass(td.clone())
        out = policy.refine(start.clone(), 4)
        _, delta = policy.refinement_operator()(start[Keys.CONTEXT], policy.normalize_state(start[Keys.CHUNK_STATE]),
                                                start[Keys.TACTILE_WINDOW], start[Keys.LATENTS], 4, start[Keys.NOISE])
    # the env gets the expert's delta plus the state the chunk started from
    origin = td[Keys.PROPRIO].unsqueeze(1) * policy.delta_mask
    expected = delta * policy.action_std + policy.action_mean + origin
    torch.testing.assert_close(out[Keys.CHUNK], expected, rtol=0, atol=1e-5)
    deployed = ReTouchPolicy.load_deployable(policy.export_deployable(tmp_path / "delta"))
    assert torch.equal(deployed.delta_mask, policy.delta_mask)
    with pytest.raises(ValueError, match="action_delta_mean"):
        policy.set_normalization({k: v for k, v in s.items() if not k.startswith("action_delta")})


def test_load_rejects_another_layout(exported, tmp_path):
    from retouch_rl.layout import builtin_layout

    _, path = exported
    meta = json.loads((path / "config.json").read_text())
    meta["layout_fingerprint"] = "0" * 16
    del meta["layout_spec"]
    (tmp_path / "config.json").write_text(json.dumps(meta))
    (tmp_path / "model.safetensors").write_bytes((path / "model.safetensors").read_bytes())
    with pytest.raises(ValueError, match="layout"):
        ReTouchPolicy.load_deployable(tmp_path, builtin_layout())


def test_set_normalization_names_a_bad_field():
    policy = ReTouchPolicy(PolicyConfig.preset("tiny"))
    bad = _stats()
    bad["action_std"] = torch.ones(17)
    with pytest.raises(ValueError, match="action_std"):
        policy.set_normalization(bad)
    with pytest.raises(ValueError, match="proprio_mean"):
        policy.set_normalization({"action_mean": torch.zeros(18), "action_std": torch.ones(18)})


def test_export_carries_its_tactile_layout(tmp_path):
    from retouch_rl.layout import TactileLayout, builtin_layout

    spec = builtin_layout().to_dict()
    maps = spec["patch_maps"]
    first = sorted(maps)[0]
    maps[first] = maps[first][::-1]  # another hand: the same grid wired the other way round
    other = TactileLayout.from_dict({**spec, "name": "mirrored_hand"})
    policy = ReTouchPolicy(PolicyConfig.preset("tiny"), layout=other)
    loaded = ReTouchPolicy.load_deployable(policy.export_deployable(tmp_path / "p"))
    assert loaded.layout.fingerprint() == other.fingerprint() != builtin_layout().fingerprint()
