"""Small helpers for building models with ``mujoco.MjSpec``: rotations, look-at cameras, contacts."""
from __future__ import annotations

import mujoco
import numpy as np

# Collision bits. World and objects: bit 0. Arm and palm: bit 1, colliding with bit 0 only, so the
# arm never collides with itself. Fingers: bits 1 and 2, so fingers touch each other (pinch) and
# objects, but not the palm they are mounted on.
WORLD_CONTYPE, WORLD_CONAFFINITY = 1, 1
ARM_CONTYPE, ARM_CONAFFINITY = 2, 1
FINGER_CONTYPE, FINGER_CONAFFINITY = 6, 5


def mat_to_quat(mat: np.ndarray) -> np.ndarray:
    """(3, 3) rotation matrix -> (4,) quaternion (w, x, y, z)."""
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.asarray(mat, dtype=np.float64).reshape(9))
    return q


def quat_to_mat(quat: np.ndarray) -> np.ndarray:
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, np.asarray(quat, dtype=np.float64))
    return m.reshape(3, 3)


def axis_angle_quat(axis, angle: float) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_axisAngle2Quat(q, np.asarray(axis, dtype=np.float64), float(angle))
    return q


def frame_quat(x_axis, z_axis) -> np.ndarray:
    """Quaternion of the frame with the given x and z axes (z is kept, x is orthogonalized)."""
    z = np.asarray(z_axis, dtype=np.float64)
    z = z / np.linalg.norm(z)
    x = np.asarray(x_axis, dtype=np.float64)
    x = x - z * (x @ z)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    return mat_to_quat(np.stack([x, y, z], axis=1))


def look_at_quat(pos, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Camera quaternion looking from ``pos`` at ``target`` (MuJoCo cameras look along -z)."""
    fwd = np.asarray(target, dtype=np.float64) - np.asarray(pos, dtype=np.float64)
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, up)
    right /= np.linalg.norm(right)
    cam_up = np.cross(right, fwd)
    return mat_to_quat(np.stack([right, cam_up, -fwd], axis=1))


def set_contact(geom, cfg, *, contype: int, conaffinity: int, condim: int = 4) -> None:
    """Stiff, high-friction contact used on every robot and object geom."""
    geom.contype = contype
    geom.conaffinity = conaffinity
    geom.condim = condim
    geom.solref = list(cfg.contact_solref)
    geom.friction = list(cfg.friction)
