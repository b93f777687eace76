"""Per-view MP4 files for LeRobot ``video`` features, through the ffmpeg binary of imageio-ffmpeg.

Export encodes with ``libx264rgb`` at ``-crf 0``: lossless in RGB, so a round trip through video
gives back the stored bytes. Import reads any codec the bundled ffmpeg decodes (LeRobot's AV1 and
H.264 included) as a forward-only stream, so memory holds one episode's frames, not a file's.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

CODEC = "libx264rgb"
PIX_FMT = "gbrp"  # what libx264rgb stores for rgb24 input


class VideoWriter:
    """Appends ``(N, H, W, 3)`` uint8 frames to one MP4 file."""

    def __init__(self, path: Path, height: int, width: int, fps: float) -> None:
        import imageio_ffmpeg

        path.parent.mkdir(parents=True, exist_ok=True)
        self.path, self.frames = path, 0
        self._w = imageio_ffmpeg.write_frames(
            str(path), (width, height), fps=fps, codec=CODEC, pix_fmt_in="rgb24", pix_fmt_out="rgb24",
            output_params=["-crf", "0"], macro_block_size=1, ffmpeg_log_level="error",
        )
        self._w.send(None)

    def append(self, frames: np.ndarray) -> None:
        for f in frames:
            self._w.send(np.ascontiguousarray(f, dtype=np.uint8))
        self.frames += len(frames)

    def close(self) -> None:
        self._w.close()


class VideoCursor:
    """Reads frames ``[start, start + n)`` of one file, streaming forward (reopens to go back)."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise ValueError(f"{self.path}: missing video file")
        self._open()

    def _open(self) -> None:
        import imageio_ffmpeg

        self._gen = imageio_ffmpeg.read_frames(str(self.path), pix_fmt="rgb24")
        meta = next(self._gen)
        self.width, self.height = meta["size"]
        self.pos = 0

    def read(self, start: int, n: int) -> np.ndarray:
        if start < self.pos:
            self._gen.close()
            self._open()
        out = np.empty((n, self.height, self.width, 3), np.uint8)
        k = 0
        for raw in self._gen:
            if self.pos >= start:
                out[k] = np.frombuffer(raw, np.uint8).reshape(self.height, self.width, 3)
                k += 1
            self.pos += 1
            if k == n:
                return out
        raise ValueError(f"{self.path}: video ends at frame {self.pos}, expected frames {start}..{start + n - 1}")
