"""TorchRL's VLA key names for retouch-rl's data [torchrl.data.vla].

TorchRL 0.14 names the entries of Vision-Language-Action data (``torchrl.data.vla``), as LeRobot
does. Our own names stay the default (they are what the env emits and the dataset stores); this map
lets a window, a batch or a policy speak TorchRL's names at the boundary.

One entry is not a rename: ``action_mask`` is True where a chunk step is valid, while TorchRL's and
LeRobot's ``action_is_pad`` is True where it ran past the episode end, so one is the other negated.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data.vla import (
    ACTION_CHUNK_KEY,
    ACTION_IS_PAD_KEY,
    IMAGE_KEY,
    INSTRUCTION_KEY,
    STATE_KEY,
)

from retouch_rl.schema import Keys

# Ours -> TorchRL's, for the entries that are the same data under another name.
TORCHRL_VLA_KEYS: dict[NestedKey, NestedKey] = {
    Keys.PROPRIO: STATE_KEY,
    Keys.IMAGES: IMAGE_KEY,
    Keys.INSTRUCTION: INSTRUCTION_KEY,
    Keys.ACTION_CHUNK: ACTION_CHUNK_KEY,
}


def uses_torchrl_vla(td: TensorDictBase) -> bool:
    """Whether ``td`` holds any entry under one of TorchRL's VLA names (``action_is_pad`` included)."""
    keys = td.keys(include_nested=True)
    return ACTION_IS_PAD_KEY in keys or any(theirs in keys for theirs in TORCHRL_VLA_KEYS.values())


def to_torchrl_vla(td: TensorDictBase) -> TensorDictBase:
    """Renames ``td``'s entries to TorchRL's VLA keys in place and returns it.

    ``action_mask`` ``(*B, 16)`` bool becomes ``action_is_pad`` ``= ~action_mask``. Keys absent from
    ``td`` are skipped; every other entry is left as it is. An entry present under both names is a
    ``ValueError``, raised before anything is renamed: which one holds the data is not ours to guess.
    """
    return _convert(td, list(TORCHRL_VLA_KEYS.items()), (Keys.ACTION_MASK, ACTION_IS_PAD_KEY))


def from_torchrl_vla(td: TensorDictBase) -> TensorDictBase:
    """The inverse of :func:`to_torchrl_vla`: TorchRL's VLA keys back to ours, in place."""
    _convert(td, [(theirs, ours) for ours, theirs in TORCHRL_VLA_KEYS.items()], (ACTION_IS_PAD_KEY, Keys.ACTION_MASK))
    for root in {theirs[0] for theirs in TORCHRL_VLA_KEYS.values() if isinstance(theirs, tuple)}:
        if root in td.keys() and td.get(root).is_empty():
            del td[root]  # the renames leave TorchRL's containers behind, empty
    return td


def _convert(td: TensorDictBase, renames: list[tuple[NestedKey, NestedKey]],
             negate: tuple[NestedKey, NestedKey]) -> TensorDictBase:
    """Renames ``src -> dst`` for each pair of ``renames`` and negates the mask ``negate``, after
    checking all of them, so a refused batch is left as it was."""
    keys = td.keys(include_nested=True)
    present = [(src, dst) for src, dst in [*renames, negate] if src in keys]
    for src, dst in present:
        if dst in keys:
            raise ValueError(f"{src} and {dst}: the batch holds both names of one entry; expected one of them")
    src, dst = negate
    if src in keys and td.get(src).dtype != torch.bool:
        # ``~`` of an integer mask is a bitwise not (1 -> -2), which would still read as True
        raise ValueError(f"{src}: expected a bool (*B, 16) mask, got dtype {td.get(src).dtype}")
    for old, new in present:
        if old == src:
            td.set(dst, ~td.pop(src))
        else:
            td.rename_key_(old, new)
    return td
