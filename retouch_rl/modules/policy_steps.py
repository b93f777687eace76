"""The policy's inference as TensorDict steps with explicit keys, composed by ``TensorDictSequential``.

    full_pass = tactile (TPE) -> context (backbone) -> foresight (FAE at offset 0)
    refine    = tactile (TPE) -> refinement operator (FAE at offset o over the cached context)

| step | reads | writes |
|---|---|---|
| ``tactile_step`` | ``tactile_window`` ``(B, 10, F, N, 3)`` | ``tactile_tokens`` ``(B, 2F, D)`` |
| ``ContextStep`` | ``(images, view)``, ``instruction``, ``task_id`` | ``("policy", "context")`` |
| ``ForesightStep`` | context, ``proprio``, tactile tokens, ``("policy", "noise")`` | ``chunk_state``, ``latents``, ``chunk`` |
| ``RefinementStep`` | context, ``chunk_state``, tactile tokens, noise, ``latents``, ``("policy", "offset")`` | ``latents``, ``chunk`` |

The math stays in the plain modules (``TactilePatchEncoder``, the backbone, ``ActionExpert``,
``RefinementOperator``), as TorchRL's ``DiffusionActor`` wraps ``_DDPMModule``: a step only moves
tensors between keys, and the expert steps convert units at the boundary (raw proprio in,
absolute joint targets out) with the policy's statistics. Every key is an argument, so a step can be
taken out and dropped into another ``TensorDictSequential``.
"""
from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from tensordict.utils import NestedKey

from retouch_rl.modules.action_expert import ActionExpert
from retouch_rl.modules.context_backbone import ContextBackbone, instruction_strings
from retouch_rl.modules.refinement import RefinementOperator
from retouch_rl.schema import Keys


class Normalization(Protocol):
    """The unit conversions an expert step needs (``ReTouchPolicy`` provides them)."""

    def normalize_state(self, proprio: torch.Tensor) -> torch.Tensor: ...

    def denormalize_actions(self, chunk: torch.Tensor, state: torch.Tensor) -> torch.Tensor: ...


def tactile_step(expert: ActionExpert, in_key: NestedKey = Keys.TACTILE_WINDOW,
                 out_key: NestedKey = Keys.TACTILE_TOKENS) -> TensorDictModule | None:
    """The expert's own tactile encoder on the observed window (``ActionExpert.encode_tactile``);
    None for a variant without touch."""
    if expert.tactile_method is None:
        return None
    return TensorDictModule(expert.tactile, in_keys=[in_key], out_keys=[out_key], method=expert.tactile_method)


def encode_context(backbone: ContextBackbone, views: Sequence[str], td: TensorDictBase, validate: bool = True,
                   images_key: NestedKey = Keys.IMAGES, instruction_key: NestedKey = Keys.INSTRUCTION,
                   task_id_key: NestedKey = Keys.TASK_ID) -> TensorDict:
    """Backbone pass: the per-layer K/V cache of ``td``'s images and instruction/task id."""
    images = {}
    for view in views:
        key = _join(images_key, view)
        if validate and key not in td.keys(True):
            raise ValueError(f"images: missing {key!r}, expected (B, H, W, 3) uint8")
        images[view] = td.get(key)
    batch = td.batch_size[0]
    texts = instruction_strings(td.get(instruction_key, None), batch)
    task_id = td.get(task_id_key, None)
    if texts is None and task_id is None:
        raise ValueError(f"td: needs {instruction_key!r} (B strings) or {task_id_key!r} (B,)")
    return backbone.encode(images, texts, task_id)


class ContextStep(TensorDictModuleBase):
    """The context backbone as a step: images of every view + instruction and/or task id -> context."""

    def __init__(self, backbone: ContextBackbone, views: Sequence[str], *, images: NestedKey = Keys.IMAGES,
                 instruction: NestedKey = Keys.INSTRUCTION, task_id: NestedKey = Keys.TASK_ID,
                 context: NestedKey = Keys.CONTEXT) -> None:
        super().__init__()
        self.backbone, self.views = backbone, tuple(views)
        self.images_key, self.instruction_key, self.task_id_key = images, instruction, task_id
        self.in_keys = [_join(images, v) for v in self.views] + [instruction, task_id]
        self.out_keys = [context]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        context = encode_context(self.backbone, self.views, td, True, self.images_key, self.instruction_key,
                                 self.task_id_key)
        return td.set(self.out_keys[0], context)


class _ExpertStep(TensorDictModuleBase):
    """Shared by the two expert steps: the operator (registered) and the policy's statistics (not:
    they stay the policy's buffers, so its checkpoint keys and ``set_normalization`` are unchanged)."""

    def __init__(self, operator: RefinementOperator, norm: Normalization, in_keys, out_keys) -> None:
        super().__init__()
        self.operator = operator
        object.__setattr__(self, "norm", norm)  # a plain reference, not a submodule
        self.in_keys, self.out_keys = list(in_keys), list(out_keys)

    def _tactile(self, td: TensorDictBase, key: NestedKey) -> torch.Tensor | None:
        return td.get(key) if self.operator.fae.tactile_method is not None else None


class ForesightStep(_ExpertStep):
    """The FAE at offset 0: ``[context, proprio, tactile tokens, noise] -> [chunk_state, latents, chunk]``."""

    def __init__(self, operator: RefinementOperator, norm: Normalization, *, context: NestedKey = Keys.CONTEXT,
                 proprio: NestedKey = Keys.PROPRIO, tactile: NestedKey = Keys.TACTILE_TOKENS,
                 noise: NestedKey = Keys.NOISE, chunk_state: NestedKey = Keys.CHUNK_STATE,
                 latents: NestedKey = Keys.LATENTS, chunk: NestedKey = Keys.CHUNK) -> None:
        super().__init__(operator, norm, [context, proprio, tactile, noise], [chunk_state, latents, chunk])

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        context, proprio, tactile, noise = self.in_keys
        raw = td.get(proprio)
        latents, chunk = self.operator.from_tactile(td.get(context), self.norm.normalize_state(raw),
                                                    self._tactile(td, tactile), None, 0, td.get(noise))
        chunk_state, latents_key, chunk_key = self.out_keys
        td.set(chunk_state, raw)
        td.set(latents_key, latents)
        return td.set(chunk_key, self.norm.denormalize_actions(chunk, raw))


class RefinementStep(_ExpertStep):
    """The refinement operator at offset ``o`` (``(B,)`` under ``offset``), over the cached context and
    chunk-start state: ``-> [latents, chunk]``. ``update_latents=False`` keeps the carried latents."""

    def __init__(self, operator: RefinementOperator, norm: Normalization, *, update_latents: bool = True,
                 context: NestedKey = Keys.CONTEXT, chunk_state: NestedKey = Keys.CHUNK_STATE,
                 tactile: NestedKey = Keys.TACTILE_TOKENS, noise: NestedKey = Keys.NOISE,
                 latents: NestedKey = Keys.LATENTS, offset: NestedKey = Keys.OFFSET,
                 chunk: NestedKey = Keys.CHUNK) -> None:
        super().__init__(operator, norm, [context, chunk_state, tactile, noise, latents, offset], [latents, chunk])
        self.update_latents = update_latents

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        context, chunk_state, tactile, noise, latents, offset = self.in_keys
        raw = td.get(chunk_state)
        new_latents, chunk = self.operator.from_tactile(
            td.get(context), self.norm.normalize_state(raw), self._tactile(td, tactile), td.get(latents),
            td.get(offset), td.get(noise), self.update_latents,
        )
        td.set(self.out_keys[0], new_latents)
        return td.set(self.out_keys[1], self.norm.denormalize_actions(chunk, raw))


def sequence(*steps: TensorDictModuleBase | None):
    """``TensorDictSequential`` of the given steps (None skipped), run in place.

    In place rather than with ``selected_out_keys``, which copies the TensorDict and writes the
    selection back on every call (about 0.5 ms per refinement of the tiny model); the policy drops
    the intermediates (``INTERMEDIATE_KEYS``) itself."""
    from tensordict.nn import TensorDictSequential

    return TensorDictSequential(*[s for s in steps if s is not None])


# Written by one step for the next and removed by ``ReTouchPolicy`` after the call.
INTERMEDIATE_KEYS = (Keys.TACTILE_TOKENS, Keys.OFFSET)


def build_steps(policy, keys: dict[str, NestedKey]) -> tuple[dict, dict]:
    """A ``ReTouchPolicy``'s steps by name and the sequences of ``full_pass`` and ``refine``
    (``"one_shot"``: refine with the latents kept); ``keys`` are its input keys (``set_keys``)."""
    operator = RefinementOperator(policy.fae, policy.cfg.flow_steps)
    steps = {
        "tactile": tactile_step(policy.fae, in_key=keys["tactile_window"]),
        "context": ContextStep(policy.backbone, policy.cfg.views, images=keys["images"],
                               instruction=keys["instruction"], task_id=keys["task_id"]),
        "foresight": ForesightStep(operator, policy, proprio=keys["proprio"]),
        "refine": RefinementStep(operator, policy),
        "one_shot": RefinementStep(operator, policy, update_latents=False),
    }
    pipelines = {
        "full_pass": sequence(steps["tactile"], steps["context"], steps["foresight"]),
        "refine": sequence(steps["tactile"], steps["refine"]),
        "one_shot": sequence(steps["tactile"], steps["one_shot"]),
    }
    return steps, pipelines


def _join(root: NestedKey, leaf: str) -> tuple[str, ...]:
    return (*((root,) if isinstance(root, str) else root), leaf)
