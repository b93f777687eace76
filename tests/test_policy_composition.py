"""full_pass and refine are TensorDictSequentials of keyed steps that a user can recompose."""
from __future__ import annotations

import copy

import pytest
import torch
from tensordict.nn import TensorDictModule, TensorDictSequential

from retouch_rl.modules.configuration import PolicyConfig
from retouch_rl.modules.policy import ReTouchPolicy, example_inputs
from retouch_rl.modules.policy_steps import ContextStep, ForesightStep, RefinementStep, tactile_step
from retouch_rl.modules.refinement import offsets_tensor, refine_chunk
from retouch_rl.schema import Keys


@pytest.fixture(scope="module")
def policy():
    torch.manual_seed(0)
    return ReTouchPolicy(PolicyConfig.preset("tiny")).eval()


def _inputs(policy, seed=0):
    td = example_inputs(policy.cfg, batch=2, seed=seed)
    td[Keys.NOISE] = torch.randn(2, 16, 18, generator=torch.Generator().manual_seed(seed))
    return td


def test_full_pass_is_tpe_then_context_then_fae(policy):
    full = policy.pipelines["full_pass"]
    assert isinstance(full, TensorDictSequential)
    assert [type(m) for m in full.module] == [TensorDictModule, ContextStep, ForesightStep]
    tpe = full.module[0]
    assert tpe.module is policy.fae.tactile and tpe.in_keys == [Keys.TACTILE_WINDOW] and tpe.out_keys == [Keys.TACTILE_TOKENS]
    assert full.module[2].in_keys == [Keys.CONTEXT, Keys.PROPRIO, Keys.TACTILE_TOKENS, Keys.NOISE]
    assert set(full.out_keys) == {Keys.TACTILE_TOKENS, Keys.CONTEXT, Keys.CHUNK_STATE, Keys.LATENTS, Keys.CHUNK}
    refine = policy.pipelines["refine"]
    assert [type(m) for m in refine.module] == [TensorDictModule, RefinementStep]
    assert set(refine.out_keys) == {Keys.TACTILE_TOKENS, Keys.LATENTS, Keys.CHUNK}


def test_full_pass_equals_the_tensor_level_refinement_operator_at_offset_0(policy):
    td = _inputs(policy)
    with torch.no_grad():
        out = policy.full_pass(td.clone())
        state = policy.normalize_state(td[Keys.PROPRIO])
        latents, chunk = refine_chunk(policy.fae, policy.encode_context(td), state, td[Keys.TACTILE_WINDOW], None,
                                      offsets_tensor(0, 2), td[Keys.NOISE], policy.cfg.flow_steps)
    assert torch.equal(out[Keys.LATENTS], latents)
    assert torch.equal(out[Keys.CHUNK], policy.denormalize_actions(chunk, td[Keys.PROPRIO]))


def test_intermediate_keys_stay_out_of_the_callers_tensordict(policy):
    td, one = _inputs(policy), _inputs(policy)[0]
    with torch.no_grad():
        policy.refine(policy.full_pass(td), 4)
        policy.refine(policy.full_pass(one), 4)  # unbatched
    for out in (td, one):
        keys = set(out.keys(True))
        assert Keys.TACTILE_TOKENS not in keys and Keys.OFFSET not in keys
        assert {Keys.CONTEXT, Keys.CHUNK_STATE, Keys.NOISE, Keys.LATENTS, Keys.CHUNK} <= keys


def test_steps_taken_out_with_other_keys_compose_into_a_users_sequence(policy):
    """Each piece runs in a user's own TensorDictSequential, on keys of the user's choosing."""
    operator = policy.refinement_operator()
    mine = TensorDictSequential(
        tactile_step(policy.fae, in_key=("obs", "touch"), out_key="touch_tokens"),
        ContextStep(policy.backbone, policy.cfg.views, images=("obs", "cams"), task_id="task"),
        ForesightStep(operator, policy, proprio=("obs", "joints"), tactile="touch_tokens", noise="eps",
                      latents="z", chunk="plan"),
        RefinementStep(operator, policy, tactile="touch_tokens", noise="eps", latents="z", offset="o", chunk="plan"),
    )
    td = _inputs(policy)
    theirs = td.empty()
    theirs["obs", "touch"] = td[Keys.TACTILE_WINDOW]
    theirs["obs", "cams"] = td[Keys.IMAGES]
    theirs["obs", "joints"], theirs["task"], theirs["eps"] = td[Keys.PROPRIO], td[Keys.TASK_ID], td[Keys.NOISE]
    theirs["o"] = torch.tensor([4, 8])
    with torch.no_grad():
        mine(theirs)
        ours = policy.refine(policy.full_pass(td.exclude(Keys.INSTRUCTION)), torch.tensor([4, 8]))
    assert torch.equal(theirs["plan"], ours[Keys.CHUNK]) and torch.equal(theirs["z"], ours[Keys.LATENTS])


def test_the_steps_add_no_state_dict_keys_and_follow_a_copy(policy):
    keys = set(policy.state_dict())
    assert keys == set(ReTouchPolicy(policy.cfg).state_dict())
    assert all(k.startswith(("backbone.", "fae.", "hae.", "projector.", "action_", "proprio_")) for k in keys)
    twin = copy.deepcopy(policy)
    with torch.no_grad():
        for p in twin.fae.parameters():
            p.add_(0.1)
        td = _inputs(policy)
        assert not torch.equal(twin.full_pass(td.clone())[Keys.CHUNK], policy.full_pass(td.clone())[Keys.CHUNK])
        assert twin.steps["foresight"].operator.fae is twin.fae and twin.steps["foresight"].norm is twin


def test_a_torchrl_vla_tensordict_is_fed_directly_after_set_keys(policy):
    from retouch_rl.vla_keys import to_torchrl_vla

    td = _inputs(policy)
    vla = to_torchrl_vla(td.clone())  # ("observation", "state"), ("observation", "image", view), ...
    assert ("observation", "state") in vla.keys(True) and Keys.PROPRIO not in vla.keys()
    twin = copy.deepcopy(policy).use_torchrl_vla_keys()
    assert ("observation", "image", "wrist") in twin.in_keys and ("observation", "state") in twin.in_keys
    with torch.no_grad():
        theirs = twin.refine(twin.full_pass(vla), 8)
        ours = policy.refine(policy.full_pass(td), 8)
    assert torch.equal(theirs[Keys.CHUNK], ours[Keys.CHUNK])
    with pytest.raises(ValueError, match=r"^set_keys: unknown inputs \['state'\]"):
        twin.set_keys(state=("observation", "state"))


def test_full_pass_and_refine_run_through_their_steps(policy):
    calls = []
    hooks = [policy.steps[name].register_forward_hook(lambda m, i, o, name=name: calls.append(name))
             for name in ("tactile", "context", "foresight", "refine", "one_shot")]
    try:
        with torch.no_grad():
            td = policy.full_pass(_inputs(policy))
            policy.refine(td, 4)
            policy.refine(td, 8, update_latents=False)
    finally:
        for h in hooks:
            h.remove()
    assert calls == ["tactile", "context", "foresight", "tactile", "refine", "tactile", "one_shot"]
