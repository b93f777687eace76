"""RDP's slow level: the Latent Diffusion Policy (LDP) [paper App. B; Xue et al. 2025; Chi et al. 2023].

A DDPM over the Asymmetric Tokenizer's latents ``(B, S, C)``, conditioned on the observation at the
chunk start: the project's image tokens pooled per view, normalized proprio, the PCA tactile
embedding and a task embedding (no language [App. B]). The denoiser is ``ConditionalUnet1D``,
written for this project after Diffusion Policy's network of the same name: a 1-D temporal UNet
whose residual blocks are FiLM-modulated by ``[diffusion-step embedding, observation]``. The noise
schedule and the samplers are diffusers' (``DDPMScheduler`` for training, ``DDIMScheduler`` or
``DDPMScheduler`` for sampling); nothing is downloaded.

| step | function | shapes |
|---|---|---|
| observation condition | ``LatentDiffusionPolicy.condition`` | images, task, proprio ``(B, 18)``, touch ``(B, K)`` -> ``(B, G)`` |
| forward process | ``LatentDiffusionPolicy.noised`` | ``x0`` ``(B, S, C)`` -> ``x_t``, ``eps``, ``t`` (scheduler's ``add_noise``) |
| denoiser | ``ConditionalUnet1D`` | ``x_t`` ``(B, S, C)``, ``t`` ``(B,)``, cond ``(B, G)`` -> ``eps_hat`` ``(B, S, C)`` |
| sampler | ``LatentDiffusionPolicy.sample`` | cond ``(B, G)`` -> normalized latent ``(B, S, C)`` |

Latents are diffused in normalized units (``latent_mean`` / ``latent_std`` per channel, fitted on
the frozen AT's posterior means over the training windows), as RDP normalizes its latent actions.
Deployment uses the EMA weights of this module [App. B]: the train recipe (``training/rdp_family.py``)
restarts a ``training/ema.py`` ``EMA`` of the policy at the stage boundary and exports
``ema.swapped_into(policy)``.
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from retouch_rl.modules.configuration import PolicyConfig
from retouch_rl.modules.image_tokenizers import image_tokenizer
from retouch_rl.schema import STATE_DIM, STD_FLOOR, check_tensor

SAMPLERS = ("ddim", "ddpm")


def noise_schedulers(train_timesteps: int, sampler: str) -> tuple[Any, Any]:
    """diffusers' training scheduler and sampler: DDPM with Diffusion Policy's squared-cosine betas
    and epsilon prediction, no sample clipping (the latents are normalized to unit std, not to [-1, 1])."""
    try:
        from diffusers.schedulers.scheduling_ddim import DDIMScheduler
        from diffusers.schedulers.scheduling_ddpm import DDPMScheduler
    except ImportError as err:  # an optional extra: only the RDP baseline needs it
        raise ImportError("rdp: the latent diffusion policy needs diffusers; pip install 'retouch-rl[baselines]'") from err
    train = DDPMScheduler(num_train_timesteps=train_timesteps, beta_schedule="squaredcos_cap_v2",
                          clip_sample=False, prediction_type="epsilon")
    sample = (DDIMScheduler if sampler == "ddim" else DDPMScheduler).from_config(train.config)
    return train, sample


def step_embedding(timesteps: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal embedding of diffusion steps: ``(B,) -> (B, dim)`` (``dim`` even)."""
    half = dim // 2
    freq = torch.exp(-math.log(10000.0) * torch.arange(half, device=timesteps.device) / max(half - 1, 1))
    angle = timesteps.float()[:, None] * freq[None]
    return torch.cat([angle.sin(), angle.cos()], -1)


def _conv_block(cin: int, cout: int, kernel: int, groups: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv1d(cin, cout, kernel, padding=kernel // 2), nn.GroupNorm(groups, cout), nn.Mish())


class ConditionalResidualBlock1D(nn.Module):
    """Two conv blocks; the first's output is FiLM-modulated, ``scale * h + bias``, by the condition.
    ``(B, cin, T), (B, G) -> (B, cout, T)``."""

    def __init__(self, cin: int, cout: int, cond_dim: int, kernel: int, groups: int) -> None:
        super().__init__()
        self.block1, self.block2 = _conv_block(cin, cout, kernel, groups), _conv_block(cout, cout, kernel, groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * cout))
        self.residual = nn.Conv1d(cin, cout, 1) if cin != cout else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        scale, bias = self.film(cond)[..., None].chunk(2, 1)  # (B, 2 cout, 1) -> 2 x (B, cout, 1)
        h = self.block2(scale * self.block1(x) + bias)
        return h + self.residual(x)


class UnetLevel(nn.Module):
    """One UNet level: two conditional residual blocks, then a resampling layer (or none)."""

    def __init__(self, first: ConditionalResidualBlock1D, second: ConditionalResidualBlock1D,
                 resample: nn.Module) -> None:
        super().__init__()
        self.first, self.second, self.resample = first, second, resample

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(B, cin, T), (B, G)`` -> the blocks' output ``(B, cout, T)`` and its resampled copy."""
        h = self.second(self.first(x, cond), cond)
        return h, self.resample(h)


class ConditionalUnet1D(nn.Module):
    """The LDP's denoiser: ``(B, T, C)`` noisy latents, ``(B,)`` steps, ``(B, G)`` condition ->
    ``(B, T, C)`` predicted noise. ``down_dims`` are the level widths; each level but the last
    halves ``T``, so ``T`` must be a multiple of ``2**(len(down_dims) - 1)``."""

    def __init__(self, channels: int, cond_dim: int, *, down_dims: tuple[int, ...], kernel: int, groups: int,
                 step_dim: int) -> None:
        super().__init__()
        self.step_dim = step_dim
        self.step_mlp = nn.Sequential(nn.Linear(step_dim, 4 * step_dim), nn.Mish(), nn.Linear(4 * step_dim, step_dim))
        g = step_dim + cond_dim
        dims = (channels, *down_dims)
        pairs = list(zip(dims[:-1], dims[1:]))

        def block(cin: int, cout: int) -> ConditionalResidualBlock1D:
            return ConditionalResidualBlock1D(cin, cout, g, kernel, groups)

        self.down = nn.ModuleList(
            UnetLevel(block(cin, cout), block(cout, cout),
                      nn.Conv1d(cout, cout, 3, stride=2, padding=1) if i < len(pairs) - 1 else nn.Identity())
            for i, (cin, cout) in enumerate(pairs))
        self.mid = UnetLevel(block(dims[-1], dims[-1]), block(dims[-1], dims[-1]), nn.Identity())
        # As in Diffusion Policy, each up level reads the skip of the level below it and doubles T
        # back; the first level's skip is unused.
        self.up = nn.ModuleList(
            UnetLevel(block(2 * cout, cin), block(cin, cin), nn.ConvTranspose1d(cin, cin, 4, stride=2, padding=1))
            for cin, cout in reversed(pairs[1:]))
        self.out = nn.Sequential(_conv_block(down_dims[0], down_dims[0], kernel, groups),
                                 nn.Conv1d(down_dims[0], channels, 1))

    def forward(self, sample: torch.Tensor, timesteps: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        g = torch.cat([self.step_mlp(step_embedding(timesteps, self.step_dim)), cond], -1)
        x, skips = sample.transpose(1, 2), []  # (B, T, C) -> (B, C, T)
        for level in self.down:
            skip, x = level(x, g)
            skips.append(skip)
        x, _ = self.mid(x, g)
        for level in self.up:
            _, x = level(torch.cat([x, skips.pop()], 1), g)
        return self.out(x).transpose(1, 2)


class LatentDiffusionPolicy(nn.Module):
    """Observation encoder, denoiser and noise schedule of the slow level.

    ``latent_shape`` ``(S, C)``; ``touch_dim`` the PCA embedding width ``K``; the vision fields come
    from ``vision`` (the shared image tokenizer, ``ctx_dim`` wide, pooled per view).
    """

    latent_mean: torch.Tensor
    latent_std: torch.Tensor
    latent_fitted: torch.Tensor

    def __init__(self, latent_shape: tuple[int, int], touch_dim: int, vision: PolicyConfig, *, num_tasks: int,
                 task_dim: int, down_dims: tuple[int, ...], kernel: int, groups: int, step_dim: int,
                 train_timesteps: int, inference_steps: int, sampler: str) -> None:
        super().__init__()
        self.latent_shape, self.views, self.tokens_per_view = tuple(latent_shape), vision.views, vision.tokens_per_view
        self.inference_steps = inference_steps
        self.images = image_tokenizer(vision)
        self.task = nn.Embedding(num_tasks, task_dim)
        cond_dim = len(vision.views) * vision.ctx_dim + STATE_DIM + touch_dim + task_dim
        self.unet = ConditionalUnet1D(latent_shape[1], cond_dim, down_dims=down_dims, kernel=kernel, groups=groups,
                                      step_dim=step_dim)
        self.train_scheduler, self.sampler = noise_schedulers(train_timesteps, sampler)
        self.register_buffer("latent_mean", torch.zeros(latent_shape[1]))
        self.register_buffer("latent_std", torch.ones(latent_shape[1]))
        self.register_buffer("latent_fitted", torch.zeros((), dtype=torch.bool))

    def set_latent_normalization(self, stats: Mapping[str, torch.Tensor]) -> None:
        """``latent_mean`` / ``latent_std`` ``(C,)`` of the frozen AT's latents (``objectives/rdp_loss.latent_stats``)."""
        c = self.latent_shape[1]
        for key in ("latent_mean", "latent_std"):
            if key not in stats:
                raise ValueError(f"latent stats: missing {key}, expected shape ({c},)")
            value = check_tensor(key, torch.as_tensor(stats[key], dtype=torch.float32), (c,), batch_dims=0)
            getattr(self, key).copy_(value.clamp_min(STD_FLOOR) if key == "latent_std" else value)
        self.latent_fitted.fill_(True)

    def normalize(self, latent: torch.Tensor) -> torch.Tensor:
        return (latent - self.latent_mean) / self.latent_std

    def denormalize(self, latent: torch.Tensor) -> torch.Tensor:
        return latent * self.latent_std + self.latent_mean

    def condition(self, images: Mapping[str, torch.Tensor], task_id: torch.Tensor, proprio: torch.Tensor,
                  touch: torch.Tensor) -> torch.Tensor:
        """Normalized proprio ``(B, 18)`` and touch ``(B, K)``, images and task ids -> ``(B, G)``:
        ``[image tokens pooled per view (V * D), proprio, touch, task embedding]``."""
        if task_id.min() < 0 or task_id.max() >= self.task.num_embeddings:
            raise ValueError(f"task_id: expected values in [0, {self.task.num_embeddings}) (rdp.num_tasks), "
                             f"got {task_id.tolist()}")
        tokens = self.images(images)  # (B, V * P, D)
        pooled = tokens.unflatten(1, (len(self.views), self.tokens_per_view)).mean(2).flatten(1)  # (B, V * D)
        return torch.cat([pooled, proprio, touch, self.task(task_id.long())], -1)

    def noised(self, latent: torch.Tensor,
               generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """DDPM's forward process on normalized latents ``(B, S, C)``: ``t ~ U{0 .. T-1}``, ``eps ~ N(0, I)``
        (drawn on the CPU by ``generator``), ``x_t = add_noise(x0, eps, t)``. Returns ``x_t, eps, t``."""
        b = latent.shape[0]
        t = torch.randint(0, self.train_scheduler.config.num_train_timesteps, (b,), generator=generator)
        eps = torch.randn(latent.shape, generator=generator)
        eps, t = eps.to(latent.device, latent.dtype), t.to(latent.device)
        return self.train_scheduler.add_noise(latent, eps, t), eps, t

    @torch.no_grad()
    def sample(self, cond: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Reverse process from ``x_T ~ N(0, I)`` (drawn by ``generator``) in ``inference_steps``
        sampler steps: cond ``(B, G)`` -> normalized latent ``(B, S, C)``. DDIM (eta 0) is
        deterministic given ``x_T``; DDPM draws its step noise from ``generator`` too."""
        x = torch.randn((cond.shape[0], *self.latent_shape), generator=generator).to(cond.device, cond.dtype)
        self.sampler.set_timesteps(self.inference_steps)
        for t in self.sampler.timesteps:
            eps = self.unet(x, t.expand(x.shape[0]).to(cond.device), cond)
            x = self.sampler.step(eps, t, x, generator=generator).prev_sample
        return x

    def denoise_loss(self, latent: torch.Tensor, cond: torch.Tensor,
                     generator: torch.Generator | None = None) -> torch.Tensor:
        """The noise-prediction MSE ``|| eps - eps_hat(x_t, t, cond) ||^2``, averaged over every element."""
        noisy, eps, t = self.noised(latent, generator)
        return F.mse_loss(self.unet(noisy, t, cond), eps)
