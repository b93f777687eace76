"""The data contract: every TensorDict key retouch-rl reads or writes, with its shape.

One place defines the keys, so the env, the collector, the dataset, the recipes and the modules
agree without importing each other. Shapes are per sample; leading batch dims come first, e.g.
``tactile_window`` is ``(*B, 10, 5, 120, 3)``. The tactile shapes are the built-in five-finger
hand's; another hand's come from its layout (``tactile_frame``, ``fields_for``). See ``docs/data.md``
for the prose version.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import torch

SCHEMA_VERSION = 1

# Sizes [SPEC 1].
NUM_FINGERS = 5
TAXELS_PER_FINGER = 120
FORCE_AXES = 3
HISTORY = 10  # 9 history frames + the current one
HORIZON = 16  # action chunk length H
SEGMENT = 4  # steps per future-tactile segment; HORIZON // SEGMENT segments
ARM_DOF = 6
HAND_DOF = 12
STATE_DIM = ARM_DOF + HAND_DOF
REFINE_OFFSETS = (4, 8, 12)
VIEWS = ("wrist", "front", "side")
FINGERS = ("thumb", "index", "middle", "ring", "little")
TACTILE_FRAME = (NUM_FINGERS, TAXELS_PER_FINGER, FORCE_AXES)
# The smallest std anything is normalized by (dataset statistics, the policy's buffers): a dimension
# that never moves in the demos (a joint the expert keeps still, an untouched taxel) keeps a finite scale.
STD_FLOOR = 1e-4  # the built-in hand's; another hand's: tactile_frame(layout)


class HandLayout(Protocol):
    """What the schema needs of a ``TactileLayout`` (``retouch_rl/layout.py``): its counts."""

    @property
    def num_fingers(self) -> int: ...

    @property
    def taxels_per_finger(self) -> int: ...


def tactile_frame(layout: HandLayout | None = None) -> tuple[int, int, int]:
    """``(F, N, 3)``: one tactile frame of ``layout``'s hand; ``TACTILE_FRAME`` when ``layout`` is None."""
    if layout is None:
        return TACTILE_FRAME
    return (layout.num_fingers, layout.taxels_per_finger, FORCE_AXES)


class Keys:
    """TensorDict keys. Observation keys sit at the root, as TorchRL envs emit them."""

    # Observations (env -> collector -> buffer).
    TACTILE = "tactile"  # (5, 120, 3) float32, N, current frame in each pad's frame
    TACTILE_WINDOW = "tactile_window"  # (10, 5, 120, 3) float32, oldest first, current last
    PROPRIO = "proprio"  # (18,) float32, rad: 6 arm joints then 12 hand joints
    IMAGES = "images"  # sub-TensorDict: one (H, W, 3) uint8 image per view in VIEWS
    INSTRUCTION = "instruction"  # str (NonTensorData), one per task
    TASK_ID = "task_id"  # () int64, index into the task list of the dataset/env
    # Per-step action and episode bookkeeping.
    ACTION = "action"  # (18,) float32, absolute joint-position command, rad
    EXPERT_ACTION = "expert_action"  # (18,) float32, the scripted expert's command at this state
    # The DAgger label of a chunk start (``make_env(expert_chunks=True)``; envs/counterfactual.py).
    LABELLED = ("expert_chunk", "labelled")  # () bool, this step carries a label (every 16th step)
    LABEL_CHUNK = ("expert_chunk", "action")  # (16, 18) float32, the expert's chunk from this state
    LABEL_TACTILE = ("expert_chunk", "tactile")  # (16, 5, 120, 3) float32, the touch that follows it
    LABEL_MASK = ("expert_chunk", "mask")  # (16,) bool, False past the counterfactual's end
    # Privileged contact state for the contact metrics (``make_env(contact_state=True)``), never a
    # policy input: the true contact mechanics, not the sensor model's report.
    CONTACT = "contact"
    PAD_FORCE = ("contact", "pad_force")  # (5, 3) float32, N, true resultant force on each pad, pad frame
    OBJECT_VELOCITY = ("contact", "object_velocity")  # (5, 3) float32, m/s, the task object's velocity
    # at each pad's centre relative to the pad, pad frame (only for tasks that name their object)
    PULLING = ("contact", "pulling")  # () bool, the task's own pull acts on its object (BottleGrasp pull)
    SCORE = "score"  # () float32 in [0, 1], rubric credit earned so far
    SUCCESS = "success"  # () bool
    EPISODE = "episode"  # () int64, episode index within a dataset
    STEP = "step"  # () int64, step index within its episode
    # Training windows (dataset -> recipe).
    ACTION_CHUNK = "action_chunk"  # (16, 18) float32, A[t:t+16]
    ACTION_MASK = "action_mask"  # (16,) bool, False where the chunk ran past the episode end
    FUTURE_TACTILE = "future_tactile"  # (16, 5, 120, 3) float32, tau[t:t+16]
    OFFSET_TACTILE_WINDOWS = "offset_tactile_windows"  # (3, 10, 5, 120, 3), T_{t+o}, o in 4/8/12
    # Tactile-Patch Encoder outputs (default out keys of its TensorDict wrapper).
    TACTILE_TOKENS = "tactile_tokens"  # (2F, D) = (10, D): 5 pooled-history finger tokens, then 5 current
    FUTURE_TACTILE_TOKENS = "future_tactile_tokens"  # (20, D): 4 segments x 5 fingers, segment-major
    TACTILE_FRAME_TOKENS = "tactile_frame_tokens"  # (5, D): one token per finger of one frame
    # Policy state carried in the rollout TensorDict (collector <-> policy).
    POLICY = "policy"
    PHASE = ("policy", "phase")  # () int64, steps executed in the current chunk, 0..15
    CHUNK = ("policy", "chunk")  # (16, 18) float32, current chunk, aligned with its start
    NOISE = ("policy", "noise")  # (16, 18) float32, the chunk's flow-matching noise sample
    LATENTS = ("policy", "latents")  # (20, D) float32, the latest refined tactile latents
    CHUNK_STATE = ("policy", "chunk_state")  # (18,) float32, s_k, proprio at the chunk start
    CONTEXT = ("policy", "context")  # sub-TensorDict, the backbone's per-layer K/V cache
    OFFSET = ("policy", "offset")  # () int64, o of a refine call: its RefinementStep's input, never carried


@dataclass(frozen=True)
class Field:
    """A key's per-sample shape, dtype and value range."""

    key: str | tuple[str, ...]
    shape: tuple[int, ...]
    dtype: torch.dtype
    low: float | None = None
    high: float | None = None
    finite: bool = True


FIELDS: dict[str, Field] = {
    "tactile": Field(Keys.TACTILE, TACTILE_FRAME, torch.float32),
    "tactile_window": Field(Keys.TACTILE_WINDOW, (HISTORY, *TACTILE_FRAME), torch.float32),
    "proprio": Field(Keys.PROPRIO, (STATE_DIM,), torch.float32),
    "action": Field(Keys.ACTION, (STATE_DIM,), torch.float32),
    "action_chunk": Field(Keys.ACTION_CHUNK, (HORIZON, STATE_DIM), torch.float32),
    "action_mask": Field(Keys.ACTION_MASK, (HORIZON,), torch.bool, finite=False),
    "future_tactile": Field(Keys.FUTURE_TACTILE, (HORIZON, *TACTILE_FRAME), torch.float32),
    "offset_tactile_windows": Field(
        Keys.OFFSET_TACTILE_WINDOWS, (len(REFINE_OFFSETS), HISTORY, *TACTILE_FRAME), torch.float32
    ),
    "score": Field(Keys.SCORE, (), torch.float32, low=0.0, high=1.0),
    "phase": Field(Keys.PHASE, (), torch.int64, low=0, high=HORIZON - 1, finite=False),
}


TACTILE_FIELDS = ("tactile", "tactile_window", "future_tactile", "offset_tactile_windows")  # shapes end in a frame


def fields_for(layout: HandLayout | None = None) -> dict[str, Field]:
    """``FIELDS`` with the tactile shapes of ``layout``'s hand (``FIELDS`` itself when None)."""
    if layout is None:
        return FIELDS
    frame = tactile_frame(layout)
    return {name: dataclasses.replace(f, shape=f.shape[:-3] + frame) if name in TACTILE_FIELDS else f
            for name, f in FIELDS.items()}


def _fmt(shape: Sequence[int]) -> str:
    return "(" + ", ".join(str(s) for s in shape) + ")"


def check_tensor(
    name: str,
    x: torch.Tensor,
    shape: Sequence[int | None],
    *,
    batch_dims: int | None = None,
    dtype: torch.dtype | None = None,
    finite: bool = True,
    low: float | None = None,
    high: float | None = None,
) -> torch.Tensor:
    """Validate ``x`` against a trailing ``shape`` (``None`` = any size) and return it unchanged.

    ``batch_dims`` fixes how many leading dims may precede ``shape`` (``None`` = any number).
    Raises ``ValueError`` naming ``name``, the expected and the actual shape, dtype or range.
    Nothing is broadcast: a missing or extra dim is an error.
    """
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    shape = tuple(shape)
    want = ("*B, " if batch_dims is None else "B, " * batch_dims) + _fmt(shape)[1:]
    lead = x.ndim - len(shape)
    ok = lead >= 0 and (batch_dims is None or lead == batch_dims)
    ok = ok and all(s is None or s == d for s, d in zip(shape, x.shape[lead:]))
    if not ok:
        raise ValueError(f"{name}: expected shape ({want}, got {_fmt(x.shape)}")
    if dtype is not None and x.dtype != dtype:
        raise ValueError(f"{name}: expected dtype {dtype}, got {x.dtype}")
    if finite and x.is_floating_point() and not torch.isfinite(x).all():
        bad = (~torch.isfinite(x)).sum().item()
        raise ValueError(f"{name}: {bad} non-finite values (NaN or inf) in shape {_fmt(x.shape)}")
    if low is not None and x.numel() and x.min() < low:
        raise ValueError(f"{name}: values must be >= {low}, got min {x.min().item():.6g}")
    if high is not None and x.numel() and x.max() > high:
        raise ValueError(f"{name}: values must be <= {high}, got max {x.max().item():.6g}")
    return x


def check_field(field: str, x: torch.Tensor, *, batch_dims: int | None = None,
                layout: HandLayout | None = None) -> torch.Tensor:
    """Validate ``x`` against the schema entry ``FIELDS[field]``, with ``layout``'s tactile shapes when given."""
    f = fields_for(layout)[field]
    return check_tensor(
        field, x, f.shape, batch_dims=batch_dims, dtype=f.dtype, finite=f.finite, low=f.low, high=f.high
    )
