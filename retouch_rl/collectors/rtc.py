"""Real-Time Chunking's guided sampler (Black, Galliker, Levine 2025, arXiv 2506.07339).

RTC computes the next chunk while the current one executes, and makes it continue the current one
by inpainting: the first ``d`` actions (those executed while inference runs) are frozen to the
current chunk's, and the rest of the overlap is pulled toward it with a guidance term at every
Euler step (pseudo-inverse guidance, PiGDM, as the paper adapts it to flow matching). In this
project's flow-time convention (pi0's: ``t = 1`` is noise, ``x_t = t eps + (1 - t) a``, Euler
``x <- x - dt v``), with the paper's time ``tau = 1 - t``:

    x0_hat = x_t - t v(x_t, t)                                 predicted final chunk
    g      = (dx0_hat/dx_t)^T [W * (Y - x0_hat)]              vector-Jacobian product   guidance
    w      = min(beta, t / ((1 - t) r^2)),                    guidance weight (clipped)  guidance_weight
             r^2 = t^2 / (t^2 + (1 - t)^2)
    v~     = v - w g                                          (v points toward noise)    guided_euler_sample
    W_i    = 1 (i < d); c_i (e^c_i - 1)/(e - 1), c_i = (L - i)/(L - d + 1) (d <= i < L); 0 (i >= L)
                                                              soft mask over the overlap  prefix_weights

``L`` is the overlap: the actions of the current chunk left when the call starts (the paper's
``H - s``). ``Y`` is those actions, aligned with the new chunk (``Y_i`` is the current chunk's action
for the step of the new chunk's action ``i``), in the new chunk's normalized units.

The model's side is ``velocity_field``: a small adapter over the ReTouch policy's public steps
(backbone, FAE prefix cache, ``cached_velocity``) that reproduces the full pass's Euler integration,
so that ``beta = 0`` gives exactly ``full_pass``'s chunk.
"""
from __future__ import annotations

import math
from collections.abc import Callable

import torch
from tensordict import TensorDictBase

from retouch_rl.modules.refinement import velocity_from_tactile
from retouch_rl.schema import HORIZON, Keys

Velocity = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
# What the adapter calls on the wrapped policy (all public).
POLICY_HOOKS = ("fae", "encode_context", "normalize_state", "normalize_actions", "denormalize_actions")


def prefix_weights(delay: torch.Tensor, overlap: torch.Tensor, horizon: int = HORIZON) -> torch.Tensor:
    """The soft mask ``W`` ``(B, horizon)``: 1 on the frozen ``delay`` steps, exponentially decaying
    over the rest of the ``overlap``, 0 after it; ``delay``, ``overlap`` are ``(B,)`` ints."""
    i = torch.arange(horizon, dtype=torch.float32)[None]
    d, ov = delay.float()[:, None], overlap.float()[:, None]
    c = (ov - i) / (ov - d + 1.0).clamp_min(1.0)
    soft = c * torch.expm1(c) / math.expm1(1.0)
    return torch.where(i < torch.minimum(d, ov), 1.0, torch.where(i < ov, soft, 0.0))


def guidance_weight(t: float, beta: float) -> float:
    """``min(beta, t / ((1 - t) r^2))``: infinite at the noise end (``t = 1``), hence the clip."""
    if beta <= 0.0:
        return 0.0
    if t >= 1.0:
        return beta
    r2 = t * t / (t * t + (1.0 - t) ** 2)
    return min(beta, t / ((1.0 - t) * r2))


def guided_euler_sample(
    velocity_fn: Velocity,
    noise: torch.Tensor,
    target: torch.Tensor,
    weights: torch.Tensor,
    beta: float,
    steps: int = 10,
) -> torch.Tensor:
    """``euler_sample`` with RTC's guidance: ``noise``, ``target`` ``(B, 16, A)``, ``weights`` ``(B, 16)``.

    The Euler steps are ``euler_sample``'s, so ``beta = 0`` gives its result bit for bit.
    """
    x, dt = noise, 1.0 / steps
    batch, w = noise.shape[0], weights[..., None].to(noise.dtype)
    for i in range(steps):
        t = 1.0 - i * dt
        tt = torch.full((batch,), t, dtype=noise.dtype, device=noise.device)
        with torch.enable_grad():
            xg = x.detach().requires_grad_(True)
            v = velocity_fn(xg, tt)
            x0_hat = xg - t * v
            err = (w * (target - x0_hat)).detach()
            (g,) = torch.autograd.grad(x0_hat, xg, grad_outputs=err)
        x = (x - dt * (v.detach() - guidance_weight(t, beta) * g)).detach()
    return x


def check_policy(policy) -> None:
    """Refuse, in one line, a policy the adapter cannot drive."""
    missing = [name for name in POLICY_HOOKS if not hasattr(policy, name)]
    if missing or not hasattr(getattr(policy, "cfg", None), "flow_steps"):
        raise ValueError(f"schedule: 'rtc' samples the chunk itself and needs a ReTouchPolicy-like policy "
                         f"(missing {missing or ['cfg.flow_steps']}), got {type(policy).__name__}")


def velocity_field(policy, td: TensorDictBase, validate: bool = True) -> Velocity:
    """The FAE's velocity at offset 0 over ``td``'s fresh context (what ``full_pass`` integrates).

    Mirrors the policy's full pass: backbone -> tactile tokens -> prefix ``[s_k, tactile, Q_fore]``
    -> per-layer cache -> ``cached_velocity`` on the 16 action tokens, in normalized units.
    """
    fae = policy.fae
    context = policy.encode_context(td, validate)
    state = policy.normalize_state(td.get(Keys.PROPRIO))
    tactile = fae.encode_tactile(td.get(Keys.TACTILE_WINDOW)) if fae.tactile_method is not None else None
    offset = torch.zeros(state.shape[0], dtype=torch.long, device=state.device)
    return velocity_from_tactile(fae, context, state, tactile, None, offset)[1]


def rtc_chunk(
    policy,
    td: TensorDictBase,
    noise: torch.Tensor,
    old: torch.Tensor,
    overlap: torch.Tensor,
    delay: int,
    beta: float,
    validate: bool = True,
) -> torch.Tensor:
    """The next chunk ``(B, 16, 18)`` (absolute joint targets, aligned with ``td``'s step).

    ``old`` ``(B, 16, 18)`` is the current chunk already aligned with the new one (``old[:, i]`` is
    its action for the new chunk's step ``i``), valid on the first ``overlap`` ``(B,)`` steps. The
    first ``min(delay, overlap)`` actions are the old ones exactly (they execute during inference).
    """
    raw = td.get(Keys.PROPRIO)
    delays = torch.full_like(overlap, int(delay))
    weights = prefix_weights(delays, overlap)
    target = torch.where(weights[..., None] > 0, policy.normalize_actions(old, raw), 0.0)
    x0 = guided_euler_sample(velocity_field(policy, td, validate), noise, target, weights, beta,
                             policy.cfg.flow_steps)
    chunk = policy.denormalize_actions(x0, raw)
    frozen = torch.arange(HORIZON, device=overlap.device)[None] < torch.minimum(delays, overlap)[:, None]
    return torch.where(frozen[..., None], old, chunk)
