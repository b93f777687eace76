"""Flow matching for action chunks, exactly as SPEC section 4 (pi0's convention: t = 1 is noise).

    t   = t_min + (1 - t_min) * Beta(1.5, 1)      sample_time
    x_t = t * eps + (1 - t) * a                   interpolate
    u   = eps - a                                 velocity_target
    L   = masked MSE(v_theta(x_t, t), u)          flow_matching_loss
    a   = Euler from t = 1 to 0 in n steps         euler_sample

Every function is shape-agnostic over trailing dims; ``t`` is ``(B,)``.
"""
from __future__ import annotations

from collections.abc import Callable

import torch

from retouch_rl.modules.masked_mean import masked_mean


def sample_noise(shape, generator: torch.Generator | None = None, device=None) -> torch.Tensor:
    """``eps ~ N(0, I)``."""
    return torch.randn(shape, generator=generator, device=device)


def sample_time(
    batch: int,
    beta: tuple[float, float] = (1.5, 1.0),
    t_min: float = 0.001,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """``t = t_min + (1 - t_min) * Beta(a, b)``, ``(B,)``; seeded through ``generator``.

    Beta(a, 1) has the closed-form inverse CDF ``u ** (1 / a)``; other ``b`` use the ratio of Gammas.
    """
    a, b = beta
    if b == 1.0:
        x = torch.rand(batch, generator=generator) ** (1.0 / a)
    else:
        # torch's Gamma sampler takes no generator; seed it from the generator for reproducibility.
        seed = int(torch.randint(0, 2**31 - 1, (1,), generator=generator))
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            x = torch.distributions.Beta(a, b).sample((batch,))
    return t_min + (1.0 - t_min) * x


def _expand(t: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    return t.reshape(t.shape[0], *([1] * (like.ndim - 1))).to(like.dtype)


def interpolate(actions: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """``x_t = t * eps + (1 - t) * a``."""
    tt = _expand(t, actions)
    return tt * noise + (1.0 - tt) * actions


def velocity_target(actions: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
    """``u = eps - a`` (constant along the straight path)."""
    return noise - actions


def flow_matching_loss(
    velocity: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None
) -> torch.Tensor:
    """MSE over ``(B, H, A)``; ``mask`` ``(B, H)`` (True = supervised step) drops padded steps.

    Averaged over supervised elements; zero (with a gradient path) when nothing is supervised.
    """
    err = (velocity - target).pow(2)
    return err.mean() if mask is None else masked_mean(err, mask)


def euler_sample(
    velocity_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], noise: torch.Tensor, steps: int = 10
) -> torch.Tensor:
    """Integrate ``dx/dt = v(x, t)`` from ``t = 1`` (``x = noise``) to ``t = 0`` in ``steps`` explicit steps."""
    x, dt = noise, 1.0 / steps
    batch = noise.shape[0]
    for i in range(steps):
        t = torch.full((batch,), 1.0 - i * dt, dtype=noise.dtype, device=noise.device)
        x = x - dt * velocity_fn(x, t)
    return x
