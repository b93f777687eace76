"""ViTacFormer's objective as a TorchRL ``LossModule`` [paper App. B; ACT, Zhao et al. 2023].

    L = L1(actions) + kl_weight * KL(q(z | a, s) || N(0, I)) + future_touch_weight * L1(future touch)

- ``loss_action``: L1 between the predicted and the demonstrated normalized chunk, over the valid
  steps (``Keys.ACTION_MASK``) and the 18 joints;
- ``loss_kl``: ``kl_weight`` (ACT's 10) x the KL of the style posterior, summed over the latent
  dimensions and averaged over the batch, as ACT and TorchRL's ``ACTLoss`` do;
- ``loss_future_touch``: L1 between the future-touch branch's prediction and the normalized
  ``tactile_features`` of ``t+1 .. t+16``, over the valid steps (``ViTacKeys.FUTURE_TOUCH_MASK``).

Every ``loss_*`` entry is already weighted: the total is their sum. ``kl`` (unweighted) and
``teacher_forcing`` (1 while the decoder read the ground-truth future touch) are detached logs.
The decoder reads the ground truth for the first ``teacher_forcing_steps`` training calls
(counted in the policy's ``train_updates`` buffer, so a resumed run keeps the schedule), its own
prediction afterwards. ``validation_loss`` gives the same terms without teacher forcing, in eval
mode and without counting: the number to select the checkpoint by.

Why not TorchRL's ``ACTLoss`` (0.14.1): it calls the actor on a new TensorDict holding only
``"observation"`` and the chunk, so the images, the histories, the task id and the teacher-forced
future touch cannot reach the model; its L1 has no padding mask (ACT's own code masks padded
steps); and it returns only its three terms, so the future-touch prediction of the same pass is
lost. Its KL term is ``kl_divergence`` below, the same formula.
"""
from __future__ import annotations

import torch
from tensordict import TensorDict
from torchrl.objectives import LossModule

from retouch_rl.baseline_signals import ViTacKeys
from retouch_rl.modules.masked_mean import masked_mean
from retouch_rl.modules.vitacformer import ViTacFormerPolicy
from retouch_rl.schema import HORIZON, STATE_DIM, Keys, check_tensor


def kl_divergence(mu: torch.Tensor, log_var: torch.Tensor) -> torch.Tensor:
    """``KL(N(mu, exp(log_var)) || N(0, I))``, summed over the latent dims, averaged over the batch:
    ``(B, Z), (B, Z) -> ()``."""
    return (-0.5 * (1.0 + log_var - mu.pow(2) - log_var.exp())).sum(-1).mean()


def l1(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean absolute error over the valid steps: ``(B, 16, C), (B, 16, C), (B, 16) bool -> ()``."""
    return masked_mean((pred - target).abs(), mask)


def uses_teacher_forcing(update: int, teacher_forcing_steps: int) -> bool:
    """Whether training update ``update`` (0-based) feeds the decoder the ground-truth future touch."""
    return update < teacher_forcing_steps


class ViTacFormerLoss(LossModule):
    """Training objective of a ``ViTacFormerPolicy``; ``forward(batch) -> TensorDict`` of losses.

    The batch holds ``HistoryWindows``' keys: images, ``task_id``, ``proprio_history`` ``(B, 16, 18)``,
    ``touch_history`` ``(B, 16, 6F)``, ``action_chunk`` ``(B, 16, 18)`` with ``action_mask`` ``(B, 16)``,
    ``future_touch`` ``(B, 16, 6F)`` with ``future_touch_mask`` ``(B, 16)``. ``seed`` fixes the
    style noise drawn.
    """

    def __init__(self, policy: ViTacFormerPolicy, *, kl_weight: float = 10.0, future_touch_weight: float = 1.0,
                 seed: int = 0) -> None:
        super().__init__()
        for name, value in (("kl_weight", kl_weight), ("future_touch_weight", future_touch_weight)):
            if not value >= 0.0:
                raise ValueError(f"{name}: expected a weight >= 0, got {value}")
        self.policy, self.kl_weight, self.future_touch_weight = policy, float(kl_weight), float(future_touch_weight)
        self.generator = torch.Generator().manual_seed(seed)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def _get(self, td: TensorDict, key, shape) -> torch.Tensor:
        if key not in td.keys(True):
            raise ValueError(f"{key}: missing from the training batch, expected (B, {', '.join(map(str, shape))})")
        return check_tensor(str(key), td.get(key), shape, batch_dims=1)

    def forward(self, td: TensorDict) -> TensorDict:
        """The loss of one training update; advances the teacher-forcing clock while training."""
        p = self.policy
        teacher = p.training and uses_teacher_forcing(int(p.train_updates), p.cfg.teacher_forcing_steps)
        out = self._terms(td, teacher)
        if p.training:
            p.train_updates += 1
        return out

    @torch.no_grad()
    def validation_loss(self, td: TensorDict) -> TensorDict:
        """The same terms on a validation batch: eval mode, the decoder reads its own predicted
        touch, the clock is not advanced; the policy's train/eval mode is restored."""
        was_training = self.policy.training
        self.policy.eval()
        try:
            return self._terms(td, teacher=False)
        finally:
            self.policy.train(was_training)

    def _terms(self, td: TensorDict, teacher: bool) -> TensorDict:
        p = self.policy
        mask = self._get(td, Keys.ACTION_MASK, (HORIZON,)).bool()
        future_mask = self._get(td, ViTacKeys.FUTURE_TOUCH_MASK, (HORIZON,)).bool()
        actions = p.normalize_actions(self._get(td, Keys.ACTION_CHUNK, (HORIZON, STATE_DIM)))
        future = p.normalize_touch(self._get(td, ViTacKeys.FUTURE_TOUCH, (HORIZON, p.touch_dim)))
        pred = p.train_pass(td, actions, mask, future if teacher else None, self.generator)
        kl = kl_divergence(pred["mu"], pred["log_var"])
        return TensorDict({
            "loss_action": l1(pred["actions"], actions, mask),
            "loss_kl": self.kl_weight * kl,
            "loss_future_touch": self.future_touch_weight * l1(pred["future_touch"], future, future_mask),
            "kl": kl.detach(),
            "teacher_forcing": torch.tensor(float(teacher)),
        }, batch_size=[])
