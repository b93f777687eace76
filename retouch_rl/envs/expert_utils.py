"""Building blocks of the scripted experts: hand postures, hand orientations, bounded reaching.

Experts are closed-loop state-feedback controllers: each control step they read privileged state
(object poses, joint positions), pick the phase that state calls for, and command a bounded step
toward that phase's goal. ``reach`` turns a Cartesian goal for any site into 18 joint targets.
"""
from __future__ import annotations

import mujoco
import numpy as np

from retouch_rl.envs.robot import ARM_JOINTS, HAND_JOINTS

N_ARM = len(ARM_JOINTS)


def hand_posture(**joints: float) -> np.ndarray:
    """``(12,)`` hand joint targets; unnamed joints are 0 (open)."""
    unknown = sorted(set(joints) - set(HAND_JOINTS))
    if unknown:
        raise ValueError(f"hand_posture: unknown hand joints {unknown}; valid: {list(HAND_JOINTS)}")
    return np.array([joints.get(n, 0.0) for n in HAND_JOINTS])


OPEN = hand_posture()
# Index finger straight out, the other fingers curled into a fist, thumb straight beside the palm.
POINT = hand_posture(middle_mcp=1.6, middle_pip=1.8, ring_mcp=1.6, ring_pip=1.8, little_mcp=1.6, little_pip=1.8)


# Thumb-index pinch: the thumb swung in front of the palm (opposed), the index flexing onto it;
# middle, ring and little curled out of the way. PINCH_OPEN is the same with a ~4 cm aperture.
_CURLED = dict(middle_mcp=1.6, middle_pip=1.8, ring_mcp=1.6, ring_pip=1.8, little_mcp=1.6, little_pip=1.8)
PINCH_OPEN = hand_posture(thumb_rot=1.53, index_mcp=-0.2, index_pip=0.0, **_CURLED)
PINCH = hand_posture(thumb_rot=1.53, index_mcp=0.4, index_pip=0.6, **_CURLED)


def pinch(closure: float) -> np.ndarray:
    """Hand posture between ``PINCH_OPEN`` (0) and ``PINCH`` (1, pads touching); values above 1
    squeeze harder (the compliant servos turn the extra angle into grip force)."""
    return PINCH_OPEN + float(closure) * (PINCH - PINCH_OPEN)


def hand_down(yaw: float = 0.0) -> np.ndarray:
    """Hand rotation (columns: hand x, y, z in world): fingers down, palm toward -x turned by ``yaw``."""
    c, s = np.cos(yaw), np.sin(yaw)
    rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return rz @ np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])


def hand_palm_down(pitch: float, yaw: float = 0.0) -> np.ndarray:
    """Hand rotation: palm facing down, fingers forward (+x turned by ``yaw``) and tilted down by
    ``pitch``. A straight finger's pad (which leans 0.45 rad toward the tip) faces straight down
    at ``pitch = 0.45``."""
    c, s = np.cos(yaw), np.sin(yaw)
    rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    cb, sb = np.cos(pitch), np.sin(pitch)
    x = np.array([-sb, 0.0, -cb])  # palmar normal, mostly down
    z = np.array([cb, 0.0, -sb])  # fingers, forward and down
    return rz @ np.stack([x, np.cross(z, x), z], axis=1)


def hand_side(yaw: float = 0.0) -> np.ndarray:
    """Hand rotation for a side power grasp: fingers horizontal along +x turned by ``yaw``, finger
    row vertical (index and thumb on top), palm facing +y (turned by ``yaw``)."""
    c, s = np.cos(yaw), np.sin(yaw)
    rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    # columns: hand x (palm normal) -> +y, hand y (toward the index) -> +z, hand z (fingers) -> +x
    return rz @ np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def step_toward(current: np.ndarray, goal: np.ndarray, max_step: float) -> np.ndarray:
    """``current`` moved toward ``goal`` by at most ``max_step`` (Euclidean)."""
    delta = np.asarray(goal, dtype=np.float64) - current
    n = np.linalg.norm(delta)
    return goal if n <= max_step else current + delta * (max_step / n)


def reach(sim, site: int, pos: np.ndarray, hand: np.ndarray, mat: np.ndarray | None) -> np.ndarray:
    """``(18,)`` targets: arm IK (from the current posture) putting ``site`` at ``pos`` with the hand
    rotation ``mat``, with the hand joints at ``hand`` (12,)."""
    q = sim.data.qpos[sim.qpos_adr].astype(np.float64)
    q[N_ARM:] = hand
    return sim.ik.solve(q, site, np.asarray(pos, dtype=np.float64), mat)


def rotate_toward(current: np.ndarray, goal: np.ndarray, max_angle: float) -> np.ndarray:
    """Rotation matrix ``current`` turned toward ``goal`` by at most ``max_angle`` rad."""
    import mujoco

    q_cur, q_goal = np.zeros(4), np.zeros(4)
    mujoco.mju_mat2Quat(q_cur, np.ascontiguousarray(current).reshape(9))
    mujoco.mju_mat2Quat(q_goal, np.ascontiguousarray(goal).reshape(9))
    if q_cur @ q_goal < 0:
        q_goal = -q_goal
    angle = 2 * np.arccos(np.clip(abs(q_cur @ q_goal), -1.0, 1.0))
    if angle <= max_angle:
        return np.asarray(goal, dtype=np.float64)
    t = max_angle / angle
    # slerp
    omega = angle / 2
    q = (np.sin((1 - t) * omega) * q_cur + np.sin(t * omega) * q_goal) / np.sin(omega)
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, q / np.linalg.norm(q))
    return m.reshape(3, 3)


def hand_and_pad(sim, pad_site: int) -> tuple[np.ndarray, np.ndarray]:
    """``(hand_geoms, pad_local)``: a mask of the hand's geoms (for ``sim.contact_force``) and
    where ``pad_site`` sits in the hand frame at the home posture.

    A pressing expert steers this point of the *unflexed* finger, rigid in the hand, while the real
    finger flexes to press.
    """
    m = sim.model
    hand = m.body("hand").id
    hand_geoms = np.isin(m.geom_bodyid, [b for b in sim._robot_bodies() if b >= hand])
    k = mujoco.MjData(m)
    mujoco.mj_kinematics(m, k)
    return hand_geoms, k.xmat[hand].reshape(3, 3).T @ (k.site_xpos[pad_site] - k.xpos[hand])
