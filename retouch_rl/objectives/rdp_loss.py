"""RDP's two objectives as TorchRL ``LossModule``s, trained in two stages [paper App. B; Xue et al. 2025].

Stage 1, the Asymmetric Tokenizer (``AsymmetricTokenizerLoss``):

    L_AT = L1(decode(z, touch), a) + kl_weight * KL(q(z | a) || N(0, I)),   kl_weight = 1e-6

- ``loss_action``: mean absolute error between the decoded and the demonstrated normalized chunk,
  over the valid steps (``Keys.ACTION_MASK``) and the 18 joints;
- ``loss_kl``: ``kl_weight`` x the posterior's KL, summed over the latent ``(S, C)`` and averaged
  over the batch (RDP's ``DiagonalGaussianDistribution.kl().mean()``); ``kl`` is its detached value.

Stage 2, the Latent Diffusion Policy (``LatentDiffusionLoss``), on the final AT, frozen:

    L_LDP = || eps - eps_hat(add_noise(x0, eps, t), t, obs) ||^2,   x0 = normalized AT latent of a

- ``loss_diffusion``: the noise-prediction MSE, averaged over every latent element. The AT's
  latents are computed without gradient, so only the LDP's parameters
  (``policy.parameter_groups()["diffusion"]``) learn; the recipe gives those to the optimizer and
  keeps an EMA of them for deployment.

Between the stages ``latent_stats`` gives the per-channel statistics of the trained AT's latents
that stage 2 normalizes with (``RDPPolicy.set_latent_normalization``).

The train recipe's single run of ``steps`` updates (``training/rdp_family.py``) uses ``RDPLoss``,
which is stage 1's or stage 2's loss as the policy's ``stage`` buffer says; the boundary (the
latent statistics, ``stage`` = 2) is ``RDPPolicy.enter_diffusion_stage``.

Every ``loss_*`` entry is already weighted: each stage's total is the sum of its ``loss_*`` terms.
``seed`` fixes the posterior noise (stage 1) and the diffusion steps and noise (stage 2).
"""
from __future__ import annotations

from collections.abc import Iterable

import torch
from tensordict import TensorDict
from torchrl.objectives import LossModule

from retouch_rl.modules.rdp import RDPPolicy
from retouch_rl.objectives.vitacformer_loss import kl_divergence, l1
from retouch_rl.schema import HORIZON, STATE_DIM, STD_FLOOR, Keys, check_tensor

KL_WEIGHT = 1e-6  # RDP's kl_multiplier [App. B: "L1 + 1e-6 KL"]


class AsymmetricTokenizerLoss(LossModule):
    """Stage 1 objective of an ``RDPPolicy``'s AT; ``forward(batch) -> TensorDict`` of losses.

    The batch holds ``RDPWindows``' keys: ``action_chunk`` ``(B, 16, 18)`` with ``action_mask``
    ``(B, 16)`` and ``tactile_chunk`` ``(B, 16, F, N, 3)`` raw frames (the policy's PCA embeds them).
    """

    def __init__(self, policy: RDPPolicy, *, kl_weight: float = KL_WEIGHT, seed: int = 0) -> None:
        super().__init__()
        if not kl_weight >= 0.0:
            raise ValueError(f"kl_weight: expected a weight >= 0, got {kl_weight}")
        self.policy, self.kl_weight = policy, float(kl_weight)
        self.generator = torch.Generator().manual_seed(seed)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def forward(self, td: TensorDict) -> TensorDict:
        if Keys.ACTION_MASK not in td.keys():
            raise ValueError(f"{Keys.ACTION_MASK}: missing from the training batch, expected (B, {HORIZON})")
        mask = check_tensor(Keys.ACTION_MASK, td.get(Keys.ACTION_MASK), (HORIZON,), batch_dims=1).bool()
        out = self.policy.tokenizer_pass(td, self.generator)
        kl = kl_divergence(out["mu"].flatten(1), out["log_var"].flatten(1))
        return TensorDict({
            "loss_action": l1(out["actions"], out["target"], mask),
            "loss_kl": self.kl_weight * kl,
            "kl": kl.detach(),
        }, batch_size=[])


class LatentDiffusionLoss(LossModule):
    """Stage 2 objective of an ``RDPPolicy``'s LDP; ``forward(batch) -> TensorDict`` of losses.

    The batch holds ``RDPWindows``' keys: the observation at ``t`` (images, ``task_id``, ``proprio``,
    ``tactile``) and ``action_chunk`` ``(B, 16, 18)``. The policy's latent normalization must be set
    (``set_latent_normalization``) from the trained AT first.
    """

    def __init__(self, policy: RDPPolicy, *, seed: int = 0) -> None:
        super().__init__()
        self.policy = policy
        self.generator = torch.Generator().manual_seed(seed)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def forward(self, td: TensorDict) -> TensorDict:
        p = self.policy
        if not bool(p.diffusion.latent_fitted):
            raise ValueError("rdp latent normalization: not set; call set_latent_normalization(latent_stats(...)) "
                             "after training the tokenizer")
        latent = p.diffusion_targets(td)
        loss = p.diffusion.denoise_loss(latent, p.observation(td), self.generator)
        return TensorDict({"loss_diffusion": loss}, batch_size=[])


class RDPLoss(LossModule):
    """The loss of the policy's current training stage (``policy.stage``): ``AsymmetricTokenizerLoss``
    at stage 1, ``LatentDiffusionLoss`` at stage 2, each with its own seeded generator (``at_seed``,
    ``ldp_seed``) so the two noise streams checkpoint and resume apart. Adds ``stage`` (logged)."""

    def __init__(self, policy: RDPPolicy, *, kl_weight: float = KL_WEIGHT, seed: int = 0) -> None:
        super().__init__()
        self.policy = policy
        self.tokenizer_loss = AsymmetricTokenizerLoss(policy, kl_weight=kl_weight, seed=seed)
        self.diffusion_loss = LatentDiffusionLoss(policy, seed=seed + 1)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def generators(self) -> dict[str, torch.Generator]:
        """The named noise streams, for the trainer's checkpoints."""
        return {"rdp_tokenizer": self.tokenizer_loss.generator, "rdp_diffusion": self.diffusion_loss.generator}

    def forward(self, td: TensorDict) -> TensorDict:
        stage = int(self.policy.stage)
        if stage == RDPPolicy.TOKENIZER_STAGE:
            out = self.tokenizer_loss(td)
        elif stage == RDPPolicy.DIFFUSION_STAGE:
            out = self.diffusion_loss(td)
        else:
            raise ValueError(f"rdp stage: expected {RDPPolicy.TOKENIZER_STAGE} or {RDPPolicy.DIFFUSION_STAGE}, "
                             f"got {stage}")
        out.set("stage", torch.tensor(float(stage)))
        return out


@torch.no_grad()
def latent_stats(policy: RDPPolicy, chunks: Iterable[torch.Tensor]) -> dict[str, torch.Tensor]:
    """``latent_mean``/``latent_std`` ``(C,)`` of the trained AT's posterior means over the action
    chunks ``(B, 16, 18)`` (``RDPWindows.action_chunk_batches(split)`` yields a split's), for
    ``RDPPolicy.set_latent_normalization`` (after stage 1, before stage 2)."""
    total = torch.zeros(policy.cfg.latent_channels, dtype=torch.float64)
    square, count = torch.zeros_like(total), 0
    for chunk in chunks:
        check_tensor("action chunks", chunk, (HORIZON, STATE_DIM), batch_dims=1)
        mu, _ = policy.tokenizer.encode(policy.normalize_actions(chunk.to(policy.action_mean.device)))
        mu = mu.reshape(-1, mu.shape[-1]).double().cpu()  # (B, S, C) -> (B * S, C)
        total, square, count = total + mu.sum(0), square + mu.pow(2).sum(0), count + mu.shape[0]
    if count == 0:
        raise ValueError(f"action chunks: expected at least one (B, {HORIZON}, {STATE_DIM}) batch, got none")
    mean = total / count
    std = (square / count - mean.pow(2)).clamp_min(0.0).sqrt().clamp_min(STD_FLOOR)
    return {"latent_mean": mean.float(), "latent_std": std.float()}
