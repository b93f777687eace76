"""Headless offscreen rendering of named cameras with ``mujoco.Renderer`` (the backend is chosen
in ``gl_backend.py``).

EGL is preferred, OSMesa the fallback when EGL's library is missing; a backend whose context
cannot be created raises an error naming the other one. Shadows and multisampling are off in the
scene (``scene.py``): that is what makes three 96x96 views cheap on llvmpipe.
"""
from __future__ import annotations

import importlib

from retouch_rl.envs.gl_backend import BACKEND, BACKENDS  # sets MUJOCO_GL before mujoco is imported

# isort: split
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from mujoco.rendering.classic import gl_context  # noqa: E402

from retouch_rl.schema import VIEWS  # noqa: E402


def _bind_backend() -> None:
    """Make ``mujoco.Renderer`` create ``BACKEND``'s context.

    ``mujoco`` binds its context class from ``MUJOCO_GL`` when it is first imported. A program
    that imported it before ``retouch_rl.envs`` set the variable got the display-bound GLFW one;
    re-running mujoco's own choice, now that the variable is set, gives the headless one.
    """
    if getattr(gl_context, "GLContext", None) is None or gl_context.GLContext.__module__ != f"mujoco.{BACKEND}":
        importlib.reload(gl_context)


def _make_renderer(model: mujoco.MjModel, size: int) -> mujoco.Renderer:
    offscreen = min(model.vis.global_.offwidth, model.vis.global_.offheight)
    if size > offscreen:
        raise ValueError(f"renderer: image_size {size} exceeds the model's {offscreen} px offscreen buffer; "
                         f"expected image_size <= {offscreen}")
    _bind_backend()
    try:
        # No text is drawn, so the 100 % font atlas (the Renderer's default is 150 %) is enough;
        # 2000 geoms hold a task scene with room to spare (the default 10000 only costs memory).
        return mujoco.Renderer(model, size, size, max_geom=2000, font_scale=mujoco.mjtFontScale.mjFONTSCALE_100)
    except Exception as e:  # noqa: BLE001 - report any backend failure with the way out
        other = next(b for b in BACKENDS if b != BACKEND)
        raise RuntimeError(f"headless rendering with {BACKEND} failed ({type(e).__name__}: "
                           f"{' '.join(str(e).split())}); try MUJOCO_GL={other}") from e


class MultiViewRenderer:
    """Renders named cameras of one model to ``(H, W, 3)`` uint8 arrays."""

    def __init__(self, model: mujoco.MjModel, size: int = 96, views: tuple[str, ...] = VIEWS):
        self.model = model
        self.size = int(size)
        self.views = tuple(views)
        self._cams = []
        for v in self.views:
            cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, v)
            if cid < 0:
                raise ValueError(f"renderer: the model has no camera {v!r}; views must be among its cameras")
            cam = mujoco.MjvCamera()  # one per view, so update_scene does not build one each frame
            cam.type, cam.fixedcamid = mujoco.mjtCamera.mjCAMERA_FIXED, cid
            self._cams.append(cam)
        self._renderer = _make_renderer(model, self.size)
        self.backend = BACKEND

    def render(self, data: mujoco.MjData) -> dict[str, np.ndarray]:
        """One image per view, ``(H, W, 3)`` uint8, top row first."""
        if self._renderer is None:
            raise RuntimeError("renderer: render() after close()")
        frames = np.empty((len(self.views), self.size, self.size, 3), np.uint8)  # (V, H, W, 3)
        for frame, cam in zip(frames, self._cams, strict=True):
            self._renderer.update_scene(data, cam)
            self._renderer.render(out=frame)  # writes straight into the frame, flipped top-first
        return dict(zip(self.views, frames, strict=True))

    def close(self) -> None:
        # mujoco.Renderer frees its GL objects with its own context current, so closing one
        # renderer leaves another one's buffers (same GL ids) alone.
        if getattr(self, "_renderer", None) is not None:
            self._renderer.close()
            self._renderer = None

    def __del__(self):  # contexts are a finite resource in long test sessions
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass
