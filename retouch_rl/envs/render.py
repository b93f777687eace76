"""Headless offscreen rendering of the three views, EGL first with a fallback to OSMesa.

``MUJOCO_GL`` picks the first backend to try (default ``egl``). If its context cannot be created,
the other one is tried; if both fail the error names both causes. Shadows and multisampling are off
in the scene (see ``scene.py``), which is what makes three 96x96 views cheap on llvmpipe.
"""
from __future__ import annotations

import importlib
import os

# llvmpipe's rasterizer threads cost more than they give for three small views, and collectors
# run one env per core: render in the calling thread (measured 133 vs 80 frames/s with 2 threads).
os.environ.setdefault("LP_NUM_THREADS", "0")

import mujoco  # noqa: E402
import numpy as np

from retouch_rl.schema import VIEWS  # noqa: E402

_BACKENDS = ("egl", "osmesa")


def _make_context(width: int, height: int):
    first = os.environ.get("MUJOCO_GL", "egl").lower()
    order = [first] + [b for b in _BACKENDS if b != first] if first in _BACKENDS else list(_BACKENDS)
    errors = []
    for backend in order:
        try:
            if backend == "osmesa":
                os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
            module = importlib.import_module(f"mujoco.{backend}")
            ctx = module.GLContext(width, height)
            ctx.make_current()
            return ctx, backend
        except Exception as e:  # noqa: BLE001 - any backend failure means: try the next one
            errors.append(f"{backend}: {type(e).__name__}: {e}")
    raise RuntimeError("no headless OpenGL backend works; tried " + "; ".join(errors))


class MultiViewRenderer:
    """Renders named cameras of one model to ``(H, W, 3)`` uint8 arrays."""

    def __init__(self, model: mujoco.MjModel, size: int = 96, views: tuple[str, ...] = VIEWS):
        self.model = model
        self.size = int(size)
        self.views = tuple(views)
        self.cam_ids = []
        for v in self.views:
            cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, v)
            if cid < 0:
                raise ValueError(f"renderer: the model has no camera {v!r}; views must be among its cameras")
            self.cam_ids.append(cid)
        self._ctx, self.backend = _make_context(self.size, self.size)
        self._con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._con)
        self._scene = mujoco.MjvScene(model, maxgeom=2000)
        self._opt = mujoco.MjvOption()
        self._pert = mujoco.MjvPerturb()
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._rect = mujoco.MjrRect(0, 0, self.size, self.size)
        self._buf = np.zeros((self.size, self.size, 3), dtype=np.uint8)

    def render(self, data: mujoco.MjData) -> dict[str, np.ndarray]:
        """One image per view, ``(H, W, 3)`` uint8, top row first."""
        self._ctx.make_current()
        out = {}
        for view, cid in zip(self.views, self.cam_ids):
            self._cam.fixedcamid = cid
            mujoco.mjv_updateScene(self.model, data, self._opt, self._pert, self._cam,
                                   mujoco.mjtCatBit.mjCAT_ALL, self._scene)
            mujoco.mjr_render(self._rect, self._scene, self._con)
            mujoco.mjr_readPixels(self._buf, None, self._rect, self._con)
            out[view] = np.flipud(self._buf).copy()
        return out

    def close(self) -> None:
        if self._ctx is not None:
            self._con.free()
            self._ctx.free()
            self._ctx = None

    def __del__(self):  # contexts are a finite resource in long test sessions
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass
