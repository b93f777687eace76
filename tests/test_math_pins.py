"""Tests that pin SPEC's equations to a direct computation written out here with torch ops.

Each test restates one equation on the modules' parameters and sub-modules (tiny sizes, CPU) and
compares it with what the public entry points return: ``ReTouchLoss``, ``ReTouchPolicy.full_pass``
and ``refine``, ``TactilePatchEncoder.frame_tokens``. None of them reuses the package's own helpers
(``interpolate``, ``build_queries``, ``cosine_distance``, ``patch_statistics``, ...), so an error in
a helper cannot cancel out. Where a test could pass by accident (the input not exercising the
term), it also checks that the equation with the error differs from the correct one.

The error each test catches, planted in a scratch copy of the package:

- stop-gradient missing on the HAE alignment targets: ``test_alignment_targets_are_stop_gradient_hae_states``
- ``L_update`` supervised over the whole chunk, not ``[o:16]``: ``test_update_loss_supervises_the_suffix_o_to_16``
- ``L_update`` reads the offset-0 window, not ``T_{t+o}``: ``test_update_loss_reads_the_window_at_t_plus_o``
- ``L_update`` without the carried latent prefix: ``test_update_loss_carries_the_offset_0_latent_prefix``
- the HAE gets other noise than the FAE: ``test_hae_and_fae_share_one_x_t_and_t``
- ``lambda_align`` not applied: ``test_alignment_loss_is_lambda_times_cosine_distance``
- ``log(a + eps)`` dropped from patch pooling: ``test_patch_pooling_adds_log_area_to_the_score``
- SiLU dropped from ``g``: ``test_patch_pooling_score_is_g_of_silu_h``
- refine reads the current proprio, not the chunk-start state: ``test_refine_conditions_on_the_chunk_start_state``
- refine draws fresh noise instead of the chunk's: ``test_refine_integrates_from_the_chunk_noise``
- the Euler time grid ascends instead of descending: ``test_euler_steps_run_from_t_1_down_to_0``

Several errors also fail other tests here (a wrong ``L_update`` input fails all three ``L_update``
tests, a wrong Euler grid the refine tests too); the test named is the one written for it.

The Euler test integrates the FAE's own velocity, which depends on ``t``: a constant velocity
gives the same sum on either grid.
"""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from retouch_rl.modules.configuration import PolicyConfig
from retouch_rl.modules.policy import ReTouchPolicy, example_inputs
from retouch_rl.modules.tactile_encoder import TactilePatchEncoder, TPEConfig
from retouch_rl.objectives.policy_loss import ReTouchLoss
from retouch_rl.schema import HORIZON, STATE_DIM, Keys

OFFSETS = (4, 8, 12)  # SPEC 5: the refinement offsets L_update samples from
SEGMENT = 4  # SPEC 2: the future is encoded in 4-step segments
BATCH = 4


# --- accessors: the few places that reach into the modules' structure ------------------------------
def expert_pass(expert, context, state, window, slots, x_t, t):
    """One expert's training pass over all its tokens -> ``(velocity (B, 16, 18), latents (B, S, D))``."""
    out = expert(context, state, window, slots, x_t, t)
    return out.velocity, out.latents


def foresight_queries(expert) -> torch.Tensor:
    """The FAE's learnable Tactile Foresight Queries ``Q_fore`` ``(S, D)``."""
    return expert.queries


def future_tokens(expert, future: torch.Tensor) -> torch.Tensor:
    """The HAE's 20 future-tactile tokens of the ground-truth future ``(B, 16, F, N, 3)``."""
    return expert.tactile.future_tokens(future)


def pooling_parts(enc: TactilePatchEncoder) -> dict:
    """The TPE's descriptor MLP, identity embeddings, ``g``, LayerNorm and gating constants."""
    return {
        "mlp": enc.descriptor_mlp, "finger": enc.finger_embedding, "patch": enc.patch_embedding,
        "g": enc.pool_score, "norm": enc.norm, "masks": enc.layout.patch_masks(),
        "theta": enc.cfg.theta_c, "gamma": enc.cfg.gamma_c, "eps": enc.cfg.eps,
    }


def loss_draws(seed: int, batch: int):
    """What ``ReTouchLoss(seed=seed)`` draws, in order: ``eps`` ``(B, 16, 18)``, then
    ``t = 0.001 + 0.999 Beta(1.5, 1)`` ``(B,)`` (inverse CDF ``u ** (1/1.5)``), then the offset index ``(B,)``."""
    g = torch.Generator().manual_seed(seed)
    eps = torch.randn(batch, HORIZON, STATE_DIM, generator=g)
    t = 0.001 + 0.999 * torch.rand(batch, generator=g) ** (1.0 / 1.5)
    pick = torch.randint(0, len(OFFSETS), (batch,), generator=g)
    return eps, t, pick


# --- the equations, written out -------------------------------------------------------------------
def cos_distance(pred, target, weight=None):
    """Mean ``1 - cos`` over tokens, optionally over the tokens where ``weight`` is True."""
    d = 1.0 - (pred * target).sum(-1) / (pred.norm(dim=-1) * target.norm(dim=-1))
    if weight is None:
        return d.mean()
    return (d * weight).sum() / weight.sum()


def masked_mse(v, u, steps):
    """MSE of ``v - u`` ``(B, 16, 18)`` over the steps where ``steps`` ``(B, 16)`` is True."""
    m = steps[..., None].float().expand_as(v)
    return ((v - u) ** 2 * m).sum() / m.sum()


@pytest.fixture(scope="module")
def policy():
    torch.manual_seed(0)
    return ReTouchPolicy(PolicyConfig.preset("tiny")).eval()


class Direct:
    """SPEC 4-5's training quantities for one batch, computed here from the experts."""

    def __init__(self, policy: ReTouchPolicy, td, seed: int) -> None:
        p = self.policy = policy
        self.eps, self.t, self.pick = loss_draws(seed, BATCH)
        self.a = (td[Keys.ACTION_CHUNK] - p.action_mean) / p.action_std
        self.s = (td[Keys.PROPRIO] - p.proprio_mean) / p.proprio_std
        tt = self.t[:, None, None]
        self.x_t, self.u = tt * self.eps + (1 - tt) * self.a, self.eps - self.a
        self.td, self.ctx = td, p.encode_context(td)
        self.q = foresight_queries(p.fae).expand(BATCH, -1, -1)
        window, hind = td[Keys.TACTILE_WINDOW], future_tokens(p.hae, td[Keys.FUTURE_TACTILE])
        self.v_fore, self.z_fore = expert_pass(p.fae, self.ctx, self.s, window, self.q, self.x_t, self.t)
        self.v_hind, z_hind = expert_pass(p.hae, self.ctx, self.s, window, hind, self.x_t, self.t)  # same (x_t, t)
        self.z_hind = z_hind.detach()

    def align(self) -> torch.Tensor:
        """``lambda_align * mean(1 - cos(proj(Z_fore), sg(Z_hid)))``."""
        return self.policy.cfg.lambda_align * cos_distance(self.policy.projector(self.z_fore), self.z_hind)

    def update(self, suffix_only=True, window_at_offset=True, carry_prefix=True) -> torch.Tensor:
        """``L_update`` at the drawn offset ``o``: the FAE on ``T_{t+o}`` with
        ``Q~ = M sg(Z_0) + (1 - M) Q_fore`` (``M``: the first ``o / 4 * F`` slots), flow matching on
        ``[o:16]`` plus ``lambda_align`` x alignment of the slots not carried."""
        p, td = self.policy, self.td
        o = torch.tensor(OFFSETS)[self.pick]
        rows = torch.arange(BATCH)
        window = td[Keys.OFFSET_TACTILE_WINDOWS][rows, self.pick] if window_at_offset else td[Keys.TACTILE_WINDOW]
        carried = o // SEGMENT * p.layout.num_fingers if carry_prefix else torch.zeros_like(o)
        m = torch.arange(self.q.shape[1])[None] < carried[:, None]  # (B, S)
        slots = torch.where(m[..., None], self.z_fore.detach(), self.q)
        v, z = expert_pass(p.fae, self.ctx, self.s, window, slots, self.x_t, self.t)
        steps = torch.arange(HORIZON)[None] >= (o[:, None] if suffix_only else 0)  # (B, 16): [o:16]
        align = cos_distance(p.projector(z), self.z_hind, (~m).float())
        return masked_mse(v, self.u, steps) + p.cfg.lambda_align * align


def _losses(policy, seed: int, contact_onset: bool = False):
    """A batch and ``ReTouchLoss(seed=seed)`` on it. ``contact_onset``: no touch in the chunk-start
    window, touch in every later one, so ``T_t`` and ``T_{t+o}`` are far apart."""
    td = example_inputs(policy.cfg, batch=BATCH, seed=seed)
    if contact_onset:
        td[Keys.TACTILE_WINDOW] = torch.zeros_like(td[Keys.TACTILE_WINDOW])
        td[Keys.OFFSET_TACTILE_WINDOWS] = td[Keys.OFFSET_TACTILE_WINDOWS] * 2
    return td, ReTouchLoss(policy, seed=seed)(td)


def _differs(a, b, by=1e-3) -> bool:
    return (a - b).abs().max().item() > by


# --- SPEC 3-5: the training objective -------------------------------------------------------------
def test_alignment_targets_are_stop_gradient_hae_states(policy):
    _, out = _losses(policy, seed=0)
    hae = [q for q in policy.hae.parameters() if q.requires_grad]
    from_align = torch.autograd.grad(out["loss_align"] + out["loss_update"], hae, allow_unused=True)
    assert all(g is None or not g.any() for g in from_align), "alignment trained the HAE: sg(Z_hid) missing"
    # The HAE is in the graph at all: its own flow-matching loss reaches it.
    from_act = torch.autograd.grad(out["loss_act_hid"], hae, allow_unused=True)
    assert any(g is not None and g.any() for g in from_act)


def test_hae_and_fae_share_one_x_t_and_t(policy):
    with torch.no_grad():
        td, out = _losses(policy, seed=1)
        d = Direct(policy, td, seed=1)
    torch.testing.assert_close(out["loss_act_fore"], ((d.v_fore - d.u) ** 2).mean(), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(out["loss_act_hid"], ((d.v_hind - d.u) ** 2).mean(), rtol=1e-5, atol=1e-6)


def test_alignment_loss_is_lambda_times_cosine_distance(policy):
    with torch.no_grad():
        td, out = _losses(policy, seed=2)
        d = Direct(policy, td, seed=2)
    assert policy.cfg.lambda_align != 1.0
    torch.testing.assert_close(out["loss_align"], d.align(), rtol=1e-5, atol=1e-6)


def test_update_loss_supervises_the_suffix_o_to_16(policy):
    with torch.no_grad():
        td, out = _losses(policy, seed=3)
        d = Direct(policy, td, seed=3)
        want = d.update()
        assert _differs(want, d.update(suffix_only=False))
    torch.testing.assert_close(out["loss_update"], want, rtol=1e-5, atol=1e-6)


def test_update_loss_reads_the_window_at_t_plus_o(policy):
    with torch.no_grad():
        td, out = _losses(policy, seed=4, contact_onset=True)
        d = Direct(policy, td, seed=4)
        want = d.update()
        assert _differs(want, d.update(window_at_offset=False))
    torch.testing.assert_close(out["loss_update"], want, rtol=1e-5, atol=1e-6)


def test_update_loss_carries_the_offset_0_latent_prefix(policy):
    with torch.no_grad():
        td, out = _losses(policy, seed=5)
        d = Direct(policy, td, seed=5)
        want = d.update()
        assert _differs(want, d.update(carry_prefix=False))
    torch.testing.assert_close(out["loss_update"], want, rtol=1e-5, atol=1e-6)


# --- SPEC 2: patch pooling -------------------------------------------------------------------------
def _encoder(seed: int) -> TactilePatchEncoder:
    torch.manual_seed(seed)
    return TactilePatchEncoder(TPEConfig.preset("tiny")).eval()


def _direct_pool(enc, f, score):
    """``z = LN(sum_p softmax_p(e) h_p)`` with ``e = score(h) + log(a + eps)``, from forces ``(B, F, N, 3)``.

    The descriptor ``u_p`` (gated mean force, max |f|, area, strength) and ``h_p = MLP(u_p) + finger +
    patch`` are written out here; ``score`` is the ``g(...)`` part, ``(B, F, P, D) -> (B, F, P)``.
    """
    c = pooling_parts(enc)
    m = c["masks"].float()[None]  # (1, F, P, N)
    norm = f.norm(dim=-1)[:, :, None]  # (B, F, 1, N)
    w = torch.sigmoid((norm - c["theta"]) / c["gamma"]) * m
    W = w.sum(-1)  # (B, F, P)
    mean = (w[..., None] * f[:, :, None]).sum(-2) / W.clamp_min(c["eps"])[..., None]
    inside = m.bool()
    max_abs = torch.where(inside[..., None], f.abs()[:, :, None], 0.0).amax(-2)
    area = W / m.sum(-1)
    strength = torch.where(inside, norm, 0.0).amax(-1)
    u = torch.cat([mean, max_abs, area[..., None], strength[..., None]], -1)  # (B, F, P, 8)
    h = c["mlp"](u) + c["finger"][:, None] + c["patch"]
    alpha = torch.softmax(score(h) + torch.log(area + c["eps"]), dim=-1)
    return c["norm"]((alpha[..., None] * h).sum(-2)), area


def test_patch_pooling_adds_log_area_to_the_score():
    # With g = 0 the pooling weights are the areas themselves: alpha_p = (a_p + eps) / sum (a + eps).
    enc = _encoder(0)
    c = pooling_parts(enc)
    with torch.no_grad():
        c["g"].weight.zero_()
        c["g"].bias.zero_()
        f = torch.zeros(2, *enc.frame_shape)
        masks = c["masks"]
        f[:, 0, masks[0, 0]] = torch.tensor([0.5, 0.0, 3.0])  # the thumb presses on its first patch only
        f[:, 2, masks[2, 1]] = torch.tensor([0.0, -1.0, 2.0])
        got = enc.frame_tokens(f)
        want, area = _direct_pool(enc, f, lambda h: torch.zeros(h.shape[:-1]))
        uniform, _ = _direct_pool(enc, f, lambda h: -torch.log(area + c["eps"]))
    assert _differs(want, uniform), "the input must have patches of different contact area"
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)


def test_patch_pooling_score_is_g_of_silu_h():
    # Every taxel carries the same force, so every area is equal and log(a + eps) cancels in the
    # softmax: the weights come from g alone. Large embeddings make SiLU(h) and h far apart.
    enc = _encoder(1)
    c = pooling_parts(enc)
    with torch.no_grad():
        c["patch"].copy_(torch.randn(c["patch"].shape, generator=torch.Generator().manual_seed(1)) * 2)
        c["g"].weight.copy_(torch.randn(c["g"].weight.shape, generator=torch.Generator().manual_seed(2)))
        f = torch.tensor([0.3, -0.2, 1.5]).expand(2, *enc.frame_shape).clone()
        got = enc.frame_tokens(f)
        want, area = _direct_pool(enc, f, lambda h: c["g"](F.silu(h)).squeeze(-1))
        without_silu, _ = _direct_pool(enc, f, lambda h: c["g"](h).squeeze(-1))
    assert torch.allclose(area, area[..., :1].expand_as(area))
    assert _differs(want, without_silu)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)


# --- SPEC 4-5: sampling and refinement ------------------------------------------------------------
def _euler(policy, ctx, state, window, slots, noise, descending=True):
    """``x <- x - dt v(x, t)`` for ``t = 1, 1 - dt, ..., dt`` (descending) from ``x = noise``; denormalized."""
    n = policy.cfg.flow_steps
    x = noise
    for i in range(n):
        t = torch.full((noise.shape[0],), (1.0 - i / n) if descending else i / n)
        v, _ = expert_pass(policy.fae, ctx, state, window, slots, x, t)
        x = x - v / n
    return x * policy.action_std + policy.action_mean


def _chunk_start(policy, seed: int):
    """A full pass on a batch whose noise is set by the caller (not by a generator refine could share)."""
    td = example_inputs(policy.cfg, batch=2, seed=seed)
    td[Keys.NOISE] = torch.randn(2, HORIZON, STATE_DIM, generator=torch.Generator().manual_seed(100 + seed)) * 1.5
    with torch.no_grad():
        return policy.full_pass(td)


def _refined(policy, td, offset: int):
    """``refine`` at ``offset`` after the robot moved and touched: new proprio and tactile window."""
    g = torch.Generator().manual_seed(7)
    td[Keys.PROPRIO] = td[Keys.PROPRIO] + torch.randn(td[Keys.PROPRIO].shape, generator=g)
    td[Keys.TACTILE_WINDOW] = torch.rand(td[Keys.TACTILE_WINDOW].shape, generator=g) * 2
    latents = td[Keys.LATENTS].clone()
    with torch.no_grad():
        out = policy.refine(td.clone(), offset)
    carried = offset // SEGMENT * policy.layout.num_fingers
    q = foresight_queries(policy.fae).expand(2, -1, -1)
    slots = torch.cat([latents[:, :carried], q[:, carried:]], 1)  # Q~ at this offset
    return out, slots


def test_euler_steps_run_from_t_1_down_to_0(policy):
    td = _chunk_start(policy, seed=0)
    s = (td[Keys.PROPRIO] - policy.proprio_mean) / policy.proprio_std
    q = foresight_queries(policy.fae).expand(2, -1, -1)
    with torch.no_grad():
        want = _euler(policy, td[Keys.CONTEXT], s, td[Keys.TACTILE_WINDOW], q, td[Keys.NOISE])
        ascending = _euler(policy, td[Keys.CONTEXT], s, td[Keys.TACTILE_WINDOW], q, td[Keys.NOISE], descending=False)
    assert _differs(want, ascending)
    torch.testing.assert_close(td[Keys.CHUNK], want, rtol=0, atol=1e-5)


def test_refine_conditions_on_the_chunk_start_state(policy):
    td = _chunk_start(policy, seed=1)
    out, slots = _refined(policy, td, 8)
    start = (td[Keys.CHUNK_STATE] - policy.proprio_mean) / policy.proprio_std
    now = (td[Keys.PROPRIO] - policy.proprio_mean) / policy.proprio_std
    with torch.no_grad():
        want = _euler(policy, td[Keys.CONTEXT], start, td[Keys.TACTILE_WINDOW], slots, td[Keys.NOISE])
        from_now = _euler(policy, td[Keys.CONTEXT], now, td[Keys.TACTILE_WINDOW], slots, td[Keys.NOISE])
    assert _differs(want, from_now)
    torch.testing.assert_close(out[Keys.CHUNK], want, rtol=0, atol=1e-5)


def test_refine_integrates_from_the_chunk_noise(policy):
    td = _chunk_start(policy, seed=2)
    out, slots = _refined(policy, td, 4)
    start = (td[Keys.CHUNK_STATE] - policy.proprio_mean) / policy.proprio_std
    other = torch.randn(td[Keys.NOISE].shape, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        want = _euler(policy, td[Keys.CONTEXT], start, td[Keys.TACTILE_WINDOW], slots, td[Keys.NOISE])
        fresh = _euler(policy, td[Keys.CONTEXT], start, td[Keys.TACTILE_WINDOW], slots, other)
    assert _differs(want, fresh)
    torch.testing.assert_close(out[Keys.CHUNK], want, rtol=0, atol=1e-5)
