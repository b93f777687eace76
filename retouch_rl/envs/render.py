"""Headless offscreen rendering of named cameras (the backend is chosen in ``gl_backend.py``).

EGL is preferred, OSMesa the fallback when EGL's library is missing; a backend whose context
cannot be created raises an error naming the other one. Shadows and multisampling are off in the
scene (``scene.py``): that is what makes three 96x96 views cheap on llvmpipe.
"""
from __future__ import annotations

import importlib

from retouch_rl.envs.gl_backend import BACKEND, BACKENDS  # noqa: F401  (sets MUJOCO_GL first)

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from retouch_rl.schema import VIEWS  # noqa: E402


def _make_context(width: int, height: int):
    try:
        ctx = importlib.import_module(f"mujoco.{BACKEND}").GLContext(width, height)
        ctx.make_current()
        return ctx, BACKEND
    except Exception as e:  # noqa: BLE001 - report any backend failure with the way out
        other = next(b for b in BACKENDS if b != BACKEND)
        raise RuntimeError(f"headless rendering with {BACKEND} failed ({type(e).__name__}: {e}); "
                           f"try MUJOCO_GL={other}") from e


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
            # MjrContext.free deletes GL objects in the *current* context: make it ours, or a
            # newer renderer's buffers (same ids) are freed and it renders black.
            self._ctx.make_current()
            self._con.free()
            self._ctx.free()
            self._ctx = None

    def __del__(self):  # contexts are a finite resource in long test sessions
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass
