"""RDP's fast level: the Asymmetric Tokenizer (AT) [paper App. B; Xue et al. 2025, "Reactive Diffusion Policy"].

A VAE over action chunks whose two halves see different inputs: the encoder reads only the chunk
and compresses it into a short latent sequence; the decoder is a GRU that emits one action per
control step from that latent and the tactile embedding of the same step. At deployment the slow
level holds the latent fixed while the decoder keeps reading the latest touch, so the actions
react to contact at control rate. Written for this project after RDP's released model (a strided
1-D conv encoder, a diagonal-Gaussian posterior from a 1x1 conv, a 1x1 "post-quant" conv and a
GRU decoder); App. B gives no sizes, so the presets take RDP's (conv width 32, 16 posterior
channels, 4 post-quant channels, GRU width 32).

| step | function | shapes |
|---|---|---|
| encoder | ``encode`` | normalized chunk ``(B, 16, 18)`` -> ``mu, log_var`` ``(B, S, C)``, ``S = 16 / 2**layers`` |
| posterior sample | ``vitacformer.sample_style`` | ``z = mu + exp(log_var / 2) * eps`` |
| decoder condition | ``condition`` | ``z`` ``(B, S, C)`` -> ``(B, S * C')`` |
| decoder, whole chunk | ``decode`` | ``z``, touch ``(B, 16, K)`` -> normalized actions ``(B, 16, 18)`` |
| decoder, one step | ``decode_step`` | ``z``, touch ``(B, K)``, GRU state ``(L, B, H)`` -> ``(B, 18)``, new state |

The GRU is causal, so ``decode_step`` run 16 times equals ``decode``: training decodes the whole
chunk at once and deployment one step at a time, from the same weights.
"""
from __future__ import annotations

import torch
from torch import nn

from retouch_rl.schema import HORIZON, STATE_DIM, check_tensor

LOG_VAR_RANGE = (-30.0, 20.0)  # the posterior's log-variance clamp (RDP's diagonal Gaussian), so exp() stays finite


class AsymmetricTokenizer(nn.Module):
    """Conv encoder and tactile-conditioned GRU decoder over normalized 16 x 18 chunks.

    ``touch_dim`` is the decoder's per-step tactile width (``F * D`` PCA features); ``layers``
    stride-2 convolutions of width ``channels`` set the latent length ``S = 16 / 2**layers``;
    ``latent_channels`` is the posterior's width ``C`` (what the slow level diffuses);
    ``cond_channels`` the width ``C'`` of the post-quant conv the decoder reads.
    """

    def __init__(self, touch_dim: int, *, channels: int, layers: int, latent_channels: int, cond_channels: int,
                 gru_hidden: int, gru_layers: int) -> None:
        super().__init__()
        self.touch_dim, self.latent_channels = touch_dim, latent_channels
        self.latent_steps = HORIZON // 2**layers
        convs: list[nn.Module] = []
        for i in range(layers):
            convs += [nn.Conv1d(STATE_DIM if i == 0 else channels, channels, 5, stride=2, padding=2), nn.ReLU()]
        self.encoder = nn.Sequential(*convs)
        self.quant = nn.Conv1d(channels, 2 * latent_channels, 1)  # -> mu, log_var
        self.post_quant = nn.Conv1d(latent_channels, cond_channels, 1)
        self.gru = nn.GRU(self.latent_steps * cond_channels + touch_dim, gru_hidden, gru_layers, batch_first=True)
        self.action_out = nn.Linear(gru_hidden, STATE_DIM)
        self.gru_layers, self.gru_hidden = gru_layers, gru_hidden

    def encode(self, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Normalized chunk ``(B, 16, 18)`` -> posterior ``mu, log_var`` ``(B, S, C)``."""
        check_tensor("rdp tokenizer actions", actions, (HORIZON, STATE_DIM), batch_dims=1)
        h = self.encoder(actions.transpose(1, 2))  # (B, 18, 16) -> (B, channels, S)
        mu, log_var = self.quant(h).transpose(1, 2).chunk(2, -1)  # (B, S, 2C) -> 2 x (B, S, C)
        return mu, log_var.clamp(*LOG_VAR_RANGE)

    def condition(self, latent: torch.Tensor) -> torch.Tensor:
        """Latent ``(B, S, C)`` -> the decoder's per-chunk condition ``(B, S * C')``."""
        check_tensor("rdp latent", latent, (self.latent_steps, self.latent_channels), batch_dims=1)
        return self.post_quant(latent.transpose(1, 2)).flatten(1)

    def decode(self, latent: torch.Tensor, touch: torch.Tensor) -> torch.Tensor:
        """Latent ``(B, S, C)`` and the touch of each chunk step ``(B, 16, K)`` -> normalized actions
        ``(B, 16, 18)``; action ``k`` reads the touch of steps ``0 .. k`` only."""
        check_tensor("rdp decoder touch", touch, (HORIZON, self.touch_dim), batch_dims=1)
        cond = self.condition(latent)[:, None].expand(-1, touch.shape[1], -1)
        out, _ = self.gru(torch.cat([cond, touch], -1))  # (B, 16, H)
        return self.action_out(out)

    def decode_step(self, latent: torch.Tensor, touch: torch.Tensor,
                    hidden: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One control step: latent ``(B, S, C)``, this step's touch ``(B, K)`` and the GRU state
        ``(L, B, H)`` (zeros at the window's first step) -> normalized action ``(B, 18)``, new state."""
        check_tensor("rdp decoder touch", touch, (self.touch_dim,), batch_dims=1)
        x = torch.cat([self.condition(latent), touch], -1)[:, None]  # (B, 1, S * C' + K)
        out, hidden = self.gru(x, hidden)
        return self.action_out(out[:, 0]), hidden

    def initial_state(self, batch: int, device: torch.device | None = None) -> torch.Tensor:
        """The GRU state before a window's first step, ``(L, B, H)`` zeros."""
        return torch.zeros(self.gru_layers, batch, self.gru_hidden, device=device)
