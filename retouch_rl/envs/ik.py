"""Damped least-squares inverse kinematics of the arm, for the scripted experts.

Solves for the 6 arm joints that put a site (e.g. the grasp centre or a fingertip) at a target
position and orientation, with the hand joints held at given values. It runs on a private
``MjData`` so the simulation is untouched, and starts from the current posture so solutions stay
near it (no wrist flips).
"""
from __future__ import annotations

import mujoco
import numpy as np

from retouch_rl.envs.robot import ARM_JOINTS, JOINT_RANGES


class ArmIK:
    def __init__(self, model: mujoco.MjModel, qpos_adr: np.ndarray, dof_adr: np.ndarray, hand_body: int):
        self.model = model
        self.hand_body = hand_body
        self.data = mujoco.MjData(model)
        self.qpos_adr = np.asarray(qpos_adr)  # (18,) robot joint qpos addresses
        self.arm_dofs = np.asarray(dof_adr[: len(ARM_JOINTS)])
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))
        self._lo, self._hi = JOINT_RANGES[: len(ARM_JOINTS)].T

    def solve(
        self,
        q: np.ndarray,
        site: int,
        pos: np.ndarray,
        mat: np.ndarray | None = None,
        iters: int = 25,
        damping: float = 1e-3,
        rot_weight: float = 0.3,
    ) -> np.ndarray:
        """Joint vector ``(18,)``: ``q`` with its arm part moved so ``site`` reaches ``pos`` and the
        hand body's rotation matrix becomes ``mat`` (if given). The hand joints stay as in ``q``."""
        q = np.array(q, dtype=np.float64)
        d = self.data
        d.qpos[self.qpos_adr] = q
        for _ in range(iters):
            mujoco.mj_kinematics(self.model, d)
            mujoco.mj_comPos(self.model, d)
            err_p = pos - d.site_xpos[site]
            rows = [err_p]
            mujoco.mj_jacSite(self.model, d, self._jacp, self._jacr, site)
            jac = [self._jacp[:, self.arm_dofs]]
            if mat is not None:
                cur = d.xmat[self.hand_body].reshape(3, 3)  # fingers fixed: same angular Jacobian
                err_r = _rotation_error(mat @ cur.T)
                rows.append(rot_weight * err_r)
                jac.append(rot_weight * self._jacr[:, self.arm_dofs])
            e = np.concatenate(rows)
            if np.linalg.norm(e) < 1e-5:
                break
            j = np.concatenate(jac)
            dq = j.T @ np.linalg.solve(j @ j.T + damping * np.eye(len(e)), e)
            q[:6] = np.clip(q[:6] + np.clip(dq, -0.3, 0.3), self._lo, self._hi)
            d.qpos[self.qpos_adr[:6]] = q[:6]
        return q


def _rotation_error(r: np.ndarray) -> np.ndarray:
    """Axis * angle of the rotation matrix ``r``."""
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, r.reshape(9))
    vel = np.zeros(3)
    mujoco.mju_quat2Vel(vel, quat, 1.0)
    return vel
