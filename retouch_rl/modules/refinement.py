"""The refinement operator: FAE-only re-prediction of latents and chunk inside one chunk [SPEC 5].

At offset ``o`` the queries are ``Q~ = M * sg(Z_prev) + (1 - M) * Q_fore`` (``build_queries``), where
``M`` keeps the latent prefix of the elapsed segments: ``o // 4 * F`` tokens for ``F`` fingers (five
fingers: offset 4: 5, 8: 10, 12: 15; offset 0: none). The FAE then re-predicts the latents from the newest tactile window and
regenerates the whole chunk, aligned with the chunk start.

Because the directional mask keeps every prefix token (state, observed tactile, queries) blind to the
action tokens, the latents depend on neither the noise nor the flow time. ``refine_chunk`` therefore
runs the prefix once, caches its per-layer keys/values next to the context's, and runs the Euler
steps over the 16 action tokens only.
"""
from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDict
from torch import nn

from retouch_rl.modules.action_expert import ActionExpert
from retouch_rl.modules.flow_matching import euler_sample
from retouch_rl.schema import HORIZON, NUM_FINGERS, SEGMENT


def offsets_tensor(offset: int | torch.Tensor, batch: int) -> torch.Tensor:
    """An int or ``(B,)`` offset -> ``(B,)`` long, checked to lie in ``[0, 16)``."""
    o = torch.as_tensor(offset, dtype=torch.long)
    o = o.expand(batch) if o.ndim == 0 else o
    if o.shape != (batch,):
        raise ValueError(f"offset: expected an int or shape ({batch},), got {tuple(o.shape)}")
    if (o < 0).any() or (o >= HORIZON).any():
        raise ValueError(f"offset: expected values in [0, {HORIZON}), got {o.tolist()}")
    return o


def carried_prefix_length(offset: torch.Tensor, num_fingers: int = NUM_FINGERS) -> torch.Tensor:
    """Latent tokens carried at each offset: one segment (a token per finger) per 4 elapsed steps."""
    return offset // SEGMENT * num_fingers


def build_queries(queries: torch.Tensor, latents: torch.Tensor | None, offset: torch.Tensor) -> torch.Tensor:
    """``Q~ = M * sg(Z_prev) + (1 - M) * Q_fore``: ``(S, D), (B, S, D) | None, (B,) -> (B, S, D)``.

    The slots are segment-major, ``S = (16 / 4) * F``, so the finger count is ``S`` per segment."""
    batch = offset.shape[0]
    q = queries.expand(batch, -1, -1)
    if latents is None:
        return q
    fingers = q.shape[1] // (HORIZON // SEGMENT)
    m = (torch.arange(q.shape[1], device=q.device) < carried_prefix_length(offset, fingers).to(q.device)[:, None])
    return torch.where(m[..., None], latents.detach(), q)


def refine_chunk(
    fae: ActionExpert,
    context: TensorDict,
    state: torch.Tensor,
    window: torch.Tensor | None,
    latents: torch.Tensor | None,
    offset: torch.Tensor,
    noise: torch.Tensor,
    steps: int,
    update_latents: bool = True,
) -> tuple[torch.Tensor, torch.Tensor]:
    """One FAE call: -> refined latents ``(B, S, D)`` and the normalized chunk ``(B, 16, 18)``.

    ``state`` is the normalized chunk-start state ``(B, 18)``; ``noise`` the chunk's ``(B, 16, 18)``.
    ``update_latents=False`` keeps ``latents`` fixed (all slots carry them) and only regenerates the
    actions: the one-shot diagnostic and the ``fixed_latents`` ablation.
    """
    return refine_from_tactile(fae, context, state, fae.encode_tactile(window), latents, offset, noise, steps,
                               update_latents)


def refine_from_tactile(
    fae: ActionExpert,
    context: TensorDict,
    state: torch.Tensor,
    tactile: torch.Tensor | None,
    latents: torch.Tensor | None,
    offset: torch.Tensor,
    noise: torch.Tensor,
    steps: int,
    update_latents: bool = True,
    passes=None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``refine_chunk`` after the tactile encoder: ``tactile`` is ``fae.encode_tactile(window)``;
    ``passes`` as in ``velocity_from_tactile``."""
    new_latents, velocity = velocity_from_tactile(fae, context, state, tactile, latents, offset, update_latents, passes)
    chunk = euler_sample(velocity, noise, steps)
    if not update_latents and latents is not None:
        new_latents = latents
    return new_latents, chunk


def velocity_from_tactile(
    fae: ActionExpert,
    context: TensorDict,
    state: torch.Tensor,
    tactile: torch.Tensor | None,
    latents: torch.Tensor | None,
    offset: torch.Tensor,
    update_latents: bool = True,
    passes=None,
) -> tuple[torch.Tensor, Callable[[torch.Tensor, torch.Tensor], torch.Tensor]]:
    """The FAE's latents ``(B, S, D)`` at ``offset`` and its velocity ``v(x_t (B, 16, 18), t (B,))``
    over the cached prefix: what ``refine_from_tactile`` integrates, for samplers of their own (RTC's
    guided one). ``passes`` runs the two expert passes (``encode_prefix``, ``cached_velocity``):
    ``fae`` itself by default, or their compiled form (``policy_compile.CompiledPasses``)."""
    passes = fae if passes is None else passes
    if fae.num_slots == 0:
        slots = None
    elif not update_latents and latents is not None:
        slots = latents.detach()
    elif fae.queries is None:
        raise ValueError("refine: the expert has no foresight queries (refinement runs the FAE, not the HAE)")
    else:
        slots = build_queries(fae.queries, latents, offset)
    new_latents, cache = passes.encode_prefix(context, fae.prefix_from_tactile(state, tactile, slots))
    valid = context["valid"]
    return new_latents, lambda x, t: passes.cached_velocity(cache, valid, x, t)


class RefinementOperator(nn.Module):
    """``refine_chunk`` as a module over the FAE (shares its parameters), in normalized units.

    ``forward(context, state (B, 18) normalized, window (B, 10, F, N, 3), latents (B, S, D) | None,
    offset int | (B,), noise (B, 16, 18), update_latents=True) -> (latents (B, S, D), chunk (B, 16, 18))``;
    ``from_tactile`` takes the encoded window (``fae.encode_tactile``) in its place.
    ``ReTouchPolicy.refine`` is the TensorDict-level call, with (de)normalization. ``passes`` is
    None (the expert's own passes, eager) or their compiled form (``policy_compile.CompiledPasses``).
    """

    def __init__(self, fae: ActionExpert, steps: int, passes=None) -> None:
        super().__init__()
        self.fae, self.steps, self.passes = fae, steps, passes

    def forward(self, context, state, window, latents, offset, noise, update_latents: bool = True):
        return self.from_tactile(context, state, self.fae.encode_tactile(window), latents, offset, noise, update_latents)

    def from_tactile(self, context, state, tactile, latents, offset, noise, update_latents: bool = True):
        offset = offsets_tensor(offset, state.shape[0])
        return refine_from_tactile(self.fae, context, state, tactile, latents, offset, noise, self.steps, update_latents,
                                   self.passes)
