"""Evaluation videos: the camera views, the tactile heat-map and the rubric score, frame by frame.

Frame layout (all uint8 RGB): the views side by side on top, below them a strip with one
12 x 10 taxel-force heat-map per finger (thumb .. little, row 0 = distal tip at the top), and the
score and sim time written in the corner.
"""
from __future__ import annotations

from pathlib import Path

import imageio.v2 as imageio
import numpy as np
import torch
from matplotlib import colormaps
from PIL import Image, ImageDraw

from retouch_rl.atomic import atomic_path
from retouch_rl.layout import builtin_layout
from retouch_rl.schema import VIEWS, Keys

FORCE_SCALE_N = 2.0  # force norm shown at full color
PAD_GRID = builtin_layout().grid  # the simulated hand's (rows, cols): taxel j = row * cols + col [layout]


def tactile_heatmap(frame: torch.Tensor, width: int, grid: tuple[int, int] = PAD_GRID) -> np.ndarray:
    """(F, rows * cols, 3) taxel forces, e.g. (5, 120, 3) -> (h, width, 3) uint8 heat-map strip, fingers
    left to right; ``grid`` is the layout's pad grid."""
    norm = frame.float().norm(dim=-1).clamp(max=FORCE_SCALE_N) / FORCE_SCALE_N  # (F, N)
    rows, cols = grid
    pads = norm.view(-1, rows, cols)
    gap = torch.full((rows, 1), float("nan"))  # grey separators between the fingers
    strip = torch.cat([t for pad in pads for t in (pad, gap)][:-1], dim=1)
    cmap = colormaps["inferno"].with_extremes(bad=(0.5, 0.5, 0.5))
    rgb = (cmap(np.ma.masked_invalid(strip.numpy()))[..., :3] * 255).astype(np.uint8)
    height = max(1, round(width * rows / strip.shape[1]))
    return np.asarray(Image.fromarray(rgb).resize((width, height), Image.NEAREST))


def render_frame(step: dict, control_dt: float, t: int) -> np.ndarray:
    """One video frame from one step's views, tactile frame and score."""
    views = [step["images"][v] for v in VIEWS if v in step["images"]]
    top = np.concatenate([np.asarray(v) for v in views], axis=1)
    strip = tactile_heatmap(step["tactile"], top.shape[1])
    img = Image.fromarray(np.concatenate([top, strip], axis=0))
    text = f"score {float(step['score']):.2f}  t={t * control_dt:5.2f}s"
    ImageDraw.Draw(img).text((3, 2), text, fill=(255, 255, 255))
    return np.asarray(img)


def write_rollout_video(rollout, path: str | Path, control_dt: float, every: int = 2) -> Path:
    """Write a rollout TensorDict (T steps, rendered) as an mp4, atomically; returns its path.

    ``every`` subsamples frames; the fps keeps the video in real time.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if Keys.IMAGES not in rollout.keys():
        raise ValueError(f"rollout: a video needs rendered images under {Keys.IMAGES!r} (render=True)")
    frames = []
    for t in range(0, rollout.batch_size[0], every):
        step = rollout[t]
        frames.append(
            render_frame(
                {"images": step[Keys.IMAGES], "tactile": step[Keys.TACTILE], "score": step["next", Keys.SCORE]},
                control_dt,
                t,
            )
        )
    fps = max(1, round(1.0 / (control_dt * every)))
    with atomic_path(path) as tmp:
        # H.264 wants even sizes: frames are padded up to a multiple of 2 pixels.
        imageio.mimwrite(tmp, frames, fps=fps, macro_block_size=2)
    return path
