"""The directional mask [SPEC 3]: foresight latents are formed before, and independent of, the actions."""
import torch

from retouch_rl.modules.attention_mask import block_flags, block_mask
from retouch_rl.modules.configuration import PolicyConfig
from retouch_rl.modules.policy import ReTouchPolicy, example_inputs
from retouch_rl.schema import HORIZON, STATE_DIM, Keys


def _setup(seed=0):
    torch.manual_seed(seed)
    policy = ReTouchPolicy(PolicyConfig.preset("tiny")).eval()
    td = example_inputs(policy.cfg, batch=2, seed=seed)
    state = policy.normalize_state(td[Keys.PROPRIO])
    context = policy.encode_context(td)
    queries = policy.fae.queries.expand(2, -1, -1)
    return policy, td, context, state, queries


def test_block_mask_lets_a_block_see_itself_and_earlier_blocks_only():
    flags = block_flags((2, True), (1, True), (2, True))  # blocks A A | B | C C
    mask = block_mask(flags)
    expected = torch.tensor(
        [[1, 1, 0, 0, 0], [1, 1, 0, 0, 0], [1, 1, 1, 0, 0], [1, 1, 1, 1, 1], [1, 1, 1, 1, 1]], dtype=torch.bool
    )
    assert torch.equal(mask, expected)


def test_block_mask_removes_padded_keys():
    mask = block_mask(torch.zeros(2, 3, dtype=torch.long), torch.tensor([[True, True, False], [True, True, True]]))
    assert mask.shape == (2, 3, 3)
    assert not mask[0, :, 2].any() and mask[1].all()


def test_latents_ignore_action_tokens_noise_and_flow_time():
    policy, td, context, state, queries = _setup()
    window = td[Keys.TACTILE_WINDOW]
    x1, x2 = torch.randn(2, HORIZON, STATE_DIM), 5 * torch.randn(2, HORIZON, STATE_DIM)
    with torch.no_grad():
        a = policy.fae(context, state, window, queries, x1, torch.tensor([0.9, 0.2]))
        b = policy.fae(context, state, window, queries, x2, torch.tensor([0.05, 0.7]))
    assert not torch.allclose(a.velocity, b.velocity)
    torch.testing.assert_close(a.latents, b.latents, rtol=0, atol=0)


def test_latents_from_the_prefix_pass_equal_those_of_the_joint_pass():
    policy, td, context, state, queries = _setup(1)
    window = td[Keys.TACTILE_WINDOW]
    with torch.no_grad():
        joint = policy.fae(context, state, window, queries, torch.randn(2, HORIZON, STATE_DIM), torch.rand(2))
        prefix, _ = policy.fae.encode_prefix(context, policy.fae.prefix_tokens(state, window, queries))
    torch.testing.assert_close(prefix, joint.latents, rtol=0, atol=1e-6)


def test_full_pass_latents_do_not_depend_on_the_chunk_noise():
    policy, td, *_ = _setup(2)
    with torch.no_grad():
        a = policy.full_pass(td.clone().set(Keys.NOISE, torch.randn(2, HORIZON, STATE_DIM)))
        b = policy.full_pass(td.clone().set(Keys.NOISE, torch.randn(2, HORIZON, STATE_DIM)))
    torch.testing.assert_close(a[Keys.LATENTS], b[Keys.LATENTS], rtol=0, atol=0)
    assert not torch.allclose(a[Keys.CHUNK], b[Keys.CHUNK])


def test_changing_a_foresight_query_changes_the_actions():
    policy, td, *_ = _setup(3)
    td[Keys.NOISE] = torch.randn(2, HORIZON, STATE_DIM)
    with torch.no_grad():
        before = policy.full_pass(td.clone())[Keys.CHUNK]
        policy.fae.queries[7] += torch.randn(policy.cfg.expert_dim)  # not a constant: LayerNorm removes those
        after = policy.full_pass(td.clone())[Keys.CHUNK]
    assert (before - after).abs().max() > 1e-4
