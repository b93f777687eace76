"""Stage 1: pretraining the Tactile-Patch Encoder with patch-level heads [SPEC 2; paper 3.2, App. A.2].

From each finger token, three heads predict the patches' canonical contact-strength distribution
(cross entropy), their contact states (BCE, weight 0.5) and their contact-gated mean 3-D forces
(``L_force = L_active + 0.5 L_magnitude + 0.25 L_inactive``, Smooth-L1, active and inactive patches
averaged separately). The single-head variant (``heads="single_head"``) keeps only a force head with
one Smooth-L1 over all patches; its contact and distribution are derived from the predicted force.
After pretraining the heads are dropped: ``export_encoder`` writes the encoder alone.

Input: tactile frames ``(B, F, N, 3)`` or ``(B, K, F, N, 3)`` (e.g. two history and two future frames
per example) under ``Keys.TACTILE`` (see ``set_keys``). Targets come from the same frames.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import nn
from torch.nn import functional as F
from torchrl.objectives import LossModule

from retouch_rl.layout import TactileLayout
from retouch_rl.modules.masked_mean import masked_mean
from retouch_rl.modules.tactile_descriptors import PatchStatistics
from retouch_rl.modules.tactile_encoder import TactilePatchEncoder, TPEConfig
from retouch_rl.objectives.tactile_diagnostics import tactile_diagnostics
from retouch_rl.schema import Keys

HEADS = ("three_head", "single_head")


@dataclass
class TPEPretrainConfig:
    """Loss weights of stage 1 (configs/pretrain_tpe_loss/*.yaml); defaults are the paper's."""

    heads: str = "three_head"
    theta_c: float = 0.5  # contact threshold of the targets; the encoder gates with it too
    weight_distribution: float = 1.0
    weight_contact: float = 0.5
    weight_force: float = 1.0
    balanced_force: bool = True
    weight_active: float = 1.0
    weight_magnitude: float = 0.5
    weight_inactive: float = 0.25
    smooth_l1_beta: float = 1.0
    head_hidden: int = 0  # 0 = the token width D

    def __post_init__(self) -> None:
        if self.heads not in HEADS:
            raise ValueError(f"TPEPretrainConfig.heads: expected one of {HEADS}, got {self.heads!r}")

    @classmethod
    def single_head(cls, **overrides) -> TPEPretrainConfig:
        """The force-only ablation of the paper's App. C.2."""
        return cls(**{"heads": "single_head", "weight_distribution": 0.0, "weight_contact": 0.0,
                      "balanced_force": False, **overrides})


@dataclass
class PatchTargets:
    """Per-patch supervision of one or more frames, ``(..., F, P[, 3])``."""

    active: torch.Tensor  # y_p = 1(q_p > theta_c), bool
    distribution: torch.Tensor  # y_p q_p normalized over patches; uniform when no patch is active
    force: torch.Tensor  # contact-gated mean 3-D force


@dataclass
class PatchPredictions:
    """Head outputs; the single-head variant has no contact or distribution logits."""

    force: torch.Tensor  # (..., F, P, 3)
    contact_logits: torch.Tensor | None = None  # (..., F, P)
    distribution_logits: torch.Tensor | None = None  # (..., F, P)


def canonical_distribution(active: torch.Tensor, strength: torch.Tensor) -> torch.Tensor:
    """``y_p q_p`` normalized over patches, uniform when no patch is active: ``(..., P) -> (..., P)``."""
    weighted = active * strength
    total = weighted.sum(-1, keepdim=True)
    uniform = torch.full_like(weighted, 1.0 / weighted.shape[-1])
    return torch.where(total > 0, weighted / total.clamp_min(1e-12), uniform)


def patch_targets(stats: PatchStatistics, theta_c: float) -> PatchTargets:
    """Targets from the patch statistics of normalized frames [paper App. A.2, encoder pretraining]."""
    active = stats.strength > theta_c
    return PatchTargets(active, canonical_distribution(active, stats.strength), stats.mean_force)


class TPEHeads(nn.Module):
    """Per-finger prediction heads: ``(..., F, D)`` tokens -> PatchPredictions over P patches."""

    def __init__(self, dim: int, num_patches: int, hidden: int, heads: str = "three_head") -> None:
        super().__init__()
        self.num_patches = num_patches

        def mlp(out: int) -> nn.Sequential:
            return nn.Sequential(nn.Linear(dim, hidden), nn.SiLU(), nn.Linear(hidden, out))

        self.force = mlp(num_patches * 3)
        self.contact = mlp(num_patches) if heads == "three_head" else None
        self.distribution = mlp(num_patches) if heads == "three_head" else None

    def forward(self, z: torch.Tensor) -> PatchPredictions:
        force = self.force(z).unflatten(-1, (self.num_patches, 3))
        if self.contact is None:
            return PatchPredictions(force=force)
        return PatchPredictions(force, self.contact(z), self.distribution(z))


class TPEPretrainLoss(LossModule):
    """Stage-1 loss: returns ``loss_distribution``, ``loss_contact`` and ``loss_force`` (three-head) or
    ``loss_force`` alone (single-head), already weighted, plus the unweighted force terms for logging.
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable input key: ``tactile``, the frames ``(B, [K,] F, N, 3)``."""

        tactile: NestedKey = Keys.TACTILE

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(self, encoder: TactilePatchEncoder, cfg: TPEPretrainConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg = cfg if cfg is not None else TPEPretrainConfig()
        if encoder.cfg.theta_c != cfg.theta_c:
            raise ValueError(
                f"TPEPretrainLoss: encoder theta_c={encoder.cfg.theta_c} but pretraining theta_c={cfg.theta_c}; "
                "build the encoder with TPEPretrainLoss.build or TPEConfig(theta_c=cfg.theta_c)"
            )
        self.encoder = encoder
        hidden = cfg.head_hidden or encoder.cfg.dim
        self.heads = TPEHeads(encoder.cfg.dim, encoder.layout.num_patches, hidden, cfg.heads)

    @classmethod
    def build(
        cls, tpe_cfg: TPEConfig, cfg: TPEPretrainConfig | None = None, layout: TactileLayout | None = None
    ) -> TPEPretrainLoss:
        """A fresh encoder gated with the pretraining ``theta_c`` (0.5), and its heads."""
        cfg = cfg if cfg is not None else TPEPretrainConfig()
        return cls(TactilePatchEncoder(dataclasses.replace(tpe_cfg, theta_c=cfg.theta_c), layout), cfg)

    @property
    def in_keys(self) -> list[NestedKey]:
        return [self.tensor_keys.tactile]

    @property
    def out_keys(self) -> list[str]:
        if self.cfg.heads == "single_head":
            return ["loss_force"]
        return ["loss_distribution", "loss_contact", "loss_force"]

    def predict(self, x: torch.Tensor) -> tuple[PatchPredictions, PatchTargets]:
        """Heads on the finger tokens of frames ``x``, and the targets of the same frames."""
        z = self.encoder.frame_tokens(x)
        with torch.no_grad():
            targets = patch_targets(self.encoder.statistics(x), self.cfg.theta_c)
        return self.heads(z), targets

    def force_loss(self, pred: torch.Tensor, targets: PatchTargets) -> dict[str, torch.Tensor]:
        cfg, beta = self.cfg, self.cfg.smooth_l1_beta
        if not cfg.balanced_force:
            return {"loss_force": F.smooth_l1_loss(pred, targets.force, beta=beta)}
        active = targets.active
        terms = {
            "force_active": masked_mean(F.smooth_l1_loss(pred, targets.force, beta=beta, reduction="none").mean(-1), active),
            "force_magnitude": masked_mean(
                F.smooth_l1_loss(pred.norm(dim=-1), targets.force.norm(dim=-1), beta=beta, reduction="none"), active
            ),
            "force_inactive": masked_mean(
                F.smooth_l1_loss(pred, torch.zeros_like(pred), beta=beta, reduction="none").mean(-1), ~active
            ),
        }
        total = (cfg.weight_active * terms["force_active"] + cfg.weight_magnitude * terms["force_magnitude"]
                 + cfg.weight_inactive * terms["force_inactive"])
        return {"loss_force": total, **{k: v.detach() for k, v in terms.items()}}

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        pred, targets = self.predict(tensordict.get(self.tensor_keys.tactile))
        out = self.force_loss(pred.force, targets)
        out["loss_force"] = self.cfg.weight_force * out["loss_force"]
        if self.cfg.heads == "three_head":
            log_p = torch.log_softmax(pred.distribution_logits, dim=-1)
            out["loss_distribution"] = self.cfg.weight_distribution * -(targets.distribution * log_p).sum(-1).mean()
            out["loss_contact"] = self.cfg.weight_contact * F.binary_cross_entropy_with_logits(
                pred.contact_logits, targets.active.float()
            )
        return TensorDict(out, batch_size=[])

    @torch.no_grad()
    def diagnostics(self, x: torch.Tensor) -> dict[str, float]:
        """The six diagnostics of SPEC section 2 on frames ``x``; single-head derives contact and
        distribution from the predicted force (contact = ``||f_hat|| > theta_c``)."""
        pred, t = self.predict(x)
        if self.cfg.heads == "three_head":
            pred_active = pred.contact_logits > 0
            pred_distribution = torch.softmax(pred.distribution_logits, dim=-1)
        else:
            magnitude = pred.force.norm(dim=-1)
            pred_active = magnitude > self.cfg.theta_c
            pred_distribution = canonical_distribution(pred_active, magnitude)
        return tactile_diagnostics(pred_active, pred_distribution, pred.force, t.active, t.distribution, t.force)

    def export_encoder(self, path: str | Path) -> Path:
        """Drop the heads: write the encoder's weights alone (``TactilePatchEncoder.save``, with its
        sha256), to initialise both experts' TPEs."""
        return self.encoder.save(path)


def synthetic_contact_frames(
    num: int,
    layout: TactileLayout,
    seed: int = 0,
    touch_prob: float = 0.6,
    max_force: float = 4.0,
    noise: float = 0.02,
) -> torch.Tensor:
    """Random blobs of force on random patches: ``(num, F, N, 3)`` float32, for tests and benchmarks.

    Each finger is touched with probability ``touch_prob``; a touched finger gets one or two
    Gaussian blobs (radius 0.8-2 taxels) centred on a taxel of a random patch, with a peak force of
    0.5-``max_force`` mostly along the pad normal (z) plus a random shear.
    """
    g = torch.Generator().manual_seed(seed)
    rows, cols = layout.grid
    rr, cc = torch.meshgrid(torch.arange(rows), torch.arange(cols), indexing="ij")
    grid = torch.stack([rr.flatten(), cc.flatten()], -1).float()  # (N, 2)
    index = layout.patch_index()
    frames = noise * torch.randn(num, layout.num_fingers, layout.taxels_per_finger, 3, generator=g)
    for i in range(num):
        for finger in range(layout.num_fingers):
            if torch.rand((), generator=g) > touch_prob:
                continue
            for _ in range(int(torch.randint(1, 3, (), generator=g))):
                patch = int(torch.randint(layout.num_patches, (), generator=g))
                members = torch.nonzero(index[finger] == patch).flatten()
                centre = grid[members[torch.randint(len(members), (), generator=g)]]
                radius = 0.8 + 1.2 * torch.rand((), generator=g)
                profile = torch.exp(-((grid - centre) ** 2).sum(-1) / (2 * radius**2))  # (N,)
                peak = 0.5 + (max_force - 0.5) * torch.rand((), generator=g)
                shear = 0.5 * torch.randn(2, generator=g)
                direction = torch.cat([shear, torch.ones(1)])
                direction = direction / direction.norm()
                frames[i, finger] += peak * profile[:, None] * direction
    return frames
