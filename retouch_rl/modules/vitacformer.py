"""ViTacFormer, the paper's ACT-style visuo-tactile baseline [SPEC 9; paper App. B "ViTacFormer"].

What App. B gives: 16-frame histories of proprio and of touch, where a frame's touch is each
finger's 3-D resultant force and its temporal difference (30-d for five fingers); two-way
cross-attention between touch and vision in the encoder; a future-touch branch that predicts the
next 16 frames of the same 30-d signal and whose tokens condition the action Transformer; a
16-step chunk of absolute joint targets. Where App. B is silent the model is ACT's (Zhao et al.
2023): a CVAE style latent ``z`` over the action chunk at training (``z = 0`` at inference), learned
action queries in a DETR-style decoder, L1 on normalized actions plus 10 x KL.

One pass, in paper order (each step one function; all but the first are ``ViTacFormerPolicy`` methods):

| step | function | shapes |
|---|---|---|
| touch signal | ``tactile_features`` | ``(..., T, F, N, 3) -> (..., T, 6F)`` |
| style latent (training) | ``encode_style``, ``sample_style`` | chunk ``(B, 16, 18)`` -> ``mu, log_var`` ``(B, Z)`` |
| tokens | ``embed_observation`` | context ``(B, 2 + 16 + V*P, D)``, touch ``(B, 16, D)`` |
| encoder | ``CrossModalLayer`` x ``encoder_layers`` | both token sets, two-way cross-attention |
| future touch | ``predict_future_touch`` | memory -> ``(B, 16, 6F)`` normalized |
| actions | ``decode_actions`` | memory + future-touch tokens -> ``(B, 16, 18)`` normalized |

The context set is ``[z, task, proprio history (16), image tokens (V*P)]``; the images are
tokenized by the project's ``image_tokenizer``, as ReTouch's are. Normalization (``set_normalization``):
actions and proprio with the dataset's ``action_*``/``proprio_*`` statistics, the touch features
with their own ``touch_*`` statistics (``data/history_windows.touch_stats``). The objective is
``objectives/vitacformer_loss.py``; the training windows ``data/history_windows.py``.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from torch import nn

from retouch_rl.baseline_signals import HISTORY_FRAMES, ViTacKeys, touch_dim
from retouch_rl.layout import TactileLayout, builtin_layout
from retouch_rl.modules.configuration import BaselineConfig, PolicyConfig
from retouch_rl.modules.image_tokenizers import image_tokenizer
from retouch_rl.schema import HORIZON, STATE_DIM, STD_FLOOR, Keys, check_tensor


# --- configuration --------------------------------------------------------------------------
@dataclass
class ViTacFormerConfig(BaselineConfig):
    """Every hyper-parameter of ViTacFormer; defaults are the ``small`` preset (the shared vision and
    task fields are ``BaselineConfig``'s; the image tokenizer is ``dim`` wide)."""

    LABEL: ClassVar[str] = "vitacformer"

    # Transformer sizes (ACT's names: encoder over the observation, decoder of the action queries).
    dim: int = 128
    heads: int = 4
    mlp: int = 512
    encoder_layers: int = 2
    decoder_layers: int = 3
    future_layers: int = 2  # decoder layers of the future-touch branch (App. B gives no size)
    style_layers: int = 2  # layers of the CVAE style encoder
    latent_dim: int = 16
    dropout: float = 0.1
    # Future touch: the branch reads the ground truth for this many updates, then its own prediction.
    teacher_forcing_steps: int = 5000

    def validate(self) -> None:
        super().validate()
        for field in ("dim", "heads", "mlp", "encoder_layers", "decoder_layers", "future_layers", "style_layers",
                      "latent_dim"):
            if getattr(self, field) < 1:
                raise ValueError(f"vitacformer.{field}: expected an integer >= 1, got {getattr(self, field)}")
        if self.dim % self.heads:
            raise ValueError(f"vitacformer.heads: expected a divisor of dim={self.dim}, got {self.heads}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"vitacformer.dropout: expected 0 <= dropout < 1, got {self.dropout}")
        if self.teacher_forcing_steps < 0:
            raise ValueError(f"vitacformer.teacher_forcing_steps: expected >= 0, got {self.teacher_forcing_steps}")
        self.vision_config()

    def vision_config(self) -> PolicyConfig:
        """The shared image tokenizer's ``PolicyConfig``, ``dim`` wide."""
        return self.image_config(self.dim)

    @property
    def image_tokens(self) -> int:
        return len(self.views) * self.vision_config().tokens_per_view


VITAC_PRESETS: dict[str, ViTacFormerConfig] = {
    "tiny": ViTacFormerConfig(name="tiny", image_size=32, patch_size=16, dim=32, heads=2, mlp=64, encoder_layers=1,
                              decoder_layers=1, future_layers=1, style_layers=1, latent_dim=8, dropout=0.0,
                              teacher_forcing_steps=20),
    "small": ViTacFormerConfig(),
    # App. B gives no sizes: ACT's (4 encoder / 7 decoder layers, width 512, 8 heads, FFN 3200, z 32,
    # dropout 0.1) with the ReTouch paper preset's vision (224 px, patch 14).
    "paper": ViTacFormerConfig(name="paper", image_size=224, patch_size=14, dim=512, heads=8, mlp=3200,
                               encoder_layers=4, decoder_layers=7, future_layers=4, style_layers=4, latent_dim=32,
                               dropout=0.1, teacher_forcing_steps=10000),
}
ViTacFormerConfig.PRESETS = VITAC_PRESETS


# --- encoder layer --------------------------------------------------------------------------
class CrossModalLayer(nn.Module):
    """One encoder layer over two token sets: two-way cross-attention, then each set's own
    self-attention and MLP (pre-norm).

    ``(context (B, Lc, D), touch (B, Lt, D)) -> same shapes``. Both cross-attentions read the
    layer's input states, so neither direction sees the other's update first.
    """

    def __init__(self, dim: int, heads: int, mlp: int, dropout: float) -> None:
        super().__init__()
        self.norm_context, self.norm_touch = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.context_from_touch = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)
        self.touch_from_context = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)
        self.context_self = _encoder_layer(dim, heads, mlp, dropout)
        self.touch_self = _encoder_layer(dim, heads, mlp, dropout)

    def forward(self, context: torch.Tensor, touch: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        c, t = self.norm_context(context), self.norm_touch(touch)
        context = context + self.context_from_touch(c, t, t, need_weights=False)[0]
        touch = touch + self.touch_from_context(t, c, c, need_weights=False)[0]
        return self.context_self(context), self.touch_self(touch)


def _encoder_layer(dim: int, heads: int, mlp: int, dropout: float) -> nn.TransformerEncoderLayer:
    return nn.TransformerEncoderLayer(dim, heads, mlp, dropout, batch_first=True, norm_first=True)


def _decoder_layer(dim: int, heads: int, mlp: int, dropout: float) -> nn.TransformerDecoderLayer:
    return nn.TransformerDecoderLayer(dim, heads, mlp, dropout, batch_first=True, norm_first=True)


def _decode(layers: nn.ModuleList, queries: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
    for layer in layers:
        queries = layer(queries, memory)
    return queries


def sample_style(mu: torch.Tensor, log_var: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
    """``z = mu + exp(log_var / 2) * eps``, ``eps`` drawn on the CPU by ``generator`` (reparameterized)."""
    eps = torch.randn(mu.shape, generator=generator).to(mu.device, mu.dtype)
    return mu + (0.5 * log_var).exp() * eps


# --- policy ---------------------------------------------------------------------------------
class ViTacFormerPolicy(TensorDictModuleBase):
    """ViTacFormer as a TensorDict module; ``forward`` is ``full_pass`` (inference, ``z = 0``).

    Reads ``(Keys.IMAGES, view)`` ``(B, H, W, 3)`` uint8, ``Keys.TASK_ID`` ``(B,)``,
    ``ViTacKeys.PROPRIO_HISTORY`` ``(B, 16, 18)`` rad and ``ViTacKeys.TOUCH_HISTORY`` ``(B, 16, 6F)``
    (raw ``tactile_features``); writes ``Keys.CHUNK`` ``(B, 16, 18)`` absolute joint targets and
    ``ViTacKeys.PREDICTED_TOUCH`` ``(B, 16, 6F)`` (normalized). Training goes through ``train_pass``
    (the loss calls it). ``train_updates`` counts the loss's training calls, so the teacher-forcing
    schedule is saved and resumed with the weights.
    """

    FAMILY = "vitacformer"  # the name exports, checkpoints and the train recipe's ``policy=`` use
    # What the deployed policy reads besides the schema's observations: the env adds them
    # (``envs/torchrl_env.observation_transforms``), as HistoryWindows holds them in training.
    observation_keys = (ViTacKeys.PROPRIO_HISTORY, ViTacKeys.TOUCH_HISTORY)

    def __init__(self, cfg: ViTacFormerConfig | None = None, layout: TactileLayout | None = None) -> None:
        super().__init__()
        self.cfg = cfg = cfg if cfg is not None else ViTacFormerConfig.preset("small")
        self.layout = layout if layout is not None else builtin_layout()
        self.touch_dim = touch_dim(self.layout.num_fingers)
        self.in_keys = [(Keys.IMAGES, v) for v in cfg.views] + [Keys.TASK_ID, ViTacKeys.PROPRIO_HISTORY,
                                                                  ViTacKeys.TOUCH_HISTORY]
        self.out_keys = [Keys.CHUNK, ViTacKeys.PREDICTED_TOUCH]
        d, k = cfg.dim, self.touch_dim
        self.images = image_tokenizer(cfg.vision_config())
        self.task = nn.Embedding(cfg.num_tasks, d)
        self.proprio_in, self.touch_in = nn.Linear(STATE_DIM, d), nn.Linear(k, d)
        self.history_pos = nn.Parameter(torch.randn(HISTORY_FRAMES, d) * 0.02)
        self.latent_in = nn.Linear(cfg.latent_dim, d)
        # CVAE style encoder over [CLS, proprio_t, a_t .. a_{t+15}], as ACT's.
        self.style_cls = nn.Parameter(torch.randn(1, 1, d) * 0.02)
        self.style_proprio, self.style_action = nn.Linear(STATE_DIM, d), nn.Linear(STATE_DIM, d)
        self.style_pos = nn.Parameter(torch.randn(2 + HORIZON, d) * 0.02)
        h, m, p = cfg.heads, cfg.mlp, cfg.dropout
        self.style_layers = nn.ModuleList(_encoder_layer(d, h, m, p) for _ in range(cfg.style_layers))
        self.style_out = nn.Linear(d, 2 * cfg.latent_dim)
        self.encoder = nn.ModuleList(CrossModalLayer(d, h, m, p) for _ in range(cfg.encoder_layers))
        self.encoder_norm = nn.LayerNorm(d)
        # Future-touch branch: 16 queries read the encoder memory; its 16 predicted frames become tokens.
        self.future_queries = nn.Parameter(torch.randn(HORIZON, d) * 0.02)
        self.future_layers = nn.ModuleList(_decoder_layer(d, h, m, p) for _ in range(cfg.future_layers))
        self.future_out = nn.Linear(d, k)
        self.future_in = nn.Linear(k, d)
        self.future_pos = nn.Parameter(torch.randn(HORIZON, d) * 0.02)
        # Action decoder: 16 queries read the memory and the future-touch tokens.
        self.action_queries = nn.Parameter(torch.randn(HORIZON, d) * 0.02)
        self.action_layers = nn.ModuleList(_decoder_layer(d, h, m, p) for _ in range(cfg.decoder_layers))
        self.action_out = nn.Linear(d, STATE_DIM)
        for name, dim in (("action", STATE_DIM), ("proprio", STATE_DIM), ("touch", k)):
            self.register_buffer(f"{name}_mean", torch.zeros(dim))
            self.register_buffer(f"{name}_std", torch.ones(dim))
        self.register_buffer("train_updates", torch.zeros((), dtype=torch.long))

    # --- normalization ----------------------------------------------------------------------
    def set_normalization(self, stats: Mapping[str, Any] | Any, touch: Mapping[str, Any]) -> None:
        """``stats``: the dataset's ``DatasetStats`` (or a mapping) with ``action_*``/``proprio_*``
        ``(18,)`` mean/std; ``touch``: ``touch_mean``/``touch_std`` ``(6F,)`` (``touch_stats``).
        Stds are floored at ``STD_FLOOR``, as ReTouch's are."""
        entries = ((stats, "action", STATE_DIM), (stats, "proprio", STATE_DIM), (touch, "touch", self.touch_dim))
        for source, name, dim in entries:
            for part in ("mean", "std"):
                key = f"{name}_{part}"
                if key not in source.keys():
                    raise ValueError(f"stats: missing {key}, expected shape ({dim},)")
                value = check_tensor(key, torch.as_tensor(source[key], dtype=torch.float32), (dim,), batch_dims=0)
                if part == "std":
                    if (value < 0).any():
                        raise ValueError(f"{key}: expected values >= 0, got {value.tolist()}")
                    value = value.clamp_min(STD_FLOOR)
                getattr(self, key).copy_(value)

    def normalize_actions(self, actions: torch.Tensor) -> torch.Tensor:
        return (actions - self.action_mean) / self.action_std

    def denormalize_actions(self, chunk: torch.Tensor) -> torch.Tensor:
        return chunk * self.action_std + self.action_mean

    def normalize_proprio(self, proprio: torch.Tensor) -> torch.Tensor:
        return (proprio - self.proprio_mean) / self.proprio_std

    def normalize_touch(self, touch: torch.Tensor) -> torch.Tensor:
        return (touch - self.touch_mean) / self.touch_std

    def parameter_groups(self) -> dict[str, list[nn.Parameter]]:
        """``vision`` (the image tokenizer; App. B trains it at 1e-5) and ``policy`` (the rest, 1e-4)."""
        vision = {id(p) for p in self.images.parameters()}
        return {"vision": list(self.images.parameters()),
                "policy": [p for p in self.parameters() if id(p) not in vision]}

    # --- one pass, in paper order -----------------------------------------------------------
    def encode_style(self, actions: torch.Tensor, proprio: torch.Tensor,
                     mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """CVAE posterior: normalized chunk ``(B, 16, 18)``, normalized ``proprio_t`` ``(B, 18)`` and the
        chunk's valid steps ``(B, 16)`` -> ``mu, log_var`` ``(B, Z)``; padded steps are not attended."""
        b = actions.shape[0]
        x = torch.cat([self.style_cls.expand(b, -1, -1), self.style_proprio(proprio)[:, None],
                       self.style_action(actions)], 1) + self.style_pos  # (B, 2 + 16, D)
        pad = torch.cat([torch.zeros(b, 2, dtype=torch.bool, device=mask.device), ~mask.bool()], 1)
        for layer in self.style_layers:
            x = layer(x, src_key_padding_mask=pad)
        return self.style_out(x[:, 0]).chunk(2, -1)

    def embed_observation(self, images: Mapping[str, torch.Tensor], task_id: torch.Tensor, proprio: torch.Tensor,
                          touch: torch.Tensor, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Normalized histories ``(B, 16, 18)``, ``(B, 16, 6F)`` and ``z`` ``(B, Z)`` -> the context set
        ``[z, task, proprio history, images]`` ``(B, 2 + 16 + V*P, D)`` and the touch set ``(B, 16, D)``."""
        if task_id.min() < 0 or task_id.max() >= self.cfg.num_tasks:
            raise ValueError(f"task_id: expected values in [0, {self.cfg.num_tasks}) (vitacformer.num_tasks), "
                             f"got {task_id.tolist()}")
        context = torch.cat([self.latent_in(z)[:, None], self.task(task_id.long())[:, None],
                             self.proprio_in(proprio) + self.history_pos, self.images(images)], 1)
        return context, self.touch_in(touch) + self.history_pos

    def encode(self, context: torch.Tensor, touch: torch.Tensor) -> torch.Tensor:
        """The cross-modal encoder; returns the memory ``(B, Lc + 16, D)``, context tokens first."""
        for layer in self.encoder:
            context, touch = layer(context, touch)
        return self.encoder_norm(torch.cat([context, touch], 1))

    def predict_future_touch(self, memory: torch.Tensor) -> torch.Tensor:
        """The future-touch branch: memory -> the normalized touch of ``t+1 .. t+16``, ``(B, 16, 6F)``."""
        queries = self.future_queries.expand(memory.shape[0], -1, -1)
        return self.future_out(_decode(self.future_layers, queries, memory))

    def decode_actions(self, memory: torch.Tensor, future_touch: torch.Tensor) -> torch.Tensor:
        """Action queries over ``[memory, future-touch tokens]`` -> normalized chunk ``(B, 16, 18)``.
        ``future_touch`` ``(B, 16, 6F)`` is normalized: the ground truth while teacher-forced, else
        the branch's prediction (gradients of the action loss reach the branch through it)."""
        tokens = self.future_in(future_touch) + self.future_pos
        queries = self.action_queries.expand(memory.shape[0], -1, -1)
        return self.action_out(_decode(self.action_layers, queries, torch.cat([memory, tokens], 1)))

    # --- training and inference -------------------------------------------------------------
    def normalized_inputs(self, td: TensorDict) -> tuple[dict, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Checked, normalized inputs: images, task ids, proprio ``(B, 16, 18)``, touch ``(B, 16, 6F)``."""
        keys = td.keys(True)
        for key, shape in ((ViTacKeys.PROPRIO_HISTORY, (HISTORY_FRAMES, STATE_DIM)),
                           (ViTacKeys.TOUCH_HISTORY, (HISTORY_FRAMES, self.touch_dim)), (Keys.TASK_ID, ())):
            if key not in keys:
                raise ValueError(f"{key}: missing, expected shape (B, {', '.join(map(str, shape))})")
        proprio = check_tensor(ViTacKeys.PROPRIO_HISTORY, td.get(ViTacKeys.PROPRIO_HISTORY),
                               (HISTORY_FRAMES, STATE_DIM), batch_dims=1)
        touch = check_tensor(ViTacKeys.TOUCH_HISTORY, td.get(ViTacKeys.TOUCH_HISTORY),
                             (HISTORY_FRAMES, self.touch_dim), batch_dims=1)
        task_id = check_tensor(Keys.TASK_ID, td.get(Keys.TASK_ID), (), batch_dims=1)
        images = {}
        for v in self.cfg.views:
            if (Keys.IMAGES, v) not in keys:
                raise ValueError(f"images/{v}: missing view, expected (B, H, W, 3) uint8 for views "
                                 f"{list(self.cfg.views)}")
            images[v] = td.get((Keys.IMAGES, v))
        return images, task_id, self.normalize_proprio(proprio), self.normalize_touch(touch)

    def train_pass(self, td: TensorDict, actions: torch.Tensor, mask: torch.Tensor, future_touch: torch.Tensor | None,
                   generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """Training pass with the CVAE posterior. ``actions`` ``(B, 16, 18)`` and ``future_touch``
        ``(B, 16, 6F)`` are normalized; ``future_touch=None`` conditions the decoder on the branch's
        own prediction (after teacher forcing, and for validation). Returns normalized ``actions``,
        ``future_touch`` predictions, ``mu`` and ``log_var``."""
        images, task_id, proprio, touch = self.normalized_inputs(td)
        mu, log_var = self.encode_style(actions, proprio[:, -1], mask)
        z = sample_style(mu, log_var, generator)
        memory = self.encode(*self.embed_observation(images, task_id, proprio, touch, z))
        predicted = self.predict_future_touch(memory)
        chunk = self.decode_actions(memory, predicted if future_touch is None else future_touch)
        return {"actions": chunk, "future_touch": predicted, "mu": mu, "log_var": log_var}

    def full_pass(self, td: TensorDict, *, validate: bool = True) -> TensorDict:
        """Inference (``z = 0``, the decoder reads the predicted touch). Writes ``Keys.CHUNK`` (absolute
        joint targets, rad) and ``ViTacKeys.PREDICTED_TOUCH``; ``td`` has batch size ``(B,)``.
        ``validate`` is accepted for the collectors' call (``MultiRatePolicy``); the inputs are always checked."""
        if td.batch_dims != 1:
            raise ValueError(f"td: expected batch_size (B,), got {tuple(td.batch_size)}")
        images, task_id, proprio, touch = self.normalized_inputs(td)
        z = proprio.new_zeros(proprio.shape[0], self.cfg.latent_dim)
        with self._autocast():
            memory = self.encode(*self.embed_observation(images, task_id, proprio, touch, z))
            predicted = self.predict_future_touch(memory)
            chunk = self.decode_actions(memory, predicted)
        td.set(Keys.CHUNK, self.denormalize_actions(chunk.float()))
        td.set(ViTacKeys.PREDICTED_TOUCH, predicted.float())
        return td

    # --- deployment -------------------------------------------------------------------------
    def set_inference(self, precision: str = "fp32", compile: str = "none") -> ViTacFormerPolicy:
        """Deployment precision of ``full_pass`` (``policy_compile.inference_dtype``: auto | bf16 |
        fp32; outputs stay float32). It runs eagerly: ``compile`` must be ``none``."""
        from retouch_rl.modules.policy_compile import InferenceOptions, inference_dtype

        InferenceOptions(precision, compile)
        if compile != "none":
            raise ValueError(f"compile: ViTacFormer runs eagerly; expected none, got {compile!r}")
        self._inference_dtype = inference_dtype(precision, self.action_mean.device)
        return self

    def _autocast(self):
        dtype = getattr(self, "_inference_dtype", None)
        return torch.autocast(self.action_mean.device.type, dtype=dtype or torch.float32, enabled=dtype is not None)

    def export_deployable(self, path) -> Any:
        """Every weight and statistic to ``path/`` as ``model.safetensors`` + ``config.json`` (the
        family, config, hand and sha256), in ``ReTouchPolicy``'s format (``modules/policy_export.py``)."""
        from retouch_rl.modules.policy_export import write_export

        return write_export(path, self.state_dict(), self.cfg.to_dict(), self.layout, self.FAMILY)

    @classmethod
    def load_deployable(cls, path, layout: TactileLayout | None = None) -> ViTacFormerPolicy:
        """The policy ``export_deployable`` wrote, in eval mode; both files are checked against the
        sha256 ``config.json`` carries, and every failure names the file."""
        from retouch_rl.modules.policy_export import load_baseline_export

        return load_baseline_export(cls, ViTacFormerConfig.from_stored, path, layout, "a ViTacFormer").eval()

    def forward(self, td: TensorDict) -> TensorDict:
        return self.full_pass(td)
