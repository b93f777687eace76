"""Action experts, pi0-style: every layer attends jointly to the context cache and its own tokens [SPEC 3].

HAE and FAE are two ``ActionExpert`` instances (same architecture, separate parameters, each with its
own tactile encoder). Own tokens, in blocks (``attention_mask.py``)::

    [s_k (1) + observed tactile (10)] [20 tactile slots] [16 action tokens (x_t, t)] [aux queries]

The 20 slots hold the future-tactile tokens of the ground truth (HAE) or the foresight queries
``Q~`` (FAE). The latents ``Z`` are the residual stream at the slot positions after ``align_layer``
layers: the same space as the query embeddings, so a carried prefix can replace queries directly.

The token counts come from the tactile layout: ``F`` fingers give ``2F`` observed tactile tokens
and ``S = 4F`` slots (10 and 20 for the built-in five-finger hand).

Shapes: context ``k``/``v`` ``(B, L, Hkv, Lc, hd)``, ``valid`` ``(B, Lc)``; chunk state ``(B, 18)``
normalized; window ``(B, 10, F, N, 3)``; observed tactile ``(B, 2F, D)``; slots ``(B, S, D)``;
``x_t`` ``(B, 16, 18)``; ``t`` ``(B,)``.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict
from torch import nn

from retouch_rl.layout import TactileLayout, builtin_layout
from retouch_rl.modules.attention_mask import block_flags, block_mask, joint_mask
from retouch_rl.modules.baselines import CurrentFrameState, FlatTactileEncoder, HistoryTokenEncoder
from retouch_rl.modules.configuration import PolicyConfig
from retouch_rl.modules.context_backbone import TransformerLayer
from retouch_rl.modules.tactile_encoder import TactilePatchEncoder, TPEConfig
from retouch_rl.modules.taxel_normalization import TaxelNormalization
from retouch_rl.schema import FORCE_AXES, HORIZON, STATE_DIM


def time_embedding(t: torch.Tensor, dim: int, min_period: float = 4e-3, max_period: float = 4.0) -> torch.Tensor:
    """Sinusoidal embedding of the flow time (as pi0): ``(B,) -> (B, dim)``."""
    half = dim // 2
    fraction = torch.linspace(0.0, 1.0, half, device=t.device, dtype=torch.float32)
    period = min_period * (max_period / min_period) ** fraction
    angle = t.float()[:, None] * (2 * math.pi / period)
    return torch.cat([torch.sin(angle), torch.cos(angle)], dim=-1)


def tpe_config(cfg: PolicyConfig) -> TPEConfig:
    """The experts' encoder: the preset's descriptor MLP, tokens as wide as the expert.

    Stage 1 builds its encoder from this too, so its weights load into both experts.
    """
    return TPEConfig.preset(cfg.tpe_preset, dim=cfg.expert_dim, theta_c=cfg.theta_c)


def make_tactile_encoder(cfg: PolicyConfig, layout: TactileLayout | None) -> TaxelNormalization | None:
    """The tactile encoder of one expert, by variant."""
    kind = cfg.switches.tactile
    tpe_cfg = tpe_config(cfg)
    if kind == "tpe":  # ReTouchPolicy checks the window at its boundary: no second check per call
        return TactilePatchEncoder(dataclasses.replace(tpe_cfg, validate=False), layout)
    if kind == "flat":
        return FlatTactileEncoder(tpe_cfg, layout, hidden=cfg.flat_hidden)
    if kind == "history_token":
        return HistoryTokenEncoder(cfg.expert_dim, layout, hidden=cfg.flat_hidden)
    if kind == "state":
        return CurrentFrameState(layout)
    return None


@dataclass
class ExpertPass:
    """What one pass of an expert returns. ``velocity`` ``(B, 16, 18)`` or None; ``latents``
    ``(B, S, D)`` (slot states after ``align_layer`` layers); ``aux`` ``(B, 16, 3F)`` or None."""

    velocity: torch.Tensor | None
    latents: torch.Tensor
    aux: torch.Tensor | None = None


class ActionExpert(nn.Module):
    """One action expert (HAE or FAE). ``foresight_queries=True`` gives the FAE its learnable queries."""

    def __init__(self, cfg: PolicyConfig, layout: TactileLayout | None = None, foresight_queries: bool = True) -> None:
        super().__init__()
        self.cfg, d = cfg, cfg.expert_dim
        layout = layout if layout is not None else builtin_layout()
        self.num_fingers = layout.num_fingers
        self.tactile = make_tactile_encoder(cfg, layout)
        kind = cfg.switches.tactile
        self.num_observed = {"tpe": 2 * self.num_fingers, "flat": 2 * self.num_fingers, "history_token": 1}.get(kind, 0)
        state_in = STATE_DIM + (self.tactile.dim if isinstance(self.tactile, CurrentFrameState) else 0)
        self.state_proj = nn.Linear(state_in, d)
        self.num_slots = cfg.slots_for(self.num_fingers)
        self.queries = nn.Parameter(torch.randn(self.num_slots, d) * 0.02) if foresight_queries and self.num_slots else None
        self.action_in = nn.Linear(STATE_DIM, d)
        self.action_time = nn.Sequential(nn.Linear(d + cfg.time_embed_dim, d), nn.SiLU(), nn.Linear(d, d))
        self.action_pos = nn.Parameter(torch.randn(HORIZON, d) * 0.02)
        self.num_aux = cfg.switches.aux_force_queries
        if self.num_aux:
            self.aux_queries = nn.Parameter(torch.randn(self.num_aux, d) * 0.02)
            self.aux_head = nn.Linear(d, self.num_fingers * FORCE_AXES)
        self.layers = nn.ModuleList(
            TransformerLayer(d, cfg.expert_heads, cfg.kv_heads, cfg.head_dim, cfg.expert_mlp, cfg.norm_eps)
            for _ in range(cfg.num_layers)
        )
        self.final_norm = nn.LayerNorm(d, eps=cfg.norm_eps)
        self.velocity_head = nn.Linear(d, STATE_DIM)
        if foresight_queries:
            self._freeze_hindsight_parts()

    def _freeze_hindsight_parts(self) -> None:
        """The FAE never encodes future tactile: freeze its TPE copy's segment pooling, so every
        trainable parameter gets a gradient (DDP without ``find_unused_parameters``)."""
        for name in ("segment_logits", "segment_embedding"):
            param = getattr(self.tactile, name, None)
            if isinstance(param, nn.Parameter):
                param.requires_grad_(False)

    # --- token groups ---------------------------------------------------------------------------
    @property
    def num_prefix(self) -> int:
        """Tokens before the actions: state, observed tactile, slots."""
        return 1 + self.num_observed + self.num_slots

    def prefix_flags(self) -> torch.Tensor:
        return block_flags((1 + self.num_observed, True), (self.num_slots, True))

    def own_flags(self, with_aux: bool) -> torch.Tensor:
        aux = self.num_aux if with_aux else 0
        return block_flags((1 + self.num_observed, True), (self.num_slots, True), (HORIZON, True), (aux, True))

    @property
    def tactile_method(self) -> str | None:
        """The encoder method that reads the observed window (None without touch)."""
        return {"none": None, "state": "forward"}.get(self.cfg.switches.tactile, "observed_tokens")

    def encode_tactile(self, window: torch.Tensor | None) -> torch.Tensor | None:
        """The observed window's part of the prefix: ``(B, 10, F, N, 3) ->`` ``(B, 2F, D)`` tokens
        (``tpe``, ``flat``), ``(B, 1, D)`` (``history_token``), ``(B, F*N*3)`` state features
        (``state``), or None without touch."""
        method = self.tactile_method
        return None if method is None else getattr(self.tactile, method)(window)

    def prefix_tokens(self, state: torch.Tensor, window: torch.Tensor | None, slots: torch.Tensor | None) -> torch.Tensor:
        """``[s_k, observed tactile, slots]``: ``(B, 18), (B, 10, F, N, 3), (B, S, D) -> (B, Np, D)``."""
        return self.prefix_from_tactile(state, self.encode_tactile(window), slots)

    def prefix_from_tactile(self, state: torch.Tensor, tactile: torch.Tensor | None,
                            slots: torch.Tensor | None) -> torch.Tensor:
        """``prefix_tokens`` with the window already encoded (``encode_tactile``)."""
        reads_tactile = self.num_observed or self.cfg.switches.tactile == "state"
        if reads_tactile and tactile is None:
            raise ValueError(f"tactile_window: variant {self.cfg.variant!r} reads touch, got none")
        if self.num_slots and slots is None:
            raise ValueError(f"slots: expected ({self.num_slots}, {self.cfg.expert_dim}) queries or latents, got none")
        if tactile is not None and self.cfg.switches.tactile == "state":
            state = torch.cat([state, tactile], dim=-1)
        tokens = [self.state_proj(state)[:, None]]
        if tactile is not None and self.num_observed:
            tokens.append(tactile)
        if slots is not None and self.num_slots:
            tokens.append(slots)
        return torch.cat(tokens, dim=1)

    def action_tokens(self, x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """Noisy actions with flow-time conditioning: ``(B, 16, 18), (B,) -> (B, 16, D)``."""
        a = self.action_in(x_t)
        tau = time_embedding(t, self.cfg.time_embed_dim).to(a.dtype)[:, None].expand(-1, a.shape[1], -1)
        return self.action_time(torch.cat([a, tau], dim=-1)) + self.action_pos

    # --- passes -----------------------------------------------------------------------------------
    def run_layers(self, x, past: list[tuple[torch.Tensor, torch.Tensor]], mask, tap: int | None = None):
        """All layers over tokens ``x`` ``(B, N, D)`` whose keys extend ``past[l]`` (``(B, Hkv, Lp, hd)``).

        Returns the final states, this pass's own per-layer ``(k, v)`` and the states after ``tap``
        layers (or None).
        """
        own, tapped = [], None
        for i, layer in enumerate(self.layers):
            x, kv = layer(x, mask, past[i])
            own.append(kv)
            if tap is not None and i + 1 == tap:
                tapped = x
        return x, own, tapped

    @staticmethod
    def context_kv(context: TensorDict) -> list[tuple[torch.Tensor, torch.Tensor]]:
        k, v = context["k"], context["v"]
        return [(k[:, i], v[:, i]) for i in range(k.shape[1])]

    def forward(self, context, state, window, slots, x_t, t, with_aux: bool = False) -> ExpertPass:
        """Training pass over all own tokens at once (the directional mask keeps it exact)."""
        tokens = [self.prefix_tokens(state, window, slots), self.action_tokens(x_t, t)]
        if with_aux and self.num_aux:
            tokens.append(self.aux_queries.expand(state.shape[0], -1, -1))
        x = torch.cat(tokens, 1)
        mask = joint_mask(block_mask(self.own_flags(with_aux).to(x.device)), context["valid"])
        x, _, tapped = self.run_layers(x, self.context_kv(context), mask, tap=self.cfg.align_layer)
        x = self.final_norm(x)
        p, s = self.num_prefix, self.num_slots
        aux = self.aux_head(x[:, p + HORIZON :]) if with_aux and self.num_aux else None
        latents = tapped[:, p - s : p]
        return ExpertPass(self.velocity_head(x[:, p : p + HORIZON]), latents, aux)

    def encode_prefix(self, context: TensorDict, prefix: torch.Tensor):
        """Prefix pass (no actions): returns the latents ``(B, S, D)`` and, per layer, the keys/values
        ``[context; prefix]`` ``(B, Hkv, Lc + Np, hd)`` that every Euler step reuses."""
        ctx = self.context_kv(context)
        mask = joint_mask(block_mask(self.prefix_flags().to(prefix.device)), context["valid"])
        _, own, tapped = self.run_layers(prefix, ctx, mask, tap=self.cfg.align_layer)
        cache = [(torch.cat([ck, k], 2), torch.cat([cv, v], 2)) for (ck, cv), (k, v) in zip(ctx, own)]
        s = self.num_slots
        return tapped[:, prefix.shape[1] - s :], cache

    def cached_velocity(self, cache, valid: torch.Tensor, x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """Velocity from the 16 action tokens alone over a prefix cache: ``(B, 16, 18), (B,) -> (B, 16, 18)``.

        Action tokens see every context, prefix and action key, so the mask only drops context pads.
        """
        x = self.action_tokens(x_t, t)
        b = x.shape[0]
        pad = torch.ones(b, cache[0][0].shape[2] - valid.shape[1] + HORIZON, dtype=torch.bool, device=x.device)
        mask = torch.cat([valid, pad], 1)[:, None, None, :]  # (B, 1, 1, Lc + Np + 16)
        x, _, _ = self.run_layers(x, cache, mask)
        return self.velocity_head(self.final_norm(x))
