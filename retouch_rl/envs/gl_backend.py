"""Pick the headless OpenGL backend before anything imports MuJoCo or PyOpenGL.

``import mujoco`` binds its GL backend from ``MUJOCO_GL``, and PyOpenGL binds its platform from
``PYOPENGL_PLATFORM``, both once. So the choice is made here, first thing in ``retouch_rl.envs``:
the preferred backend (``MUJOCO_GL``, default ``egl``) if its library is installed, else the other
one (``osmesa`` needs ``apt-get install libosmesa6``). ``LP_NUM_THREADS`` defaults to 0: llvmpipe
renders three small views faster in the calling thread (133 vs 80 frames/s with 2 threads), and
collectors run one env per core.
"""
from __future__ import annotations

import ctypes.util
import os

BACKENDS = ("egl", "osmesa")
_LIBRARIES = {"egl": "EGL", "osmesa": "OSMesa"}


def choose_backend() -> str:
    """The preferred backend if its library is installed, else the other one."""
    first = os.environ.get("MUJOCO_GL", "egl").lower()
    order = [first] + [b for b in BACKENDS if b != first] if first in BACKENDS else list(BACKENDS)
    for backend in order:
        if ctypes.util.find_library(_LIBRARIES[backend]):
            return backend
    raise RuntimeError(f"no headless OpenGL library found: tried {order} (libEGL / libOSMesa); "
                       "install libegl1 + libgl1-mesa-dri, or libosmesa6")


BACKEND = choose_backend()
os.environ["MUJOCO_GL"] = BACKEND
os.environ["PYOPENGL_PLATFORM"] = BACKEND
os.environ.setdefault("LP_NUM_THREADS", "0")
