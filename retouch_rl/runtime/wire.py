"""The policy server's wire format: msgpack messages, arrays as one msgpack ext type.

An array travels as msgpack ext type ``ARRAY_EXT`` (1) whose payload is itself a msgpack array
``[dtype, shape, data]``: ``dtype`` one of ``DTYPES`` (``"float32"``, ``"uint8"``, ``"int64"``,
``"bool"``), ``shape`` a list of ints, ``data`` the C-order little-endian bytes. Nothing else is
decoded into an array, and nothing is unpickled. ``docs/runtime.md`` lists the messages.

Every decoding failure is a ``WireError`` naming the field (``tactile_window``, ``message``, ...)
and what was expected, which the server sends back as an ``error`` reply.
"""
from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np
import torch

from retouch_rl.schema import HISTORY, HORIZON, STATE_DIM, check_tensor

PROTOCOL = 1
ARRAY_EXT = 1
DTYPES = {"float32": np.float32, "uint8": np.uint8, "int64": np.int64, "bool": np.bool_}
DEFAULT_MAX_BYTES = 8 * 2**20  # a 224 px three-view observation is about 0.5 MB


class WireError(ValueError):
    """A message the server refuses; ``field`` names the offending entry."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(message)
        self.field = field


# --- arrays ------------------------------------------------------------------------------------
def _ext_default(obj: Any) -> Any:
    if isinstance(obj, torch.Tensor):
        obj = obj.detach().cpu().numpy()
    if isinstance(obj, np.ndarray):
        name = obj.dtype.name
        if name not in DTYPES:
            raise TypeError(f"array dtype {name} cannot be sent; expected one of {', '.join(DTYPES)}")
        data = np.ascontiguousarray(obj, dtype=obj.dtype.newbyteorder("<")).tobytes()
        return msgpack.ExtType(ARRAY_EXT, msgpack.packb([name, list(obj.shape), data]))
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot send a {type(obj).__name__}")


def _ext_hook(code: int, payload: bytes) -> Any:
    if code != ARRAY_EXT:
        raise WireError("message", f"message: unknown msgpack ext type {code}; arrays are ext type {ARRAY_EXT}")
    try:
        name, shape, data = msgpack.unpackb(payload)
    except (ValueError, TypeError, msgpack.UnpackException) as e:
        raise WireError("message", f"message: an array ext is not [dtype, shape, bytes] ({type(e).__name__})") from None
    if name not in DTYPES or not isinstance(shape, list) or not all(isinstance(s, int) and s >= 0 for s in shape):
        raise WireError("message", f"message: array header ({name!r}, {shape!r}) is not a known dtype "
                        f"({', '.join(DTYPES)}) with a list of sizes")
    dtype = np.dtype(DTYPES[name]).newbyteorder("<")
    if not isinstance(data, bytes) or len(data) != math.prod(shape) * dtype.itemsize:
        raise WireError("message", f"message: array of {name} {tuple(shape)} needs {math.prod(shape) * dtype.itemsize} "
                        f"bytes, got {len(data) if isinstance(data, bytes) else type(data).__name__}")
    return _Array(np.frombuffer(data, dtype=dtype).reshape(shape).astype(dtype.newbyteorder("=")))


class _Array:
    """A decoded array, kept apart from plain lists so a field can insist on an array."""

    __slots__ = ("value",)

    def __init__(self, value: np.ndarray) -> None:
        self.value = value


def pack(message: dict) -> bytes:
    """A message (tensors and arrays anywhere inside) as msgpack bytes."""
    return msgpack.packb(message, default=_ext_default, use_bin_type=True)


def unpack(data: bytes | str, max_bytes: int = DEFAULT_MAX_BYTES) -> dict:
    """Decode one message; refuse text frames, oversized or malformed bytes, non-map messages."""
    if isinstance(data, str):
        raise WireError("message", "message: a text frame; expected a binary msgpack map")
    if len(data) > max_bytes:
        raise WireError("message", f"message: {len(data)} bytes exceeds max_message_bytes={max_bytes}")
    try:
        message = msgpack.unpackb(data, ext_hook=_ext_hook, raw=False, strict_map_key=True)
    except WireError:
        raise
    except Exception as e:  # msgpack raises several unrelated types for garbage (ExtraData, ValueError, ...)
        raise WireError("message", f"message: not valid msgpack ({type(e).__name__})") from None
    if not isinstance(message, dict):
        raise WireError("message", f"message: expected a msgpack map, got {type(message).__name__}")
    return _plain(message)


def _plain(obj: Any) -> Any:
    """Replace decoded ``_Array`` wrappers by numpy arrays, recursively (lists stay lists)."""
    if isinstance(obj, _Array):
        return obj.value
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_plain(v) for v in obj]
    return obj


# --- fields of an observation ------------------------------------------------------------------
def array_field(message: dict, name: str, shape: tuple, dtype: str) -> torch.Tensor:
    """``message[name]`` as a tensor of ``shape`` (``None`` = any size) and ``dtype``, checked by
    the schema's validator (shape, dtype, finiteness), or a ``WireError`` naming ``name``."""
    want = "(" + ", ".join("H" if s is None else str(s) for s in shape) + ")"
    if name not in message:
        raise WireError(name, f"{name}: missing, expected a {dtype} array of shape {want}")
    value = message[name]
    if not isinstance(value, np.ndarray):
        raise WireError(name, f"{name}: expected a {dtype} array of shape {want} (msgpack ext {ARRAY_EXT}), "
                        f"got {type(value).__name__}")
    try:
        return check_tensor(name, torch.from_numpy(value), shape, batch_dims=0, dtype=getattr(torch, dtype))
    except ValueError as e:
        raise WireError(name, str(e)) from None


def observation(message: dict, views: tuple[str, ...], tactile_frame: tuple[int, ...] | None) -> dict[str, Any]:
    """The ``obs`` map of a request, checked: ``proprio`` (18,), ``tactile_window`` ``(10, *tactile_frame)``,
    e.g. (10, 5, 120, 3) (None: the policy reads no touch), ``images.<view>`` (H, W, 3) uint8, ``instruction``
    or ``task_id``."""
    obs = message.get("obs")
    if not isinstance(obs, dict):
        raise WireError("obs", f"obs: missing, expected a map with proprio ({STATE_DIM},), tactile_window, images, "
                        "instruction/task_id")
    out: dict[str, Any] = {"proprio": array_field(obs, "proprio", (STATE_DIM,), "float32")}
    if tactile_frame is not None:
        out["tactile_window"] = array_field(obs, "tactile_window", (HISTORY, *tactile_frame), "float32")
    images = obs.get("images")
    if not isinstance(images, dict):
        raise WireError("images", f"images: missing, expected a map {{view: (H, W, 3) uint8}} for views {list(views)}")
    out["images"] = {}
    for view in views:
        try:
            out["images"][view] = array_field(images, view, (None, None, 3), "uint8")
        except WireError as e:
            raise WireError(f"images.{view}", f"images.{e}") from None
    text, task = obs.get("instruction"), obs.get("task_id")
    if text is None and task is None:
        raise WireError("instruction", "instruction: missing; send instruction (a string) or task_id (an int)")
    if text is not None and not isinstance(text, str):
        raise WireError("instruction", f"instruction: expected a string, got {type(text).__name__}")
    if task is not None and (isinstance(task, bool) or not isinstance(task, int) or task < 0):
        raise WireError("task_id", f"task_id: expected an int >= 0, got {task!r}")
    out["instruction"], out["task_id"] = text, task
    return out


def noise_field(message: dict) -> torch.Tensor:
    return array_field(message, "noise", (HORIZON, STATE_DIM), "float32")


def int_field(message: dict, name: str, low: int, high: int) -> int:
    value = message.get(name)
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise WireError(name, f"{name}: expected an int in [{low}, {high}], got {value!r}")
    return value
