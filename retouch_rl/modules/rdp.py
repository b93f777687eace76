"""RDP, the paper's slow-fast visuo-tactile diffusion baseline [SPEC 9; paper App. B "Reactive Diffusion Policy"].

What App. B gives: per-finger PCA of the 360 raw taxel values to 20-d (100-d for five fingers),
fitted once on the pooled training data; per task, two-stage training of an Asymmetric Tokenizer
(AT) and then a Latent Diffusion Policy (LDP) on the final AT; the LDP deployed with EMA weights,
its latent refreshed once every 13 control steps while the tactile-conditioned AT decodes each
step's action from the latest touch; no language. Where App. B is silent the model is RDP's
(Xue et al. 2025) and Diffusion Policy's (Chi et al. 2023).

| level | module | file |
|---|---|---|
| tactile encoding | ``TactilePCA`` (``fit_tactile_pca``) | ``tactile_pca.py`` |
| fast: AT | ``AsymmetricTokenizer`` | ``rdp_tokenizer.py`` |
| slow: LDP | ``LatentDiffusionPolicy``, ``ConditionalUnet1D`` | ``rdp_diffusion.py`` |
| assembly | ``RDPConfig``, ``RDPPolicy`` (``slow_step``, ``fast_step``) | here |

Training: ``objectives/rdp_loss.py`` (``AsymmetricTokenizerLoss`` for stage 1, ``latent_stats``
between the stages, ``LatentDiffusionLoss`` for stage 2, which never updates the AT); windows
``data/rdp_windows.py``, which hold raw taxel frames only: the policy's PCA embeds them here.
Normalization: actions and proprio with the dataset's ``action_*``/``proprio_*`` statistics, touch
as PCA projections over their training std, latents per channel (``set_latent_normalization``).
Stage 2 diffuses the AT posterior's mean, where RDP's code draws a posterior sample: with a KL
weight of 1e-6 the two agree once the AT is trained, and the mean makes the targets deterministic.

Deployment: ``forward`` is one control step. Every ``slow_every`` steps ``slow_step`` samples a new
latent (a 16-step window; steps 13 .. 15 are never executed, RDP's margin for the slow level's
latency), and every step ``fast_step`` decodes one action from the held latent and the current
touch. The LDP is deployed with EMA weights (``training/ema.py``; see ``rdp_diffusion.py``).
``forward`` keeps no time: under the simulated latency of the rollouts the two levels run on their
own clocks in ``collectors/rdp_execution.py``. The train recipe's two stages are
``training/rdp_family.py``; ``export_deployable`` / ``load_deployable`` use the family export format
(``modules/policy_export.py``).
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from torch import nn

from retouch_rl.baseline_signals import RDPKeys
from retouch_rl.layout import TactileLayout, builtin_layout
from retouch_rl.modules.configuration import BaselineConfig, PolicyConfig
from retouch_rl.modules.rdp_diffusion import SAMPLERS, LatentDiffusionPolicy
from retouch_rl.modules.rdp_tokenizer import AsymmetricTokenizer
from retouch_rl.modules.seeded_noise import SeededNoise
from retouch_rl.modules.tactile_pca import PCA_DIM, TactilePCA
from retouch_rl.modules.vitacformer import sample_style
from retouch_rl.schema import HORIZON, STATE_DIM, STD_FLOOR, Keys, check_tensor


def key_name(key: str | tuple[str, ...]) -> str:
    """A TensorDict key as error messages write it: ``("policy", "phase")`` -> ``policy/phase``."""
    return key if isinstance(key, str) else "/".join(key)


# --- configuration --------------------------------------------------------------------------
@dataclass
class RDPConfig(BaselineConfig):
    """Every hyper-parameter of RDP; defaults are the ``small`` preset (the shared vision and task
    fields are ``BaselineConfig``'s)."""

    LABEL: ClassVar[str] = "rdp"

    image_dim: int = 64  # the image tokenizer's width, pooled per view
    task_dim: int = 16
    tactile_dim: int = PCA_DIM  # PCA components per finger [App. B]
    # Asymmetric Tokenizer (RDP's sizes): stride-2 convs, posterior and post-quant widths, GRU decoder.
    at_channels: int = 32
    at_layers: int = 2  # 16 steps -> a latent of 16 / 2**at_layers = 4 steps
    latent_channels: int = 16
    cond_channels: int = 4
    gru_hidden: int = 32
    gru_layers: int = 1
    # Latent Diffusion Policy: Diffusion Policy's UNet and DDPM schedule.
    down_dims: tuple[int, ...] = (64, 128)
    kernel_size: int = 3
    n_groups: int = 8
    step_embed_dim: int = 64
    train_timesteps: int = 100
    inference_steps: int = 10
    sampler: str = "ddim"
    slow_every: int = 13  # control steps between latent refreshes [App. B]

    def __post_init__(self) -> None:
        self.down_dims = tuple(self.down_dims)
        super().__post_init__()

    def validate(self) -> None:
        super().validate()
        for field in ("image_dim", "task_dim", "tactile_dim", "at_channels", "at_layers",
                      "latent_channels", "cond_channels", "gru_hidden", "gru_layers", "n_groups", "train_timesteps",
                      "inference_steps", "slow_every"):
            if getattr(self, field) < 1:
                raise ValueError(f"rdp.{field}: expected an integer >= 1, got {getattr(self, field)}")
        if HORIZON % 2**self.at_layers:
            raise ValueError(f"rdp.at_layers: expected 2**at_layers to divide the horizon {HORIZON}, got {self.at_layers}")
        levels = 2 ** (len(self.down_dims) - 1)
        if not self.down_dims or self.latent_steps % levels:
            raise ValueError(f"rdp.down_dims: expected 1 or more levels, 2**(levels - 1) dividing the latent's "
                             f"{self.latent_steps} steps, got {list(self.down_dims)}")
        if any(d % self.n_groups for d in self.down_dims):
            raise ValueError(f"rdp.n_groups: expected a divisor of every down_dims entry {list(self.down_dims)}, "
                             f"got {self.n_groups}")
        if self.kernel_size < 1 or self.kernel_size % 2 == 0:
            raise ValueError(f"rdp.kernel_size: expected an odd integer >= 1, got {self.kernel_size}")
        if self.step_embed_dim < 2 or self.step_embed_dim % 2:
            raise ValueError(f"rdp.step_embed_dim: expected an even integer >= 2, got {self.step_embed_dim}")
        if self.inference_steps > self.train_timesteps:
            raise ValueError(f"rdp.inference_steps: expected <= train_timesteps={self.train_timesteps}, "
                             f"got {self.inference_steps}")
        if self.sampler not in SAMPLERS:
            raise ValueError(f"rdp.sampler: expected one of {SAMPLERS}, got {self.sampler!r}")
        if self.slow_every > HORIZON:
            raise ValueError(f"rdp.slow_every: expected <= the horizon {HORIZON} (a latent decodes {HORIZON} steps), "
                             f"got {self.slow_every}")
        self.vision_config()

    @property
    def latent_steps(self) -> int:
        return HORIZON // 2**self.at_layers

    def vision_config(self) -> PolicyConfig:
        """The shared image tokenizer's ``PolicyConfig``, ``image_dim`` wide."""
        return self.image_config(self.image_dim)


RDP_PRESETS: dict[str, RDPConfig] = {
    "tiny": RDPConfig(name="tiny", image_size=32, patch_size=16, image_dim=16, task_dim=8, at_channels=16,
                      latent_channels=4, gru_hidden=16, down_dims=(16, 32), n_groups=4, step_embed_dim=16,
                      train_timesteps=50, inference_steps=5),
    "small": RDPConfig(),
    # App. B gives no sizes: RDP's AT and Diffusion Policy's UNet (widths 256/512/1024, step embedding
    # 128, 100 DDPM steps), with the ReTouch paper preset's vision (224 px, patch 14).
    "paper": RDPConfig(name="paper", image_size=224, patch_size=14, image_dim=512, task_dim=64,
                       down_dims=(256, 512, 1024), step_embed_dim=128, inference_steps=16),
}
RDPConfig.PRESETS = RDP_PRESETS


# --- policy ---------------------------------------------------------------------------------
class RDPPolicy(SeededNoise, TensorDictModuleBase):
    """RDP as a TensorDict module; ``forward`` is one control step.

    Reads ``(Keys.IMAGES, view)`` ``(B, H, W, 3)`` uint8, ``Keys.TASK_ID`` ``(B,)``, ``Keys.PROPRIO``
    ``(B, 18)`` rad, ``Keys.TACTILE`` ``(B, F, N, 3)`` raw taxels and the state ``RDPKeys.LATENT``
    ``(B, S, C)``, ``RDPKeys.HIDDEN`` ``(B, L, H)``, ``Keys.PHASE`` ``(B,)``; writes ``Keys.ACTION``
    ``(B, 18)`` absolute joint targets (rad) and the new state. A missing state (the first step of a
    rollout) counts as due for a refresh.

    The ``stage`` buffer is the training stage the policy is in (1: the AT, 2: the LDP on the frozen
    AT; ``objectives/rdp_loss.RDPLoss`` reads it): it travels with checkpoints, so a resumed run
    continues in its stage, and an export names a policy whose LDP was never trained.
    """

    FAMILY = "rdp"  # the name exports, checkpoints and the train recipe's ``policy=`` use
    TOKENIZER_STAGE, DIFFUSION_STAGE = 1, 2

    action_mean: torch.Tensor
    action_std: torch.Tensor
    proprio_mean: torch.Tensor
    proprio_std: torch.Tensor
    stage: torch.Tensor

    def __init__(self, cfg: RDPConfig | None = None, layout: TactileLayout | None = None, seed: int = 0) -> None:
        super().__init__()
        self.cfg = cfg = cfg if cfg is not None else RDPConfig.preset("small")
        self.layout = layout if layout is not None else builtin_layout()
        self.pca = TactilePCA(self.layout.num_fingers, self.layout.taxels_per_finger, cfg.tactile_dim)
        self.touch_dim = self.pca.features
        self.in_keys = [(Keys.IMAGES, v) for v in cfg.views] + [Keys.TASK_ID, Keys.PROPRIO, Keys.TACTILE,
                                                                  RDPKeys.LATENT, RDPKeys.HIDDEN, Keys.PHASE]
        self.out_keys = [Keys.ACTION, RDPKeys.LATENT, RDPKeys.HIDDEN, Keys.PHASE]
        self.tokenizer = AsymmetricTokenizer(self.touch_dim, channels=cfg.at_channels, layers=cfg.at_layers,
                                             latent_channels=cfg.latent_channels, cond_channels=cfg.cond_channels,
                                             gru_hidden=cfg.gru_hidden, gru_layers=cfg.gru_layers)
        self.diffusion = LatentDiffusionPolicy(
            (cfg.latent_steps, cfg.latent_channels), self.touch_dim, cfg.vision_config(), num_tasks=cfg.num_tasks,
            task_dim=cfg.task_dim, down_dims=cfg.down_dims, kernel=cfg.kernel_size, groups=cfg.n_groups,
            step_dim=cfg.step_embed_dim, train_timesteps=cfg.train_timesteps, inference_steps=cfg.inference_steps,
            sampler=cfg.sampler)
        for name in ("action", "proprio"):
            self.register_buffer(f"{name}_mean", torch.zeros(STATE_DIM))
            self.register_buffer(f"{name}_std", torch.ones(STATE_DIM))
        self.register_buffer("stage", torch.tensor(self.TOKENIZER_STAGE))
        self.seed = int(seed)  # the slow level's sampling noise when a call passes none (SeededNoise)

    # --- normalization ----------------------------------------------------------------------
    def set_pca(self, pca: TactilePCA) -> None:
        """Copy a fitted ``TactilePCA`` (shared by every task's policy [App. B]) into this policy."""
        if not bool(pca.fitted):
            raise ValueError("tactile pca: not fitted; call fit_tactile_pca(rdp_windows.tactile_frames(dataset)) first")
        if (pca.num_fingers, pca.taxels, pca.dim) != (self.pca.num_fingers, self.pca.taxels, self.pca.dim):
            raise ValueError(f"tactile pca: expected (fingers, taxels, dim) = {(self.pca.num_fingers, self.pca.taxels, self.pca.dim)} "
                             f"(layout, rdp.tactile_dim), got {(pca.num_fingers, pca.taxels, pca.dim)}")
        self.pca.load_state_dict(pca.state_dict())

    def set_normalization(self, stats: Mapping[str, Any] | Any) -> None:
        """``stats``: the dataset's ``DatasetStats`` (or a mapping) with ``action_*``/``proprio_*``
        ``(18,)`` mean/std; stds are floored at ``STD_FLOOR``, as ReTouch's are."""
        for key in ("action_mean", "action_std", "proprio_mean", "proprio_std"):
            if key not in stats.keys():
                raise ValueError(f"stats: missing {key}, expected shape ({STATE_DIM},)")
            value = check_tensor(key, torch.as_tensor(stats[key], dtype=torch.float32), (STATE_DIM,), batch_dims=0)
            if key.endswith("std"):
                if (value < 0).any():
                    raise ValueError(f"{key}: expected values >= 0, got {value.tolist()}")
                value = value.clamp_min(STD_FLOOR)
            getattr(self, key).copy_(value)

    def set_latent_normalization(self, stats: Mapping[str, torch.Tensor]) -> None:
        """Per-channel latent statistics of the trained AT (``objectives/rdp_loss.latent_stats``), before stage 2."""
        self.diffusion.set_latent_normalization(stats)

    def enter_diffusion_stage(self, stats: Mapping[str, torch.Tensor]) -> None:
        """The stage boundary: the trained AT's latent statistics set, ``stage`` = 2 (the AT frozen)."""
        self.set_latent_normalization(stats)
        self.stage.fill_(self.DIFFUSION_STAGE)

    def normalize_actions(self, actions: torch.Tensor) -> torch.Tensor:
        return (actions - self.action_mean) / self.action_std

    def denormalize_actions(self, actions: torch.Tensor) -> torch.Tensor:
        return actions * self.action_std + self.action_mean

    def normalize_proprio(self, proprio: torch.Tensor) -> torch.Tensor:
        return (proprio - self.proprio_mean) / self.proprio_std

    def parameter_groups(self) -> dict[str, list[nn.Parameter]]:
        """The two training stages' parameters: ``tokenizer`` (stage 1, the AT) and ``diffusion``
        (stage 2, the LDP with its image tokenizer); the PCA has none."""
        return {"tokenizer": list(self.tokenizer.parameters()), "diffusion": list(self.diffusion.parameters())}

    # --- export ---------------------------------------------------------------------------
    def export_deployable(self, path) -> Any:
        """Every weight and statistic to ``path/`` as ``model.safetensors`` + ``config.json`` (the
        family, config, hand and sha256), in ``ReTouchPolicy``'s format (``modules/policy_export.py``)."""
        from retouch_rl.modules.policy_export import write_export

        return write_export(path, self.state_dict(), self.cfg.to_dict(), self.layout, self.FAMILY)

    @classmethod
    def load_deployable(cls, path, layout: TactileLayout | None = None) -> RDPPolicy:
        """The policy ``export_deployable`` wrote, in eval mode; both files are checked against the
        sha256 ``config.json`` carries, and an export whose PCA or LDP was never fitted is refused."""
        from pathlib import Path

        from retouch_rl.modules.policy_export import load_baseline_export

        policy = load_baseline_export(cls, RDPConfig.from_stored, path, layout, "an RDP")
        if not bool(policy.pca.fitted) or int(policy.stage) != cls.DIFFUSION_STAGE:
            raise ValueError(f"{Path(path) / 'model.safetensors'}: an RDP export before its stage 2 (tactile "
                             f"pca fitted: {bool(policy.pca.fitted)}, stage {int(policy.stage)}); export after the "
                             "LDP stage")
        return policy.eval()

    # --- inputs -----------------------------------------------------------------------------
    def _get(self, td: TensorDict, key, shape: tuple) -> torch.Tensor:
        if key not in td.keys(True):
            raise ValueError(f"{key_name(key)}: missing, expected shape (B{''.join(f', {s}' for s in shape)})")
        return check_tensor(key_name(key), td.get(key), shape, batch_dims=1)

    def touch_embedding(self, td: TensorDict) -> torch.Tensor:
        """``Keys.TACTILE`` ``(B, F, N, 3)`` -> the PCA embedding ``(B, F * D)``."""
        frame = self._get(td, Keys.TACTILE, (self.pca.num_fingers, self.pca.taxels, 3))
        return self.pca.embed(frame)

    def observation(self, td: TensorDict) -> torch.Tensor:
        """The LDP's condition ``(B, G)`` from the observation at the window's first step."""
        proprio = self.normalize_proprio(self._get(td, Keys.PROPRIO, (STATE_DIM,)))
        task_id = self._get(td, Keys.TASK_ID, ())
        images = {}
        for v in self.cfg.views:
            if (Keys.IMAGES, v) not in td.keys(True):
                raise ValueError(f"images/{v}: missing view, expected (B, H, W, 3) uint8 for views {list(self.cfg.views)}")
            images[v] = td.get((Keys.IMAGES, v))
        return self.diffusion.condition(images, task_id, proprio, self.touch_embedding(td))

    # --- deployment: slow and fast levels ---------------------------------------------------
    @torch.no_grad()
    def slow_step(self, td: TensorDict, generator: torch.Generator | None = None) -> TensorDict:
        """Sample a latent from the LDP for every env of ``td`` (batch ``(B,)``): writes
        ``RDPKeys.LATENT`` ``(B, S, C)`` (the AT's units) and ``Keys.PHASE`` = 0."""
        if not bool(self.diffusion.latent_fitted):
            raise ValueError("rdp latent normalization: not set; call set_latent_normalization(latent_stats(...)) first")
        latent = self.diffusion.sample(self.observation(td), generator if generator is not None else self.generator)
        td.set(RDPKeys.LATENT, self.diffusion.denormalize(latent))
        td.set(Keys.PHASE, torch.zeros(td.batch_size[0], dtype=torch.long, device=latent.device))
        return td

    @torch.no_grad()
    def fast_step(self, td: TensorDict) -> TensorDict:
        """Decode the next action from the held latent, the step index ``Keys.PHASE`` within its
        window (the GRU state restarts at 0) and the current touch: writes ``Keys.ACTION`` ``(B, 18)``
        rad, ``RDPKeys.HIDDEN`` ``(B, L, H)`` and ``Keys.PHASE + 1``."""
        latent = self._get(td, RDPKeys.LATENT, (self.cfg.latent_steps, self.cfg.latent_channels))
        phase = self._get(td, Keys.PHASE, ())
        if phase.min() < 0 or phase.max() >= HORIZON:
            raise ValueError(f"{key_name(Keys.PHASE)}: expected steps in [0, {HORIZON}) (a latent decodes {HORIZON} actions), "
                             f"got {phase.tolist()}")
        b = latent.shape[0]
        hidden = self.tokenizer.initial_state(b, latent.device)
        if RDPKeys.HIDDEN in td.keys(True):
            held = self._get(td, RDPKeys.HIDDEN, (self.cfg.gru_layers, self.cfg.gru_hidden)).transpose(0, 1)
            hidden = torch.where((phase > 0)[None, :, None], held, hidden)
        action, hidden = self.tokenizer.decode_step(latent, self.touch_embedding(td), hidden)
        td.set(Keys.ACTION, self.denormalize_actions(action))
        td.set(RDPKeys.HIDDEN, hidden.transpose(0, 1))  # (L, B, H) -> (B, L, H)
        td.set(Keys.PHASE, phase + 1)
        return td

    def due(self, td: TensorDict) -> torch.Tensor:
        """``(B,)`` bool: envs whose latent is due for a refresh (none held, or ``slow_every`` steps decoded)."""
        if RDPKeys.LATENT not in td.keys(True) or Keys.PHASE not in td.keys(True):
            return torch.ones(td.batch_size[0], dtype=torch.bool)
        return self._get(td, Keys.PHASE, ()) >= self.cfg.slow_every

    def forward(self, td: TensorDict) -> TensorDict:
        """One control step of ``td`` (batch ``(B,)``): refresh the due envs' latents, then decode."""
        if td.batch_dims != 1:
            raise ValueError(f"td: expected batch_size (B,), got {tuple(td.batch_size)}")
        due = self.due(td)
        if due.all():
            self.slow_step(td)
        elif due.any():
            fresh = self.slow_step(td.select(*self.in_keys[:-3], strict=False)[due])
            latent, phase = td.get(RDPKeys.LATENT).clone(), td.get(Keys.PHASE).clone()
            latent[due], phase[due] = fresh.get(RDPKeys.LATENT), fresh.get(Keys.PHASE)
            td.set(RDPKeys.LATENT, latent)
            td.set(Keys.PHASE, phase)
        return self.fast_step(td)

    # --- training passes (the losses call them) ---------------------------------------------
    def tokenizer_pass(self, td: TensorDict, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """Stage 1: encode the demonstrated chunk, sample the posterior, decode it with the chunk's
        touch (``RDPKeys.TACTILE_CHUNK``, raw frames, embedded by the PCA here). Returns the
        normalized ``target`` and ``actions`` ``(B, 16, 18)``, ``mu``, ``log_var``."""
        target = self.normalize_actions(self._get(td, Keys.ACTION_CHUNK, (HORIZON, STATE_DIM)))
        frames = self._get(td, RDPKeys.TACTILE_CHUNK, (HORIZON, self.pca.num_fingers, self.pca.taxels, 3))
        touch = self.pca.embed(frames)  # (B, 16, F, N, 3) -> (B, 16, F * D)
        mu, log_var = self.tokenizer.encode(target)
        actions = self.tokenizer.decode(sample_style(mu, log_var, generator), touch)
        return {"target": target, "actions": actions, "mu": mu, "log_var": log_var}

    def diffusion_targets(self, td: TensorDict) -> torch.Tensor:
        """Stage 2's clean samples: the frozen AT's posterior means of the demonstrated chunk,
        normalized, ``(B, S, C)``; no gradient reaches the AT."""
        with torch.no_grad():
            mu, _ = self.tokenizer.encode(self.normalize_actions(self._get(td, Keys.ACTION_CHUNK, (HORIZON, STATE_DIM))))
        return self.diffusion.normalize(mu)
