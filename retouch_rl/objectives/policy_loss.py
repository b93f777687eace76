"""The ReTouch policy objective as a TorchRL ``LossModule`` [SPEC 4-5; paper eq. L_policy].

    L_policy = L_act^hid + L_act^fore + lambda_align * L_align + L_update

- ``loss_act_hid`` / ``loss_act_fore``: flow matching of the HAE / FAE on the same ``(x_t, t)``;
- ``loss_align``: ``lambda_align`` x mean cosine distance between ``g(Z_fore)`` (SiLU projector) and
  the stop-gradient HAE states at the 20 future-tactile positions, at ``align_layer``;
- ``loss_update``: a random offset ``o`` in {4, 8, 12} per sample, the tactile window ``T_{t+o}``,
  the latent prefix carried from the offset-0 FAE pass (stop-gradient), flow matching on the
  regenerated chunk's suffix ``[o:16]`` plus ``lambda_align`` x alignment of the re-predicted
  (not carried) latents; the chunk's ``(eps, t)`` is reused, as inference reuses the chunk's noise.
- ``loss_aux_force`` (``tactile_vla`` only): 0.2 x MSE of the auxiliary force queries.

``state_noise`` (training only) adds Gaussian noise of that std to the experts' normalized state input.

Every ``loss_*`` entry is already weighted: the total loss is their sum. ``align_cosine`` is a
detached diagnostic. ``Keys.ACTION_MASK`` removes padded steps from every action term, and padded inputs are replaced by
the last valid command (``hold_last_valid``), so padding values never reach the model.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDict
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from retouch_rl.modules.baselines import force_targets
from retouch_rl.modules.flow_matching import flow_matching_loss, interpolate, sample_noise, sample_time, velocity_target
from retouch_rl.modules.masked_mean import masked_mean
from retouch_rl.modules.policy import ReTouchPolicy
from retouch_rl.modules.refinement import build_queries, carried_prefix_length
from retouch_rl.schema import HORIZON, REFINE_OFFSETS, STATE_DIM, Keys, check_tensor
from retouch_rl.vla_keys import from_torchrl_vla, uses_torchrl_vla


def cosine_distance(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Mean ``1 - cos`` over tokens: ``(B, S, D), (B, S, D), (B, S) bool | None -> ()``."""
    d = 1.0 - F.cosine_similarity(pred, target, dim=-1)
    return d.mean() if mask is None else masked_mean(d, mask)


def hold_last_valid(actions: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Replace padded steps by the last valid command: ``(B, 16, 18), (B, 16) -> (B, 16, 18)``.

    Padded steps are never supervised, but they are part of ``x_t`` and the action tokens attend
    to each other; holding the last command keeps whatever the pipeline padded with out of the model.
    """
    steps = torch.arange(mask.shape[1], device=mask.device).expand_as(mask)
    last = torch.cummax(torch.where(mask, steps, torch.zeros_like(steps)), dim=1).values
    return actions.gather(1, last[..., None].expand_as(actions))


class ReTouchLoss(LossModule):
    """Training objective of a ``ReTouchPolicy`` (any variant); ``forward(batch) -> TensorDict`` of losses.

    The batch holds the data pipeline's keys: images, instruction/task id, ``proprio`` ``(B, 18)``,
    ``tactile_window`` ``(B, 10, 5, 120, 3)``, ``action_chunk`` ``(B, 16, 18)``, ``action_mask``
    ``(B, 16)``, ``future_tactile`` ``(B, 16, 5, 120, 3)``, ``offset_tactile_windows``
    ``(B, 3, 10, 5, 120, 3)``. ``seed`` fixes the noise, flow times and offsets drawn.

    A batch in TorchRL's VLA names (``retouch_rl/vla_keys.py``: ``("observation", "state")``,
    ``("vla_action", "chunk")``, ``action_is_pad`` ...) gives the same loss as the same batch in ours.
    ``set_keys(action_mask=..., ...)`` renames the entries of our convention that the loss reads.
    """

    @dataclass
    class _AcceptedKeys:
        """The batch entries the loss reads, renamed by ``set_keys`` (annotated: ``set_keys`` only
        accepts dataclass fields)."""

        action_chunk: NestedKey = Keys.ACTION_CHUNK
        action_mask: NestedKey = Keys.ACTION_MASK
        proprio: NestedKey = Keys.PROPRIO
        tactile_window: NestedKey = Keys.TACTILE_WINDOW
        future_tactile: NestedKey = Keys.FUTURE_TACTILE
        offset_tactile_windows: NestedKey = Keys.OFFSET_TACTILE_WINDOWS

    default_keys = _AcceptedKeys

    def __init__(self, policy: ReTouchPolicy, seed: int = 0, state_noise: float = 0.0) -> None:
        super().__init__()
        if policy.cfg.switches.foresight and policy.hae is None:
            raise ValueError("policy: built with deploy=True (no HAE); the training loss needs the full model")
        if not state_noise >= 0.0:
            raise ValueError(f"state_noise: expected a std >= 0 (normalized state units), got {state_noise}")
        self.policy, self.state_noise = policy, float(state_noise)
        self.state_generator = torch.Generator().manual_seed(seed + 1)  # apart, so the flow draws stay as without it
        self.generator = torch.Generator().manual_seed(seed)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def _get(self, td: TensorDict, name: str, shape) -> torch.Tensor:
        key = getattr(self.tensor_keys, name)
        if key not in td.keys(True):
            raise ValueError(f"{key}: missing from the training batch, expected (B, {', '.join(map(str, shape))})")
        return check_tensor(str(key), td.get(key), shape, batch_dims=1)

    def forward(self, td: TensorDict) -> TensorDict:
        if uses_torchrl_vla(td):
            # The policy reads our names, so a batch in TorchRL's (data.key_names=torchrl) is read through a
            # renamed shallow copy; the caller's batch keeps its names.
            td = from_torchrl_vla(td.copy())
        p, cfg, sw = self.policy, self.policy.cfg, self.policy.cfg.switches
        batch, dev = td.batch_size[0], p.action_mean.device
        mask = self._get(td, "action_mask", (HORIZON,)).bool()
        raw_state = self._get(td, "proprio", (STATE_DIM,))
        chunk = hold_last_valid(self._get(td, "action_chunk", (HORIZON, STATE_DIM)), mask)
        actions, state = p.normalize_actions(chunk, raw_state), p.normalize_state(raw_state)
        if self.state_noise and p.training:
            # Only the experts' state input is perturbed (a delta chunk keeps its exact origin), to
            # weaken the shortcut from the arm's position to its goal (docs/learning.md, section 2).
            state = state + self.state_noise * sample_noise(state.shape, self.state_generator).to(dev)
        window = self._get(td, "tactile_window", (10, *p.tactile_frame)) if p.uses_tactile else None
        context = p.encode_context(td)

        noise = sample_noise(actions.shape, self.generator).to(dev)
        t = sample_time(batch, cfg.time_beta, cfg.time_min, self.generator).to(dev)
        x_t, target = interpolate(actions, noise, t), velocity_target(actions, noise)
        zero = actions.new_zeros(())
        out = {}

        queries = p.fae.queries.expand(batch, -1, -1) if p.fae.num_slots else None
        fore = p.fae(context, state, window, queries, x_t, t, with_aux=sw.aux_force_queries > 0)
        out["loss_act_fore"] = flow_matching_loss(fore.velocity, target, mask)

        hind_latents = None
        if sw.foresight:
            future = self._get(td, "future_tactile", (HORIZON, *p.tactile_frame))
            hind = p.hae(context, state, window, p.hae.tactile.future_tokens(future), x_t, t)
            hind_latents = hind.latents.detach()  # sg(Z^hid): alignment never trains the HAE
            out["loss_act_hid"] = flow_matching_loss(hind.velocity, target, mask)
            align = cosine_distance(p.projector(fore.latents), hind_latents)
            out["loss_align"] = cfg.lambda_align * align
            out["align_cosine"] = (1.0 - align).detach()
        else:
            out["loss_act_hid"] = out["loss_align"] = zero

        out["loss_update"] = zero
        if sw.update:
            out["loss_update"] = self._update_loss(td, context, state, fore.latents, hind_latents, x_t, t, target, mask)
        if sw.aux_force_queries:
            future = self._get(td, "future_tactile", (HORIZON, *p.tactile_frame))
            err = (fore.aux - force_targets(future, p.fae.tactile)).pow(2).mean(-1)
            out["loss_aux_force"] = cfg.aux_force_weight * masked_mean(err, mask)
        return TensorDict(out, batch_size=[])

    def _update_loss(self, td, context, state, latents0, hind_latents, x_t, t, target, mask) -> torch.Tensor:
        """``L_update``: re-predict at a random offset from the carried (stop-gradient) offset-0 latents."""
        p, cfg = self.policy, self.policy.cfg
        batch = state.shape[0]
        pick = torch.randint(0, len(REFINE_OFFSETS), (batch,), generator=self.generator).to(state.device)
        offset = torch.as_tensor(REFINE_OFFSETS, device=state.device)[pick]
        window = None
        if p.uses_tactile:
            windows = self._get(td, "offset_tactile_windows", (len(REFINE_OFFSETS), 10, *p.tactile_frame))
            window = windows[torch.arange(batch, device=state.device), pick]  # T_{t+o}
        slots = None
        if p.fae.num_slots:
            carried = latents0.detach()
            slots = build_queries(p.fae.queries, carried, offset) if cfg.switches.refine_latents else carried
        upd = p.fae(context, state, window, slots, x_t, t)
        suffix = torch.arange(HORIZON, device=state.device)[None] >= offset[:, None]
        loss = flow_matching_loss(upd.velocity, target, mask & suffix)
        if hind_latents is not None and cfg.switches.refine_latents:
            fresh = torch.arange(p.fae.num_slots, device=state.device)[None] >= carried_prefix_length(offset, p.fae.num_fingers)[:, None]
            loss = loss + cfg.lambda_align * cosine_distance(p.projector(upd.latents), hind_latents, fresh)
        return loss
