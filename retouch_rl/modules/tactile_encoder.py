"""The Tactile-Patch Encoder (TPE) [SPEC 2; paper 3.2, App. A.2].

Paper order, one function per equation:

1. ``normalize``: per-axis normalization with training-set statistics;
2. ``patch_statistics`` (``tactile_descriptors``): soft contact gating and the 8-number descriptor;
3. ``embed_patches``: SiLU MLP 8 -> hidden -> D, plus finger-identity and patch-position embeddings;
4. ``pool_patches``: log-area-biased attention pooling + LayerNorm -> one token per finger;
5. ``observed_tokens``: learned scalar pooling of the 9 history frames, the current frame kept apart,
   history/current type embeddings -> 10 observed tokens;
6. ``future_tokens``: hindsight mode, 16 future frames -> 4 segments of 4 steps -> 20 tokens.

Shapes: a tactile frame is ``(F, N, 3)`` = ``(5, 120, 3)`` for the built-in layout.
``frame_tokens``: ``(B, T, F, N, 3)`` -> ``(B, T, F, D)`` or ``(B, F, N, 3)`` -> ``(B, F, D)``;
``observed_tokens``: ``(B, 10, F, N, 3)`` -> ``(B, 2F, D)`` (F pooled-history tokens, then F current);
``future_tokens``: ``(B, 16, F, N, 3)`` -> ``(B, 4F, D)``, segment-major (segment 0's F fingers first).
"""
from __future__ import annotations

import dataclasses
import json
import warnings
from dataclasses import dataclass
from pathlib import Path

import torch
from safetensors.torch import save_file
from tensordict.nn import TensorDictModule
from torch import nn

from retouch_rl.atomic import atomic_path
from retouch_rl.integrity import DIGEST_KEY, load_state_checked, read_verified_safetensors, safetensors_digest
from retouch_rl.layout import TactileLayout, builtin_layout
from retouch_rl.modules.tactile_descriptors import DESCRIPTOR_DIM, PatchStatistics, patch_statistics
from retouch_rl.modules.taxel_normalization import TaxelNormalization
from retouch_rl.schema import FORCE_AXES, HISTORY, HORIZON, SEGMENT, Keys, check_tensor

_PRESETS = {
    # name: (descriptor MLP hidden width, token width D)
    "tiny": (16, 32),
    "small": (64, 128),
    "paper": (256, 1024),
}


@dataclass
class TPEConfig:
    """Widths and gating constants of the encoder.

    ``theta_c`` is 1.0 for policy training and 0.5 for encoder pretraining (the pretraining config
    sets it); ``gamma_c`` and ``eps`` are the paper's. ``finger_embedding``/``patch_embedding``
    switch the identity embeddings (used by tests and ablations).
    """

    dim: int = 128  # D, width of every output token
    hidden: int = 64  # hidden width of the descriptor MLP
    theta_c: float = 1.0
    gamma_c: float = 0.5
    eps: float = 1e-6
    finger_embedding: bool = True
    patch_embedding: bool = True
    history: int = HISTORY  # frames in an observed window (9 history + current)
    horizon: int = HORIZON  # future frames in hindsight mode
    segment: int = SEGMENT  # future frames per segment
    init_std: float = 0.02
    validate: bool = True  # check shapes and finiteness of every input

    @classmethod
    def preset(cls, name: str, **overrides) -> TPEConfig:
        """``tiny`` (tests), ``small`` (CPU default) or ``paper`` (8 -> 256 -> 1024)."""
        if name not in _PRESETS:
            raise ValueError(f"TPEConfig.preset: unknown preset {name!r}; expected one of {sorted(_PRESETS)}")
        hidden, dim = _PRESETS[name]
        return cls(**{"hidden": hidden, "dim": dim, **overrides})

    def __post_init__(self) -> None:
        if self.horizon % self.segment:
            raise ValueError(f"TPEConfig: horizon {self.horizon} must be a multiple of segment {self.segment}")
        if self.history < 2:
            raise ValueError(f"TPEConfig: history must be >= 2 (history frames + current), got {self.history}")
        if self.gamma_c <= 0 or self.eps <= 0:
            raise ValueError(f"TPEConfig: gamma_c and eps must be > 0, got {self.gamma_c}, {self.eps}")

    @property
    def num_segments(self) -> int:
        return self.horizon // self.segment


class TactilePatchEncoder(TaxelNormalization):
    """Structured tactile patch features: one token per finger per frame (see module docstring)."""

    patch_masks: torch.Tensor

    def __init__(self, cfg: TPEConfig | None = None, layout: TactileLayout | None = None) -> None:
        super().__init__()
        self.cfg = cfg = cfg if cfg is not None else TPEConfig.preset("small")
        self.layout = layout = layout if layout is not None else builtin_layout()
        F, P, D = layout.num_fingers, layout.num_patches, cfg.dim
        self.register_buffer("patch_masks", layout.patch_masks().float(), persistent=False)  # (F, P, N)

        self.descriptor_mlp = nn.Sequential(
            nn.Linear(DESCRIPTOR_DIM, cfg.hidden), nn.SiLU(), nn.Linear(cfg.hidden, D)
        )
        self.finger_embedding = nn.Parameter(torch.randn(F, D) * cfg.init_std) if cfg.finger_embedding else None
        self.patch_embedding = nn.Parameter(torch.randn(P, D) * cfg.init_std) if cfg.patch_embedding else None
        self.pool_score = nn.Linear(D, 1)  # g, the learned scalar projection
        self.norm = nn.LayerNorm(D)
        # Zero logits start as a plain mean; softmax keeps the pooled token a convex combination.
        self.history_logits = nn.Parameter(torch.zeros(cfg.history - 1))
        self.type_embedding = nn.Parameter(torch.randn(2, D) * cfg.init_std)  # 0: history, 1: current
        self.segment_logits = nn.Parameter(torch.zeros(cfg.segment))
        self.segment_embedding = nn.Parameter(torch.randn(cfg.num_segments, D) * cfg.init_std)

    @property
    def frame_shape(self) -> tuple[int, int, int]:
        return (self.layout.num_fingers, self.layout.taxels_per_finger, FORCE_AXES)

    @property
    def num_observed_tokens(self) -> int:
        return 2 * self.layout.num_fingers

    @property
    def num_future_tokens(self) -> int:
        return self.cfg.num_segments * self.layout.num_fingers

    # ---- one frame -> one token per finger -------------------------------------------------------
    def embed_patches(self, descriptor: torch.Tensor) -> torch.Tensor:
        """``h_p``: ``(..., F, P, 8) -> (..., F, P, D)``."""
        h = self.descriptor_mlp(descriptor)
        identity: torch.Tensor | float = 0.0  # finger + patch embeddings, summed on the small (F, P, D) table first
        if self.finger_embedding is not None:
            identity = identity + self.finger_embedding[:, None, :]
        if self.patch_embedding is not None:
            identity = identity + self.patch_embedding
        return h + identity

    def pool_patches(self, h: torch.Tensor, area: torch.Tensor) -> torch.Tensor:
        """``z = LN(sum_p softmax_p(g(SiLU(h_p)) + log(a_p + eps)) h_p)``: ``(..., F, P, D), (..., F, P) -> (..., F, D)``."""
        e = self.pool_score(nn.functional.silu(h)).squeeze(-1) + torch.log(area + self.cfg.eps)
        alpha = torch.softmax(e, dim=-1)
        return self.norm(torch.einsum("...p,...pd->...d", alpha, h))

    def frame_tokens(self, x: torch.Tensor, name: str = Keys.TACTILE) -> torch.Tensor:
        """Finger tokens of every frame: ``(B, T, F, N, 3) -> (B, T, F, D)`` or ``(B, F, N, 3) -> (B, F, D)``."""
        if self.cfg.validate:
            if x.ndim not in (4, 5):
                raise ValueError(
                    f"{name}: expected shape (B, T, {', '.join(map(str, self.frame_shape))}) or "
                    f"(B, {', '.join(map(str, self.frame_shape))}), got {tuple(x.shape)}"
                )
            check_tensor(name, x, self.frame_shape)
        return self._tokens(x)

    def _tokens(self, x: torch.Tensor) -> torch.Tensor:
        """Unchecked ``frame_tokens``: ``(..., F, N, 3) -> (..., F, D)``."""
        stats = self.statistics(x)
        return self.pool_patches(self.embed_patches(stats.descriptor()), stats.area)

    def statistics(self, x: torch.Tensor) -> PatchStatistics:
        """Patch statistics of normalized frames: ``(..., F, N, 3)`` -> fields ``(..., F, P[, 3])``."""
        return patch_statistics(self.normalize(x), self.patch_masks, self.cfg.theta_c, self.cfg.gamma_c, self.cfg.eps)

    # ---- temporal modes --------------------------------------------------------------------------
    def observed_tokens(self, window: torch.Tensor) -> torch.Tensor:
        """Observed tactile context ``T_t``: ``(B, 10, F, N, 3) -> (B, 2F, D)``, pooled history first."""
        if self.cfg.validate:
            check_tensor(Keys.TACTILE_WINDOW, window, (self.cfg.history, *self.frame_shape), batch_dims=1)
        z = self._tokens(window)  # (B, 10, F, D)
        weights = torch.softmax(self.history_logits, dim=0)
        history = torch.einsum("t,btfd->bfd", weights, z[:, :-1]) + self.type_embedding[0]
        current = z[:, -1] + self.type_embedding[1]
        return torch.cat([history, current], dim=1)

    def future_tokens(self, future: torch.Tensor) -> torch.Tensor:
        """Hindsight future-tactile tokens: ``(B, 16, F, N, 3) -> (B, 4F, D)``, segment-major."""
        if self.cfg.validate:
            check_tensor(Keys.FUTURE_TACTILE, future, (self.cfg.horizon, *self.frame_shape), batch_dims=1)
        z = self._tokens(future)  # (B, 16, F, D)
        B, _, F, D = z.shape
        z = z.reshape(B, self.cfg.num_segments, self.cfg.segment, F, D)
        weights = torch.softmax(self.segment_logits, dim=0)
        segments = torch.einsum("t,bstfd->bsfd", weights, z) + self.segment_embedding[:, None, :]
        return segments.reshape(B, self.cfg.num_segments * F, D)

    def forward(self, window: torch.Tensor) -> torch.Tensor:
        """Same as ``observed_tokens``."""
        return self.observed_tokens(window)

    # ---- weights for stage 2 ---------------------------------------------------------------------
    def metadata(self) -> dict[str, str]:
        return {
            "config": json.dumps(dataclasses.asdict(self.cfg), sort_keys=True),
            "layout": self.layout.name,
            "layout_fingerprint": self.layout.fingerprint(),
        }

    def save(self, path: str | Path) -> Path:
        """Write the encoder's weights and normalization (no heads) as safetensors, atomically, with
        the ``sha256`` of tensors and metadata in the header (``integrity.safetensors_digest``)."""
        path = Path(path)
        tensors = {k: v.detach().cpu().contiguous() for k, v in self.state_dict().items()}
        metadata = self.metadata()
        metadata[DIGEST_KEY] = safetensors_digest(tensors, metadata)
        with atomic_path(path, sole_writer=True) as tmp:  # a killed save's temp file goes first
            save_file(tensors, tmp, metadata=metadata)
        return path

    def load_pretrained(self, path: str | Path) -> TactilePatchEncoder:
        """Load weights written by ``save`` (or by ``TPEPretrainLoss.export_encoder``).

        The sha256 in the header is checked (a file without one loads with a warning); the layout
        must match; the gating constants stay this encoder's own (``theta_c`` differs between
        pretraining and policy training). Raises ``ValueError`` naming the file on any mismatch.
        """
        state, meta, verified = read_verified_safetensors(path)
        if not verified:
            warnings.warn(f"{path}: no sha256 in its header (written before checksums); loaded unverified", stacklevel=2)
        want = self.layout.fingerprint()
        if meta.get("layout_fingerprint") != want:
            raise ValueError(
                f"{path}: tactile layout fingerprint {meta.get('layout_fingerprint')!r} "
                f"({meta.get('layout')!r}) does not match this encoder's {want!r} ({self.layout.name!r})"
            )
        load_state_checked(self, state, path)
        return self


_MODES = {  # mode: (encoder method, default in key, default out key)
    "observed": ("observed_tokens", Keys.TACTILE_WINDOW, Keys.TACTILE_TOKENS),
    "future": ("future_tokens", Keys.FUTURE_TACTILE, Keys.FUTURE_TACTILE_TOKENS),
    "frame": ("frame_tokens", Keys.TACTILE, Keys.TACTILE_FRAME_TOKENS),
}


def tpe_module(encoder: TactilePatchEncoder, mode: str = "observed", in_key=None, out_key=None) -> TensorDictModule:
    """Wrap an encoder as a ``tensordict.nn.TensorDictModule`` with configurable keys.

    ``mode`` picks ``observed`` (default keys ``Keys.TACTILE_WINDOW`` -> ``Keys.TACTILE_TOKENS``),
    ``future`` (``Keys.FUTURE_TACTILE`` -> ``Keys.FUTURE_TACTILE_TOKENS``) or ``frame``
    (``Keys.TACTILE`` -> ``Keys.TACTILE_FRAME_TOKENS``).
    """
    if mode not in _MODES:
        raise ValueError(f"tpe_module: unknown mode {mode!r}; expected one of {sorted(_MODES)}")
    method, default_in, default_out = _MODES[mode]
    return TensorDictModule(
        encoder, in_keys=[in_key or default_in], out_keys=[out_key or default_out], method=method
    )


def history_window(frames: torch.Tensor, length: int = HISTORY) -> torch.Tensor:
    """The last ``length`` frames of an episode so far, oldest first: ``(T, ...) -> (length, ...)``.

    At an episode start (``T < length``) the missing history repeats the earliest frame [SPEC 1].
    """
    if frames.ndim < 1 or frames.shape[0] == 0:
        raise ValueError(f"frames: expected shape (T >= 1, ...), got {tuple(frames.shape)}")
    if frames.shape[0] >= length:
        return frames[-length:]
    pad = frames[:1].expand(length - frames.shape[0], *frames.shape[1:])
    return torch.cat([pad, frames], dim=0)
