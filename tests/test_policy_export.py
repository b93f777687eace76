"""Deployable export: backbone + FAE only, safetensors + config json, same actions as training."""
import json

import pytest
import torch
from safetensors.torch import load_file

from retouch_rl.integrity import IntegrityError, seal_json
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
    (tmp_path / "model.safetensors").write_bytes((path / "model.safetensors").read_bytes())
    (tmp_path / "config.json").write_text(json.dumps(seal_json(meta, {"model.safetensors": tmp_path / "model.safetensors"})))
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


def test_export_carries_the_sha256_of_its_weights_and_its_config(exported):
    _, path = exported
    meta = json.loads((path / "config.json").read_text())
    import hashlib

    assert meta["files_sha256"]["model.safetensors"] == hashlib.sha256((path / "model.safetensors").read_bytes()).hexdigest()
    assert len(meta["sha256"]) == 64


def copy_of_export(exported, folder):
    import shutil

    shutil.copytree(exported[1], folder)
    return folder


def test_flipped_weights_that_still_decode_are_refused_naming_the_file(exported, tmp_path):
    bad = copy_of_export(exported, tmp_path / "bad")
    blob = bytearray((bad / "model.safetensors").read_bytes())
    blob[-3] ^= 0x01  # the lowest mantissa bit of the last float: still a finite weight
    (bad / "model.safetensors").write_bytes(bytes(blob))
    with pytest.raises(IntegrityError, match=r"model\.safetensors: sha256 does not match"):
        ReTouchPolicy.load_deployable(bad)


def test_an_edited_number_in_config_json_is_refused(exported, tmp_path):
    bad = copy_of_export(exported, tmp_path / "bad")
    meta = json.loads((bad / "config.json").read_text())
    meta["config"]["flow_steps"] += 1
    (bad / "config.json").write_text(json.dumps(meta))
    with pytest.raises(IntegrityError, match=r"config\.json: content does not match"):
        ReTouchPolicy.load_deployable(bad)


def test_an_export_written_before_checksums_loads_with_a_warning(exported, tmp_path):
    old = copy_of_export(exported, tmp_path / "old")
    meta = json.loads((old / "config.json").read_text())
    meta = {k: v for k, v in meta.items() if k not in ("sha256", "files_sha256")}
    (old / "config.json").write_text(json.dumps(meta))
    with pytest.warns(UserWarning, match="no sha256"):
        ReTouchPolicy.load_deployable(old)


def test_weights_of_another_model_are_one_line_naming_the_file_and_keys(exported, tmp_path):
    from safetensors.torch import save_file

    bad = copy_of_export(exported, tmp_path / "bad")
    tensors = load_file(str(bad / "model.safetensors"))
    first = sorted(tensors)[0]
    tensors["no_such.weight"] = tensors.pop(first)
    save_file(tensors, str(bad / "model.safetensors"))
    meta = json.loads((bad / "config.json").read_text())
    (bad / "config.json").write_text(json.dumps(seal_json(meta, {"model.safetensors": bad / "model.safetensors"})))
    with pytest.raises(ValueError, match=rf"model\.safetensors: weights do not fit.*missing 1 \(first: {first}\).*"
                                         r"unexpected 1 \(first: no_such\.weight\)") as err:
        ReTouchPolicy.load_deployable(bad)
    assert "\n" not in str(err.value)


def test_a_reexport_removes_the_temp_files_a_killed_export_left(exported, tmp_path):
    policy, _ = exported
    out = policy.export_deployable(tmp_path / "p")
    (out / ".model.k1ll3d.safetensors").write_bytes(b"half")
    (out / ".config.k1ll3d.json").write_text("{")
    policy.export_deployable(out)
    assert sorted(p.name for p in out.iterdir()) == ["config.json", "model.safetensors"]
