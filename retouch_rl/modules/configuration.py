"""Configuration of the ReTouch policy: size presets and the ablation/baseline variants [SPEC 3, 9].

One dataclass names every hyper-parameter of the policy. ``PolicyConfig.preset(name)`` gives the
three sizes: ``tiny`` (tests), ``small`` (the CPU default: a heavy context and a light expert, so a
cached refinement costs a fraction of a full pass) and ``paper`` (pi0's shapes: a 2048-wide, 18-layer
Gemma-like context, a 1024-wide 18-layer expert with 8 heads, alignment at layer 12, TPE
8 -> 256 -> 1024). Variants are switches of the same code, looked up in ``VARIANTS``.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

from retouch_rl.schema import HORIZON, SEGMENT, VIEWS

VISION = ("patch", "keypoints")
ACTIONS = ("absolute", "delta")  # chunk representation: joint targets, or targets minus the chunk-start state


@dataclass(frozen=True)
class VariantSwitches:
    """What a variant changes. Every variant runs the same modules with these switches.

    Attributes:
        tactile: how touch enters the expert: ``"tpe"`` (10 Tactile-Patch Encoder tokens), ``"flat"``
            (the same 10 tokens from an MLP on flattened raw taxels), ``"history_token"`` (one token
            from an MLP on the whole 10-frame window), ``"state"`` (the current frame flattened
            into the state token) or ``"none"``.
        foresight: the 20 foresight queries (FAE) / future-tactile tokens (HAE), the HAE and the
            alignment loss.
        update: the random-offset refinement loss ``L_update``.
        refine_latents: refinement rewrites the latents (False: the offset-0 latents stay fixed).
        aux_force_queries: Tactile-VLA's auxiliary force-query tokens (never seen by actions).
    """

    tactile: str = "tpe"
    foresight: bool = True
    update: bool = True
    refine_latents: bool = True
    aux_force_queries: int = 0
    description: str = ""


VARIANTS: dict[str, VariantSwitches] = {
    "full": VariantSwitches(description="ReTouch: TPE, foresight queries + HAE alignment, refinement"),
    "no_tpe": VariantSwitches(tactile="flat", description="w/o Tactile-Patch Encoder: flattened taxels -> MLP"),
    "no_future_tactile": VariantSwitches(
        foresight=False, description="w/o future tactile prediction: no queries, no alignment, updates kept"
    ),
    "fixed_latents": VariantSwitches(
        refine_latents=False, description="w/o tactile-prediction refinement: offset-0 latents kept"
    ),
    "pi0": VariantSwitches(tactile="none", foresight=False, update=False, description="pi0: no touch"),
    "pi0_tactile": VariantSwitches(
        tactile="state", foresight=False, update=False, description="pi0 + tactile: current frame in the state"
    ),
    "tactile_vla": VariantSwitches(
        tactile="history_token",
        foresight=False,
        update=False,
        aux_force_queries=HORIZON,
        description="Tactile-VLA: 10-frame history -> one prefix token, 16 auxiliary force queries",
    ),
}


@dataclass
class PolicyConfig:
    """Every hyper-parameter of the ReTouch policy. Defaults are the ``small`` preset."""

    name: str = "small"  # the size preset these values came from
    variant: str = "full"
    # Vision (modules/image_tokenizers.py): a tokenizer shared by the views, plus a per-view embedding.
    views: tuple[str, ...] = VIEWS
    image_size: int = 96  # square input; other sizes are aspect-padded and resized to it
    vision: str = "patch"  # patch (ViT patches, pi0's shape) | keypoints (conv stem + spatial softmax)
    patch_size: int = 8
    keypoints: int = 16  # tokens per view with vision=keypoints
    conv_channels: int = 64  # width of the keypoint tokenizer's conv stem (a multiple of 16)
    # Actions: the env always gets absolute joint targets; ``delta`` is how the experts see them.
    actions: str = "delta"
    # Language: instruction bytes (no tokenizer to download), grouped into byte patches; + task id.
    max_text_bytes: int = 64
    text_patch: int = 4
    num_tasks: int = 7  # rows of the task embedding (+1 "unknown"); train sets it from the dataset's task list
    tasks: tuple[str, ...] = ()  # the task names in task-id order; () is the built-in seven (TASKS)
    # Context backbone (the VLM's place): per-layer K/V are cached once per chunk.
    num_layers: int = 4  # shared by the backbone and both experts (layer-wise joint attention)
    ctx_dim: int = 384
    ctx_heads: int = 12
    ctx_mlp: int = 1536
    head_dim: int = 32  # shared by backbone and experts, so the experts can read the cache
    kv_heads: int = 2  # grouped-query attention; the cache holds kv_heads heads per layer
    # Action experts (HAE and FAE share this architecture).
    expert_dim: int = 128
    expert_heads: int = 4
    expert_mlp: int = 256
    # Touch.
    tpe_preset: str = "small"
    theta_c: float = 1.0  # contact threshold in policy training [SPEC 2]
    flat_hidden: int = 128  # hidden width of the flattened-taxel MLPs of the baselines
    # Alignment and losses [SPEC 3-5].
    align_layer: int = 3  # 1-based: latents are the residual stream after this many expert layers
    projector_dim: int = 128
    lambda_align: float = 0.1
    aux_force_weight: float = 0.2  # Tactile-VLA's force-query MSE weight
    # Flow matching [SPEC 4].
    flow_steps: int = 10
    time_beta: tuple[float, float] = (1.5, 1.0)
    time_min: float = 0.001
    time_embed_dim: int = 64
    norm_eps: float = 1e-6

    def __post_init__(self) -> None:
        self.views = tuple(self.views)
        self.time_beta = (float(self.time_beta[0]), float(self.time_beta[1]))
        self.tasks = tuple(self.tasks)
        self.validate()

    @property
    def switches(self) -> VariantSwitches:
        return VARIANTS[self.variant]

    def slots_for(self, num_fingers: int) -> int:
        """Foresight-query / future-tactile tokens of a hand: one per finger per 4-step segment of
        the horizon (20 for five fingers), 0 for variants without them."""
        return (HORIZON // SEGMENT) * num_fingers if self.switches.foresight else 0

    @property
    def task_names(self) -> tuple[str, ...]:
        """The task of each task id: ``tasks``, or the built-in seven when none are stored (a
        checkpoint saved before task lists were stored, or one trained on the built-in list)."""
        if self.tasks:
            return self.tasks
        from retouch_rl.envs.task import TASKS

        if self.num_tasks != len(TASKS):
            raise ValueError(f"tasks: this config has {self.num_tasks} task ids and no task names; "
                             f"only the built-in {len(TASKS)} are known by default")
        return TASKS

    def task_id(self, task: str) -> int:
        """The policy's id of ``task``; a task it was not trained on is a ``ValueError``."""
        names = self.task_names
        if task not in names:
            raise ValueError(f"task: the policy was not trained on {task!r}; its tasks: {list(names)}")
        return names.index(task)

    @property
    def tokens_per_view(self) -> int:
        return self.keypoints if self.vision == "keypoints" else (self.image_size // self.patch_size) ** 2

    @property
    def text_tokens(self) -> int:
        return self.max_text_bytes // self.text_patch

    @property
    def context_len(self) -> int:
        """Context tokens: image patches of every view, text byte-patches, one task token."""
        return len(self.views) * self.tokens_per_view + self.text_tokens + 1

    def validate(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"variant: expected one of {sorted(VARIANTS)}, got {self.variant!r}")
        if self.vision not in VISION:
            raise ValueError(f"vision: expected one of {VISION}, got {self.vision!r}")
        if self.actions not in ACTIONS:
            raise ValueError(f"actions: expected one of {ACTIONS}, got {self.actions!r}")
        if self.vision == "keypoints" and (self.keypoints < 1 or self.conv_channels % 16):
            raise ValueError(f"keypoints/conv_channels: expected >= 1 and a multiple of 16, "
                             f"got {self.keypoints} and {self.conv_channels}")
        if self.image_size % self.patch_size:
            raise ValueError(f"image_size: expected a multiple of patch_size={self.patch_size}, got {self.image_size}")
        if self.max_text_bytes % self.text_patch:
            raise ValueError(f"max_text_bytes: expected a multiple of text_patch={self.text_patch}")
        if self.ctx_heads % self.kv_heads or self.expert_heads % self.kv_heads:
            raise ValueError(
                f"kv_heads: must divide ctx_heads={self.ctx_heads} and expert_heads={self.expert_heads}, "
                f"got {self.kv_heads}"
            )
        if not 1 <= self.align_layer <= self.num_layers:
            raise ValueError(f"align_layer: expected 1..{self.num_layers}, got {self.align_layer}")
        if self.flow_steps < 1:
            raise ValueError(f"flow_steps: expected >= 1, got {self.flow_steps}")
        if self.num_tasks < 1:
            raise ValueError(f"num_tasks: expected >= 1, got {self.num_tasks}")
        if self.tasks and (len(self.tasks) != self.num_tasks or len(set(self.tasks)) != len(self.tasks)):
            raise ValueError(f"tasks: expected {self.num_tasks} distinct task names (num_tasks), got {list(self.tasks)}")

    # --- presets and Hydra -------------------------------------------------------------------
    @classmethod
    def preset(cls, name: str, **overrides: Any) -> PolicyConfig:
        """The named size preset (``tiny``, ``small``, ``paper``) with optional field overrides."""
        if name not in PRESETS:
            raise ValueError(f"preset: expected one of {sorted(PRESETS)}, got {name!r}")
        return dataclasses.replace(PRESETS[name], **overrides)

    @classmethod
    def from_dict(cls, model: Mapping[str, Any], variant: Mapping[str, Any] | str | None = None) -> PolicyConfig:
        """Build from a Hydra ``model`` group node (all fields) and a ``variant`` node (``name``)."""
        fields = {f.name for f in dataclasses.fields(cls)}
        values: dict[str, Any] = {k: (tuple(v) if isinstance(v, list) else v) for k, v in dict(model).items()}
        unknown = set(values) - fields
        if unknown:
            raise ValueError(f"model: unknown PolicyConfig fields {sorted(unknown)}")
        if variant is not None:
            values["variant"] = variant if isinstance(variant, str) else variant["name"]
        return cls(**values)

    @classmethod
    def from_stored(cls, values: Mapping[str, Any]) -> PolicyConfig:
        """Rebuild the config saved with a checkpoint or export (``to_dict``). One saved before the
        ``actions`` field existed modelled absolute joint targets."""
        return cls(**{"actions": "absolute", **values})

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly dict (tuples as lists); ``PolicyConfig.from_stored(d)`` round-trips it. The
        built-in task list (``tasks=()``) is left out, so the config of a policy over the seven
        tasks reads as before task names were stored (its runs still resume)."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()
                if not (k == "tasks" and not v)}


@dataclass
class BaselineConfig:
    """What the baseline families' configs (ViTacFormer, RDP) share: the shared image tokenizer's
    inputs, the task ids, the named size presets and the stored form. A subclass sets ``LABEL``
    (its error-message prefix) and, after its presets are built, ``PRESETS``."""

    LABEL: ClassVar[str] = "baseline"
    PRESETS: ClassVar[Mapping[str, Any]] = {}

    name: str = "small"
    # Vision: the project's image tokenizer (modules/image_tokenizers.py), ``vision_config``'s ctx_dim wide.
    views: tuple[str, ...] = VIEWS
    image_size: int = 96
    vision: str = "patch"
    patch_size: int = 8
    keypoints: int = 16
    conv_channels: int = 64
    num_tasks: int = 7
    # The task of each task id, as the training data listed them; empty: the built-in seven.
    tasks: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        self.views, self.tasks = tuple(self.views), tuple(self.tasks)
        self.validate()

    def validate(self) -> None:
        if self.num_tasks < 1:
            raise ValueError(f"{self.LABEL}.num_tasks: expected an integer >= 1, got {self.num_tasks}")
        if self.vision not in VISION:
            raise ValueError(f"{self.LABEL}.vision: expected one of {VISION}, got {self.vision!r}")
        if self.tasks and len(self.tasks) != self.num_tasks:
            raise ValueError(f"{self.LABEL}.tasks: expected num_tasks={self.num_tasks} names (or none), "
                             f"got {list(self.tasks)}")

    def image_config(self, ctx_dim: int) -> PolicyConfig:
        """The ``PolicyConfig`` the shared image tokenizer reads: these vision fields, ``ctx_dim`` wide.
        Building it runs the tokenizer's own checks (image_size a multiple of patch_size, ...)."""
        return PolicyConfig.preset("tiny", views=self.views, image_size=self.image_size, vision=self.vision,
                                   patch_size=self.patch_size, keypoints=self.keypoints,
                                   conv_channels=self.conv_channels, ctx_dim=ctx_dim)

    @property
    def task_names(self) -> tuple[str, ...]:
        """The task of each task id (``PolicyConfig.task_names``' rule)."""
        if self.tasks:
            return self.tasks
        from retouch_rl.envs.task import TASKS

        return tuple(TASKS)

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> Any:
        """The named size preset (``tiny``, ``small``, ``paper``) with optional field overrides."""
        if name not in cls.PRESETS:
            raise ValueError(f"{cls.LABEL} preset: expected one of {sorted(cls.PRESETS)}, got {name!r}")
        return dataclasses.replace(cls.PRESETS[name], **overrides)

    def to_dict(self) -> dict[str, Any]:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_stored(cls, values: Mapping[str, Any]) -> Any:
        """Rebuild the config saved with a checkpoint or export (``to_dict``, plus its ``family``);
        a field this config does not have is refused."""
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - fields - {"family"})
        if unknown:
            raise ValueError(f"{cls.LABEL} config: unknown fields {unknown}")
        return cls(**{k: v for k, v in values.items() if k in fields})


# The size presets, the one source of Hydra's ``model`` group (registered by ``retouch_rl.configs``).
PRESETS: dict[str, PolicyConfig] = {
    "tiny": PolicyConfig(
        name="tiny", actions="absolute", image_size=32, patch_size=16, max_text_bytes=32, text_patch=4,
        num_layers=2, ctx_dim=64, ctx_heads=4, ctx_mlp=128, head_dim=16, kv_heads=2,
        expert_dim=32, expert_heads=2, expert_mlp=64, tpe_preset="tiny", flat_hidden=32,
        align_layer=1, projector_dim=32, time_embed_dim=16,
    ),
    "small": PolicyConfig(),
    "paper": PolicyConfig(
        name="paper", actions="absolute", image_size=224, patch_size=14, max_text_bytes=192, text_patch=4,
        num_layers=18, ctx_dim=2048, ctx_heads=8, ctx_mlp=16384, head_dim=256, kv_heads=1,
        expert_dim=1024, expert_heads=8, expert_mlp=4096, tpe_preset="paper", flat_hidden=1024,
        align_layer=12, projector_dim=1024, time_embed_dim=1024,
    ),
}

PRESET_NOTES = {
    "tiny": "for tests: about 0.14M parameters, 32x32 images",
    "small": "the CPU default: a heavy context (384 wide, 3 x 144 patches) and a light 128-wide expert",
    "paper": "pi0's shapes: 2048-wide 18-layer context, 1024-wide 18-layer experts, alignment at layer 12",
}
