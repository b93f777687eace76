"""A minimal lossless PNG codec (8-bit gray/RGB/RGBA, no interlace), in numpy + zlib.

LeRobot's ``image`` features are PNG bytes inside the parquet files; Pillow is not a dependency
here, so this small codec writes and reads them. Encoding uses filter type 0 on every row, which
every PNG reader accepts; decoding handles all five row filters. Decoding checks every chunk's
crc32 and turns any malformed input (a bad zlib stream, a short chunk, a wrong size) into a
``ValueError`` naming the image, so a corrupt file never surfaces as ``zlib.error``.
"""
from __future__ import annotations

import struct
import zlib

import numpy as np

_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_CHANNELS = {0: 1, 2: 3, 6: 4}  # PNG colour type -> channels


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def encode_png(img: np.ndarray, level: int = 1) -> bytes:
    """``(H, W, 3)`` uint8 -> PNG bytes."""
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"image: expected (H, W, 3) uint8, got {img.shape} {img.dtype}")
    h, w, _ = img.shape
    raw = np.concatenate([np.zeros((h, 1), np.uint8), np.ascontiguousarray(img).reshape(h, w * 3)], 1)
    header = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return _SIGNATURE + _chunk(b"IHDR", header) + _chunk(b"IDAT", zlib.compress(raw.tobytes(), level)) + _chunk(b"IEND", b"")


def decode_png(data: bytes, name: str = "image") -> np.ndarray:
    """PNG bytes -> ``(H, W, 3)`` uint8 (gray is replicated, alpha dropped)."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ValueError(f"{name}: expected PNG bytes, got {type(data).__name__}")
    data = bytes(data)
    try:
        return _decode(data, name)
    except (zlib.error, struct.error) as e:  # the codec's own errors say nothing of which image
        raise ValueError(f"{name}: corrupt PNG ({type(e).__name__}: {e})") from None


def _decode(data: bytes, name: str) -> np.ndarray:
    if data[:8] != _SIGNATURE:
        raise ValueError(f"{name}: not a PNG image")
    pos, idat, header = 8, [], None
    while pos < len(data):
        (length,) = struct.unpack(">I", data[pos : pos + 4])
        kind, body = data[pos + 4 : pos + 8], data[pos + 8 : pos + 8 + length]
        (crc,) = struct.unpack(">I", data[pos + 8 + length : pos + 12 + length])
        if zlib.crc32(kind + body) & 0xFFFFFFFF != crc:
            raise ValueError(f"{name}: corrupt PNG (crc32 of chunk {kind!r} at byte {pos} does not match)")
        pos += 12 + length
        if kind == b"IHDR":
            header = struct.unpack(">IIBBBBB", body)
        elif kind == b"IDAT":
            idat.append(body)
        elif kind == b"IEND":
            break
    if header is None:
        raise ValueError(f"{name}: PNG without IHDR")
    w, h, depth, ctype, _, _, interlace = header
    if depth != 8 or ctype not in _CHANNELS or interlace:
        raise ValueError(f"{name}: unsupported PNG (bit depth {depth}, colour type {ctype}, interlace {interlace}); expected 8-bit gray/RGB/RGBA")
    c = _CHANNELS[ctype]
    raw = zlib.decompress(b"".join(idat))
    if len(raw) != h * (1 + w * c):
        raise ValueError(f"{name}: corrupt PNG ({len(raw)} bytes of pixel rows, expected {h * (1 + w * c)} for {w}x{h})")
    rows = np.frombuffer(raw, np.uint8).reshape(h, 1 + w * c)
    out = _unfilter(rows[:, 0], rows[:, 1:].astype(np.int32), c, name).reshape(h, w, c)
    if c == 1:
        out = np.repeat(out, 3, axis=2)
    return np.ascontiguousarray(out[:, :, :3])


def _unfilter(kinds: np.ndarray, rows: np.ndarray, bpp: int, name: str) -> np.ndarray:
    out = np.zeros_like(rows)
    prev = np.zeros(rows.shape[1], np.int32)
    for y, kind in enumerate(kinds):
        x = rows[y]
        if kind == 0:
            cur = x
        elif kind == 1:  # Sub: running sum per channel along the row
            cur = np.cumsum(x.reshape(-1, bpp), 0).reshape(-1) % 256
        elif kind == 2:  # Up
            cur = (x + prev) % 256
        elif kind in (3, 4):  # Average, Paeth: sequential along the row
            cur = x.copy()
            for i in range(len(x)):
                left = cur[i - bpp] if i >= bpp else 0
                if kind == 3:
                    cur[i] = (x[i] + (left + prev[i]) // 2) % 256
                else:
                    ul = prev[i - bpp] if i >= bpp else 0
                    p = left + prev[i] - ul
                    pa, pb, pc = abs(p - left), abs(p - prev[i]), abs(p - ul)
                    pred = left if pa <= pb and pa <= pc else (prev[i] if pb <= pc else ul)
                    cur[i] = (x[i] + pred) % 256
        else:
            raise ValueError(f"{name}: corrupt PNG (row filter {kind})")
        out[y] = cur
        prev = cur
    return out.astype(np.uint8)
