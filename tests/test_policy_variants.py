"""Every variant of SPEC 9 builds, runs a training step and samples a chunk; carried state has fixed shapes."""
import pytest
import torch

from retouch_rl.modules.configuration import VARIANTS, PolicyConfig
from retouch_rl.modules.policy import ReTouchPolicy, example_inputs
from retouch_rl.objectives.policy_loss import ReTouchLoss
from retouch_rl.schema import HORIZON, STATE_DIM, Keys

EXPECTED_LOSSES = {"loss_act_hid", "loss_act_fore", "loss_align", "loss_update"}


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_variant_trains_a_step_and_samples_a_chunk(variant):
    torch.manual_seed(0)
    cfg = PolicyConfig.preset("tiny", variant=variant)
    policy = ReTouchPolicy(cfg)
    loss_fn = ReTouchLoss(policy, seed=0)
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-3)
    batch = example_inputs(cfg, batch=3, seed=0)
    losses = loss_fn(batch)
    assert EXPECTED_LOSSES <= set(losses.keys())
    total = sum(v for k, v in losses.items() if k.startswith("loss_"))
    assert torch.isfinite(total)
    before = [p.detach().clone() for p in policy.parameters()]
    opt.zero_grad()
    total.backward()
    trainable = [p for p in policy.parameters() if p.requires_grad]
    assert all(p.grad is not None for p in trainable), "every trainable parameter gets a gradient"
    opt.step()
    assert any(not torch.equal(a, p) for a, p in zip(before, policy.parameters()))
    with torch.no_grad():
        td = policy.full_pass(example_inputs(cfg, batch=2, seed=1))
        td = policy.refine(td, 4)
    assert td[Keys.CHUNK].shape == (2, HORIZON, STATE_DIM) and torch.isfinite(td[Keys.CHUNK]).all()
    spec = policy.state_spec((2,))
    assert spec.is_in(td.select(*spec.keys(True, True)))


def test_variant_switches_change_the_losses():
    batch = example_inputs(PolicyConfig.preset("tiny"), batch=2)
    out = {v: ReTouchLoss(ReTouchPolicy(PolicyConfig.preset("tiny", variant=v)))(batch) for v in ("full", "pi0", "tactile_vla")}
    assert out["full"]["loss_align"] > 0 and out["full"]["loss_update"] > 0
    assert out["pi0"]["loss_align"] == 0 and out["pi0"]["loss_update"] == 0 and out["pi0"]["loss_act_hid"] == 0
    assert out["tactile_vla"]["loss_aux_force"] > 0


def test_pi0_ignores_touch_and_pi0_tactile_reads_it():
    cfg = PolicyConfig.preset("tiny", variant="pi0")
    for variant, sees_touch in (("pi0", False), ("pi0_tactile", True)):
        torch.manual_seed(0)
        policy = ReTouchPolicy(PolicyConfig.preset("tiny", variant=variant)).eval()
        td = example_inputs(cfg, batch=1, seed=3)
        td[Keys.NOISE] = torch.randn(1, HORIZON, STATE_DIM)
        with torch.no_grad():
            a = policy.full_pass(td.clone())[Keys.CHUNK]
            b = policy.full_pass(td.clone().set(Keys.TACTILE_WINDOW, td[Keys.TACTILE_WINDOW] * 4))[Keys.CHUNK]
        assert torch.equal(a, b) != sees_touch


def test_tactile_vla_force_queries_never_condition_actions():
    torch.manual_seed(0)
    policy = ReTouchPolicy(PolicyConfig.preset("tiny", variant="tactile_vla")).eval()
    td = example_inputs(policy.cfg, batch=2, seed=4)
    ctx = policy.encode_context(td)
    state, window = policy.normalize_state(td[Keys.PROPRIO]), td[Keys.TACTILE_WINDOW]
    x, t = torch.randn(2, HORIZON, STATE_DIM), torch.rand(2)
    with torch.no_grad():
        a = policy.fae(ctx, state, window, None, x, t, with_aux=True)
        policy.fae.aux_queries.add_(torch.randn_like(policy.fae.aux_queries))
        b = policy.fae(ctx, state, window, None, x, t, with_aux=True)
    torch.testing.assert_close(a.velocity, b.velocity, rtol=0, atol=0)
    assert not torch.allclose(a.aux, b.aux)


def test_loss_respects_the_action_padding_mask():
    torch.manual_seed(0)
    policy = ReTouchPolicy(PolicyConfig.preset("tiny"))
    batch = example_inputs(policy.cfg, batch=2)
    batch[Keys.ACTION_MASK][:, 8:] = False
    a = ReTouchLoss(policy, seed=1)(batch)
    padded = batch.clone()
    padded[Keys.ACTION_CHUNK][:, 8:] = 1e3  # garbage past the episode end
    b = ReTouchLoss(policy, seed=1)(padded)
    for key in ("loss_act_fore", "loss_act_hid", "loss_update"):
        torch.testing.assert_close(a[key], b[key])


def test_loss_is_seeded():
    policy = ReTouchPolicy(PolicyConfig.preset("tiny"))
    batch = example_inputs(policy.cfg, batch=2)
    a, b = ReTouchLoss(policy, seed=7)(batch), ReTouchLoss(policy, seed=7)(batch)
    assert all(torch.equal(a[k], b[k]) for k in a.keys())


def test_state_noise_perturbs_the_state_input_in_training_only():
    torch.manual_seed(0)
    policy = ReTouchPolicy(PolicyConfig.preset("tiny"))
    batch = example_inputs(policy.cfg, batch=2)
    clean, noisy = ReTouchLoss(policy, seed=7), ReTouchLoss(policy, seed=7, state_noise=0.5)
    policy.eval()  # evaluation: the noise is off, the losses are the clean ones
    a, b = clean(batch), noisy(batch)
    assert all(torch.equal(a[k], b[k]) for k in a.keys())
    policy.train()
    a, b = clean(batch), noisy(batch)
    assert not torch.equal(a["loss_act_fore"], b["loss_act_fore"])
    with pytest.raises(ValueError, match="state_noise"):
        ReTouchLoss(policy, state_noise=-1.0)


def test_state_primer_holds_the_carried_state():
    from torchrl.envs import TensorDictPrimer

    policy = ReTouchPolicy(PolicyConfig.preset("tiny"))
    primer = policy.make_tensordict_primer()
    assert isinstance(primer, TensorDictPrimer)
    keys = set(policy.state_spec().keys(True, True))
    assert {Keys.CHUNK_STATE, Keys.NOISE, Keys.LATENTS, Keys.CHUNK, (*Keys.CONTEXT, "k")} <= keys


def test_bad_inputs_name_the_field():
    policy = ReTouchPolicy(PolicyConfig.preset("tiny"))
    td = example_inputs(policy.cfg, batch=1)
    with pytest.raises(ValueError, match="tactile_window"):
        policy.full_pass(td.clone().set(Keys.TACTILE_WINDOW, torch.zeros(1, 9, 5, 120, 3)))
    with pytest.raises(ValueError, match="proprio"):
        policy.full_pass(td.clone().set(Keys.PROPRIO, torch.zeros(1, 17)))
    with pytest.raises(ValueError, match="images"):
        policy.full_pass(td.clone().exclude((Keys.IMAGES, "front")))
    with pytest.raises(ValueError, match="variant"):
        PolicyConfig.preset("tiny", variant="pi05")


def test_training_steps_reduce_the_loss_on_a_fixed_batch():
    torch.manual_seed(0)
    policy = ReTouchPolicy(PolicyConfig.preset("tiny"))
    batch = example_inputs(policy.cfg, batch=4, seed=0)
    opt = torch.optim.AdamW(policy.parameters(), lr=3e-3)

    def total(seed):
        losses = ReTouchLoss(policy, seed=seed)(batch)  # fixed noise/times/offsets
        return sum(v for k, v in losses.items() if k.startswith("loss_"))

    with torch.no_grad():
        start = total(0).item()
    for _ in range(40):
        opt.zero_grad()
        total(0).backward()
        opt.step()
    with torch.no_grad():
        assert total(0).item() < 0.5 * start


def test_fixed_latents_variant_never_rewrites_the_latents():
    torch.manual_seed(0)
    policy = ReTouchPolicy(PolicyConfig.preset("tiny", variant="fixed_latents")).eval()
    with torch.no_grad():
        td = policy.full_pass(example_inputs(policy.cfg, batch=2, seed=5))
        z0 = td[Keys.LATENTS].clone()
        td[Keys.TACTILE_WINDOW] = td[Keys.TACTILE_WINDOW] * 2
        for offset in (4, 8, 12):
            td = policy.refine(td, offset)
    assert torch.equal(td[Keys.LATENTS], z0)
