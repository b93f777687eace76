"""``TactileHandSim``: one task's MuJoCo simulation at control rate, without rendering or torch.

It owns the model, the data, the taxel-force reader and the task, and implements the rules every
task shares: action validation, 10 physics steps per 50 Hz control step with the tactile sensors
evaluated on the last one only, protective stops (joint-limit or force breach, instability),
leaving the workspace, and the timeout. The gymnasium and TorchRL envs wrap it.
"""
from __future__ import annotations

import logging
from collections import deque

import mujoco
import numpy as np

from retouch_rl.envs.config import SimConfig
from retouch_rl.envs.ik import ArmIK
from retouch_rl.envs.robot import HOME, JOINT_RANGES, JOINTS, RobotNames
from retouch_rl.envs.scene import build_model
from retouch_rl.envs.tactile import TaxelForceReader
from retouch_rl.envs.task import Task, TaskStatus, make_task
from retouch_rl.schema import HISTORY, STATE_DIM, TACTILE_FRAME

log = logging.getLogger(__name__)


def _log_mujoco_warning(message: str) -> None:
    log.warning("MuJoCo: %s", message.strip())


# MuJoCo's default warning handler prints and appends to MUJOCO_LOG.TXT in the working directory;
# route warnings to Python logging instead (instability is reported as termination="unstable").
if mujoco.get_mju_user_warning() is None:
    mujoco.set_mju_user_warning(_log_mujoco_warning)

_SENSOR_OFF = int(mujoco.mjtDisableBit.mjDSBL_SENSOR)
_BAD_WARNINGS = (mujoco.mjtWarning.mjWARN_BADQACC, mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL)


class TactileHandSim:
    """The simulation of one task.

    After ``reset``/``step``: ``tactile`` (5, 120, 3), ``tactile_window`` (10, 5, 120, 3),
    ``proprio`` (18,), ``status`` (the task's rubric), ``termination`` (None, "success",
    "unstable", "protective_stop", "workspace" or "timeout").
    """

    def __init__(self, task: str | Task, setting: str = "standard", cfg: SimConfig | None = None):
        self.cfg = (cfg or SimConfig()).validate()
        self.task = make_task(task, setting) if isinstance(task, str) else task
        self.model = build_model(self.task, self.cfg)
        self.data = mujoco.MjData(self.model)
        self.names = RobotNames()
        m = self.model
        jids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in JOINTS]
        self.qpos_adr = m.jnt_qposadr[jids].copy()
        self.dof_adr = m.jnt_dofadr[jids].copy()
        self.low, self.high = JOINT_RANGES[:, 0].copy(), JOINT_RANGES[:, 1].copy()
        self.reader = TaxelForceReader(m, self.cfg.tactile_sigma)
        self.ik = ArmIK(m, self.qpos_adr, self.dof_adr, m.body(self.names.hand_body).id)
        self.palm_site = self.site_id(self.names.palm_site)
        self.grasp_site = self.site_id(self.names.grasp_site)
        robot_bodies = {m.body(n).id for n in ("arm_base",)} | set(self._robot_bodies())
        self._robot_geom = np.isin(m.geom_bodyid, list(robot_bodies))
        self.max_steps = int(round(self.task.timeout_s / self.cfg.control_dt))
        self.task.bind(self)
        self.tactile = np.zeros(TACTILE_FRAME, np.float32)
        self._history: deque[np.ndarray] = deque(maxlen=HISTORY)
        self.steps = 0
        self.termination: str | None = None
        self.status = TaskStatus()

    # ---- lookups -------------------------------------------------------------------------------
    def site_id(self, name: str) -> int:
        return self._id(mujoco.mjtObj.mjOBJ_SITE, name)

    def body_id(self, name: str) -> int:
        return self._id(mujoco.mjtObj.mjOBJ_BODY, name)

    def geom_id(self, name: str) -> int:
        return self._id(mujoco.mjtObj.mjOBJ_GEOM, name)

    def joint_id(self, name: str) -> int:
        return self._id(mujoco.mjtObj.mjOBJ_JOINT, name)

    def _id(self, kind, name: str) -> int:
        i = mujoco.mj_name2id(self.model, kind, name)
        if i < 0:
            raise ValueError(f"model has no {kind.name[6:].lower()} named {name!r}")
        return i

    def _robot_bodies(self):
        m = self.model
        root = m.body("arm_base").id
        return [b for b in range(m.nbody) if m.body_rootid[b] == root]

    @property
    def time(self) -> float:
        return float(self.data.time)

    @property
    def proprio(self) -> np.ndarray:
        """(18,) float32 joint positions, rad."""
        return self.data.qpos[self.qpos_adr].astype(np.float32)

    @property
    def tactile_window(self) -> np.ndarray:
        """(10, 5, 120, 3) float32, oldest first; at an episode start the first frame repeats."""
        return np.stack(self._history)

    @property
    def qvel(self) -> np.ndarray:
        return self.data.qvel[self.dof_adr]

    # ---- episode -------------------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> None:
        rng = np.random.default_rng(seed)
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        d.qpos[self.qpos_adr] = HOME
        d.ctrl[:STATE_DIM] = HOME
        self.task.reset(self, rng)
        mujoco.mj_forward(m, d)
        self.steps = 0
        self.termination = None
        self._settle()
        self.status = self.task.evaluate(self)
        self.tactile = self._read_tactile()
        self._history.clear()
        self._history.extend([self.tactile] * HISTORY)

    def _settle(self, steps: int = 25) -> None:
        """Let objects come to rest on the table before the episode clock starts."""
        t0 = self.data.time
        for _ in range(steps):
            mujoco.mj_step(self.model, self.data)
        self.data.time = t0

    def check_action(self, action) -> np.ndarray:
        """``(18,)`` finite joint targets; values beyond the joint ranges are clipped (documented)."""
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (STATE_DIM,):
            raise ValueError(f"action: expected shape ({STATE_DIM},) of absolute joint targets, got {a.shape}")
        if not np.isfinite(a).all():
            raise ValueError(f"action: {int((~np.isfinite(a)).sum())} non-finite values (NaN or inf)")
        return np.clip(a, self.low, self.high)

    def step(self, action) -> None:
        """One control step: validate, 10 physics steps, taxel forces, rubric, stop checks."""
        if self.termination is not None:
            raise ValueError(f"step: the episode has ended ({self.termination}); call reset() first")
        self.data.ctrl[:STATE_DIM] = self.check_action(action)
        self.task.before_step(self)
        m, d = self.model, self.data
        warn0 = sum(d.warning[w].number for w in _BAD_WARNINGS)
        m.opt.disableflags |= _SENSOR_OFF
        for k in range(self.cfg.substeps):
            if k == self.cfg.substeps - 1:
                m.opt.disableflags &= ~_SENSOR_OFF  # the tactile signal is sampled at control rate
            mujoco.mj_step(m, d)
        self.steps += 1
        if sum(d.warning[w].number for w in _BAD_WARNINGS) > warn0 or not np.isfinite(d.qpos).all():
            self.termination = "unstable"
            return
        self.tactile = self._read_tactile()
        self._history.append(self.tactile)
        self.status = self.task.evaluate(self)
        self.termination = self._check_stop()

    def _read_tactile(self) -> np.ndarray:
        return self.reader.read(self.data)

    def _check_stop(self) -> str | None:
        if self.status.success:
            return "success"
        d = self.data
        if np.abs(self.qvel).max() > self.cfg.max_joint_speed:
            return "unstable"
        q = d.qpos[self.qpos_adr]
        margin = self.cfg.joint_limit_margin
        if (q < self.low - margin).any() or (q > self.high + margin).any():
            return "protective_stop"
        if self.max_contact_force() > self.cfg.max_contact_force:
            return "protective_stop"
        palm = d.site_xpos[self.palm_site]
        if (palm < self.cfg.workspace_low).any() or (palm > self.cfg.workspace_high).any():
            return "workspace"
        if self.steps >= self.max_steps:
            return "timeout"
        return None

    def max_contact_force(self) -> float:
        """Largest normal force (N) among contacts that touch the robot."""
        d = self.data
        n = d.ncon
        if n == 0:
            return 0.0
        g1, g2 = d.contact.geom1[:n], d.contact.geom2[:n]
        on_robot = self._robot_geom[g1] | self._robot_geom[g2]
        adr = d.contact.efc_address[:n]
        ok = on_robot & (adr >= 0)
        return float(d.efc_force[adr[ok]].max()) if ok.any() else 0.0

    # ---- helpers for tasks and experts ---------------------------------------------------------
    def expert_action(self) -> np.ndarray:
        """The task expert's ``(18,)`` command at the current state, clipped to the joint ranges."""
        return np.clip(np.asarray(self.task.expert(self), dtype=np.float64), self.low, self.high).astype(np.float32)

    def set_robot_qpos(self, q: np.ndarray) -> None:
        """Teleport the robot (tests and hand-made states); also sets the servo targets."""
        self.data.qpos[self.qpos_adr] = q
        self.data.qvel[self.dof_adr] = 0.0
        self.data.ctrl[:STATE_DIM] = np.clip(q, self.low, self.high)
        mujoco.mj_forward(self.model, self.data)
