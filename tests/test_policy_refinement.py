"""The refinement operator [SPEC 5]: carried latent prefix, cached prefix, FAE-only calls."""
import pytest
import torch

from retouch_rl.modules.configuration import PolicyConfig
from retouch_rl.modules.flow_matching import euler_sample
from retouch_rl.modules.policy import ReTouchPolicy, example_inputs
from retouch_rl.modules.refinement import build_queries, carried_prefix_length, offsets_tensor
from retouch_rl.schema import HORIZON, STATE_DIM, Keys


@pytest.fixture(scope="module")
def policy():
    torch.manual_seed(0)
    return ReTouchPolicy(PolicyConfig.preset("tiny")).eval()


def _chunk_start(policy, seed=0, batch=2):
    td = example_inputs(policy.cfg, batch=batch, seed=seed)
    with torch.no_grad():
        return policy.full_pass(td, generator=torch.Generator().manual_seed(seed))


def test_carried_prefix_is_5_10_15_tokens_at_offsets_4_8_12():
    assert carried_prefix_length(torch.tensor([0, 4, 8, 12, 15])).tolist() == [0, 5, 10, 15, 15]


def test_queries_at_offset_0_are_the_learned_queries():
    q, z = torch.randn(20, 8), torch.randn(3, 20, 8)
    assert torch.equal(build_queries(q, z, offsets_tensor(0, 3)), q.expand(3, -1, -1))


def test_prefix_carry_at_offset_8_holds_the_previous_latents_detached():
    q = torch.randn(20, 8, requires_grad=True)
    z = torch.randn(2, 20, 8, requires_grad=True)
    qt = build_queries(q, z, offsets_tensor(8, 2))
    assert torch.equal(qt[:, :10], z[:, :10].detach())
    assert torch.equal(qt[:, 10:], q[10:].expand(2, -1, -1).detach())
    qt.sum().backward()
    assert z.grad is None  # sg(Z_prev): no gradient into the carried latents
    assert torch.equal(q.grad[:10], torch.zeros(10, 8)) and torch.equal(q.grad[10:], torch.full((10, 8), 2.0))


def test_refine_uses_the_carried_prefix_at_offset_8(policy):
    td = _chunk_start(policy)
    z_prev = td[Keys.LATENTS].clone()
    state = policy.normalize_state(td[Keys.CHUNK_STATE])
    slots = build_queries(policy.fae.queries, z_prev, offsets_tensor(8, 2))
    with torch.no_grad():
        expected, _ = policy.fae.encode_prefix(td[Keys.CONTEXT], policy.fae.prefix_tokens(state, td[Keys.TACTILE_WINDOW], slots))
        out = policy.refine(td.clone(), 8)
    torch.testing.assert_close(out[Keys.LATENTS], expected, rtol=0, atol=0)
    assert not torch.allclose(out[Keys.LATENTS], z_prev)


def test_refining_with_the_cached_prefix_equals_recomputing_everything(policy):
    td = _chunk_start(policy, seed=1)
    td[Keys.TACTILE_WINDOW] = td[Keys.TACTILE_WINDOW].flip(1)  # a newer window
    fae, ctx = policy.fae, td[Keys.CONTEXT]
    state = policy.normalize_state(td[Keys.CHUNK_STATE])
    slots = build_queries(fae.queries, td[Keys.LATENTS], offsets_tensor(4, 2))
    with torch.no_grad():
        cached = policy.refine(td.clone(), 4)[Keys.CHUNK]
        full = euler_sample(
            lambda x, t: fae(ctx, state, td[Keys.TACTILE_WINDOW], slots, x, t).velocity,
            td[Keys.NOISE], policy.cfg.flow_steps,
        )
    torch.testing.assert_close(cached, policy.denormalize_actions(full, td[Keys.CHUNK_STATE]), rtol=0, atol=1e-5)


def test_refine_reuses_the_chunk_noise_and_never_runs_the_backbone(policy):
    td = _chunk_start(policy, seed=2)
    calls = []
    encode = policy.backbone.encode
    policy.backbone.encode = lambda *a, **k: calls.append(1) or encode(*a, **k)
    try:
        noise = td[Keys.NOISE].clone()
        with torch.no_grad():
            a = policy.refine(td.clone(), 12)[Keys.CHUNK]
            b = policy.refine(td.clone(), 12)[Keys.CHUNK]
    finally:
        del policy.backbone.encode
    assert calls == []
    assert torch.equal(td[Keys.NOISE], noise) and torch.equal(a, b)


def test_fixed_latents_keep_the_offset_0_latents_but_regenerate_actions(policy):
    td = _chunk_start(policy, seed=3)
    z0, chunk0 = td[Keys.LATENTS].clone(), td[Keys.CHUNK].clone()
    td[Keys.TACTILE_WINDOW] = td[Keys.TACTILE_WINDOW] * 3
    with torch.no_grad():
        out = policy.refine(td.clone(), 8, update_latents=False)
    assert torch.equal(out[Keys.LATENTS], z0)
    assert not torch.allclose(out[Keys.CHUNK], chunk0)


def test_refine_accepts_one_offset_per_env_and_unbatched_tds(policy):
    td = _chunk_start(policy, seed=4)
    with torch.no_grad():
        both = policy.refine(td.clone(), torch.tensor([4, 12]))[Keys.CHUNK]
        first = policy.refine(td[0:1].clone(), 4)[Keys.CHUNK]
        single = policy.refine(td[1].clone(), 12)[Keys.CHUNK]
        unbatched = policy.full_pass(example_inputs(policy.cfg, batch=1, seed=5)[0])
    torch.testing.assert_close(both[0:1], first, rtol=0, atol=1e-5)
    torch.testing.assert_close(both[1], single, rtol=0, atol=1e-5)
    assert single.shape == (HORIZON, STATE_DIM)
    assert unbatched[Keys.CHUNK].shape == (HORIZON, STATE_DIM) and unbatched[Keys.LATENTS].shape == (20, 32)


def test_refine_names_the_missing_state_and_bad_offsets(policy):
    td = example_inputs(policy.cfg, batch=1)
    with pytest.raises(ValueError, match="full_pass first"):
        policy.refine(td, 4)
    with pytest.raises(ValueError, match="offset"):
        policy.refine(_chunk_start(policy, batch=1), 16)


def test_refinement_operator_module_matches_policy_refine(policy):
    td = _chunk_start(policy, seed=6)
    operator = policy.refinement_operator()
    state = policy.normalize_state(td[Keys.CHUNK_STATE])
    with torch.no_grad():
        latents, chunk = operator(td[Keys.CONTEXT], state, td[Keys.TACTILE_WINDOW], td[Keys.LATENTS], 8, td[Keys.NOISE])
        out = policy.refine(td.clone(), 8)
    assert torch.equal(out[Keys.LATENTS], latents)
    assert torch.equal(out[Keys.CHUNK], policy.denormalize_actions(chunk, td[Keys.CHUNK_STATE]))


def test_the_unvalidated_fast_path_gives_the_same_bits_and_skips_only_the_checks(policy):
    start = example_inputs(policy.cfg, batch=2, seed=3)
    checked, fast = start.clone(), start.clone()
    with torch.inference_mode():
        policy.full_pass(checked, generator=torch.Generator().manual_seed(3))
        policy.full_pass(fast, generator=torch.Generator().manual_seed(3), validate=False)
        for offset in (4, 8, 12):
            policy.refine(checked, offset)
            policy.refine(fast, offset, validate=False)
        assert all(torch.equal(checked[k], fast[k]) for k in (Keys.CHUNK, Keys.LATENTS, Keys.NOISE))
        assert (checked[Keys.CONTEXT] == fast[Keys.CONTEXT]).all()
        fast[Keys.TACTILE_WINDOW][0, 0, 0, 0, 0] = float("nan")
        with pytest.raises(ValueError, match="tactile_window.*non-finite"):
            policy.refine(fast, 4)
        policy.refine(fast, 4, validate=False)  # the caller vouches for its inputs: no check runs

