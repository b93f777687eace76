"""Lossless PNG images (8-bit gray/RGB/RGBA) through Pillow.

LeRobot's ``image`` features are PNG bytes inside the parquet files. Pillow encodes and decodes
them; this module pins the one format we accept and names the image in every error.

Pillow skips the crc32 of the pixel chunks, and a flipped bit inside a deflate stream often
still inflates, to wrong pixels. So before Pillow sees the bytes, every chunk's crc32 is checked
(one C call per chunk): a damaged image is a ``ValueError`` naming it, never silent garbage or
a ``zlib.error``/``OSError`` that says nothing of which image it was.
"""
from __future__ import annotations

import io
import struct
import zlib

import numpy as np
from PIL import Image

_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_MODES = ("L", "RGB", "RGBA")  # 8-bit gray/RGB/RGBA; gray is replicated and alpha dropped
# What Pillow raises on a stream that passes the crc check but does not decode.
_DECODE_ERRORS = (OSError, SyntaxError, EOFError, ValueError, zlib.error, struct.error)


def encode_png(img: np.ndarray, level: int = 1) -> bytes:
    """``(H, W, 3)`` uint8 -> PNG bytes (zlib ``level``: 1 is fast, 9 is small)."""
    if not isinstance(img, np.ndarray) or img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"image: expected (H, W, 3) uint8, got {getattr(img, 'shape', type(img).__name__)} "
                         f"{getattr(img, 'dtype', '')}")
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(img)).save(buf, format="PNG", compress_level=int(level))
    return buf.getvalue()


def decode_png(data: bytes, name: str = "image") -> np.ndarray:
    """PNG bytes -> ``(H, W, 3)`` uint8 (gray is replicated, alpha dropped)."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ValueError(f"{name}: expected PNG bytes, got {type(data).__name__}")
    data = bytes(data)
    _check_chunks(data, name)
    try:
        with Image.open(io.BytesIO(data), formats=["PNG"]) as im:
            im.load()
            mode, rgb = im.mode, np.array(im.convert("RGB"))  # writable, as callers may edit it
    except _DECODE_ERRORS as e:
        raise ValueError(f"{name}: corrupt PNG ({type(e).__name__}: {' '.join(str(e).split())[:200]})") from None
    if mode not in _MODES:
        raise ValueError(f"{name}: unsupported PNG (mode {mode}); expected 8-bit gray/RGB/RGBA")
    return rgb


def _check_chunks(data: bytes, name: str) -> None:
    """The signature, an 8-bit IHDR first, every chunk whole with a matching crc32, IEND last."""
    if data[:8] != _SIGNATURE:
        raise ValueError(f"{name}: not a PNG image")
    if data[12:16] != b"IHDR" or len(data) < 33:
        raise ValueError(f"{name}: corrupt PNG (no IHDR chunk first)")
    if data[24] != 8:  # Pillow reads 16-bit RGB as 8-bit without a word: refuse it here
        raise ValueError(f"{name}: unsupported PNG (bit depth {data[24]}); expected 8-bit gray/RGB/RGBA")
    view, pos = memoryview(data), 8
    while pos < len(data):
        if pos + 12 > len(data):
            raise ValueError(f"{name}: corrupt PNG (truncated chunk header at byte {pos})")
        (length,) = struct.unpack_from(">I", data, pos)
        end = pos + 12 + length
        if end > len(data):
            raise ValueError(f"{name}: corrupt PNG (chunk at byte {pos} needs {length} bytes, {len(data) - pos - 12} left)")
        kind = data[pos + 4 : pos + 8]
        (crc,) = struct.unpack_from(">I", data, end - 4)
        if zlib.crc32(view[pos + 4 : end - 4]) != crc:
            raise ValueError(f"{name}: corrupt PNG (crc32 of chunk {kind!r} at byte {pos} does not match)")
        pos = end
        if kind == b"IEND":
            return
    raise ValueError(f"{name}: corrupt PNG (no IEND chunk: truncated)")
