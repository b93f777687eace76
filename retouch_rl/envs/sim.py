"""``TactileHandSim``: one task's MuJoCo simulation at control rate, without rendering or torch.

It owns the model, the data, the taxel-force reader, the sensor model and the task, and
implements the rules every task shares: action validation, 10 physics steps per 50 Hz control step
with the tactile sensors evaluated on the last one only, protective stops (joint-limit or force
breach, instability), the task's own failures, leaving the workspace, and the timeout. The
gymnasium and TorchRL envs wrap it.

Touch for experts: ``pad_forces()`` and ``contact_force()`` read the true contact forces (the
experts are privileged labellers); the policy sees ``tactile``, the sensor model's report. Under
``blindfold()`` (the touch audit's force-blind expert) both accessors, and the task's hidden
properties, raise ``BlindfoldError``.
"""
from __future__ import annotations

import logging
from collections import deque
from collections.abc import Mapping
from contextlib import contextmanager

import mujoco
import numpy as np

from retouch_rl.envs.config import SimConfig
from retouch_rl.envs.disturbance import Disturbances, disturbed_body
from retouch_rl.envs.ik import ArmIK
from retouch_rl.envs.robot import HOME, JOINT_RANGES, JOINTS, RobotNames
from retouch_rl.envs.scene import build_model
from retouch_rl.envs.sensor import SENSOR_FAULTS, TactileSensor
from retouch_rl.envs.tactile import TaxelForceReader
from retouch_rl.envs.task import BlindfoldError, Task, TaskStatus, make_task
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

    After ``reset``/``step``: ``tactile`` (5, 120, 3) as the sensor reports it,
    ``true_tactile`` (5, 120, 3) the contact mechanics' taxel forces, ``tactile_window``
    (10, 5, 120, 3), ``proprio`` (18,), ``status`` (the task's rubric), ``termination`` (None,
    "success", "failure", "unstable", "protective_stop", "workspace" or "timeout") and
    ``reason`` (a sentence saying why the episode ended, or None).
    """

    def __init__(self, task: str | Task, setting: str = "standard", cfg: SimConfig | None = None,
                 setting_params: Mapping | None = None):
        self.cfg = (cfg or SimConfig()).validate()
        if isinstance(task, str):
            self.task = make_task(task, setting, setting_params)
        else:
            self.task = task
            self.task.configure(setting_params if setting_params is not None else dict(task.p))
        self.setting_params = dict(self.task.p)  # an episode's options override these for that episode
        self.model = build_model(self.task, self.cfg)
        self.data = mujoco.MjData(self.model)
        self.names = RobotNames()
        m = self.model
        jids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in JOINTS]
        self.qpos_adr = m.jnt_qposadr[jids].copy()
        self.dof_adr = m.jnt_dofadr[jids].copy()
        self.low, self.high = JOINT_RANGES[:, 0].copy(), JOINT_RANGES[:, 1].copy()
        self.reader = TaxelForceReader(m, self.cfg.tactile_sigma, self.cfg.slip_speed)
        self.sensor = TactileSensor(self.cfg.sensor, TACTILE_FRAME)
        self.ik = ArmIK(m, self.qpos_adr, self.dof_adr, m.body(self.names.hand_body).id)
        self.palm_site = self.site_id(self.names.palm_site)
        self.grasp_site = self.site_id(self.names.grasp_site)
        robot_bodies = {m.body(n).id for n in ("arm_base",)} | set(self._robot_bodies())
        self._robot_geom = np.isin(m.geom_bodyid, list(robot_bodies))
        self.max_steps = int(round(self.task.timeout_s / self.cfg.control_dt))
        self.task.bind(self)
        obj = getattr(self.task, "disturbed_body", None)
        self.object_body = self.body_id(obj) if obj else None  # the task's object, for its pad-relative velocity
        self._pad_bodies = m.geom_bodyid[[p.geom for p in self.reader.pads]]
        self._pad_sites = np.array([p.site for p in self.reader.pads])
        self.disturbances = Disturbances(self.cfg.disturbance, m, disturbed_body(self)) if self.cfg.disturbance.active else None
        self.tactile = np.zeros(TACTILE_FRAME, np.float32)
        self.true_tactile = np.zeros(TACTILE_FRAME, np.float32)
        self._history: deque[np.ndarray] = deque(maxlen=HISTORY)
        self.steps = 0
        self.termination: str | None = None
        self.reason: str | None = None
        self.status = TaskStatus()
        self._blind = False
        self._state_spec = int(mujoco.mjtState.mjSTATE_INTEGRATION)
        self._state = np.zeros(mujoco.mj_stateSize(m, self._state_spec))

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
    def reset(self, seed: int | None = None, options: Mapping | None = None) -> None:
        """Start an episode. ``options``: ``setting_params`` (this episode's setting parameters,
        see ``Task.params``) and ``hidden_seed`` (draw the hidden properties from their own seed:
        the touch audit's vision probe compares episodes that differ only there)."""
        options = dict(options or {})
        unknown = sorted(set(options) - {"setting_params", "hidden_seed"})
        if unknown:
            raise ValueError(f"reset: unknown options {unknown}; valid: ['hidden_seed', 'setting_params']")
        self.task.configure({**self.setting_params, **(options.get("setting_params") or {})})
        seq = np.random.SeedSequence(seed)
        visible, hidden, noise, disturb = seq.spawn(4)
        if options.get("hidden_seed") is not None:
            hidden = np.random.SeedSequence([int(options["hidden_seed"]), 1])
        rng = np.random.default_rng(visible if seed is not None else None)
        self.task.hidden_rng = np.random.default_rng(hidden if seed is not None or "hidden_seed" in options else None)
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        d.qpos[self.qpos_adr] = HOME
        d.ctrl[:STATE_DIM] = HOME
        self.task.reset(self, rng)
        if self.disturbances is not None:
            self.disturbances.reset(self, np.random.default_rng(disturb if seed is not None else None))
        mujoco.mj_forward(m, d)
        self.steps = 0
        self.termination = None
        self.reason = None
        self._settle()
        self.status = self.task.evaluate(self)
        self.true_tactile = self.reader.read(d)
        fault = self.task.setting if self.task.setting in SENSOR_FAULTS else None
        self.tactile = self.sensor.reset(np.random.default_rng(noise if seed is not None else None),
                                         self.true_tactile, fault, self.task.p)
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
        m, d = self.model, self.data
        mujoco.mj_getState(m, d, self._state, self._state_spec)  # the last finite state
        self.task.before_step(self)
        if self.disturbances is not None:
            self.disturbances.apply(self)
        warn0 = [d.warning[w].number for w in _BAD_WARNINGS]
        m.opt.disableflags |= _SENSOR_OFF
        for k in range(self.cfg.substeps):
            if k == self.cfg.substeps - 1:
                m.opt.disableflags &= ~_SENSOR_OFF  # the tactile signal is sampled at control rate
            mujoco.mj_step(m, d)
        self.steps += 1
        unstable = self._instability(warn0)
        if unstable:
            self._end_unstable(unstable)
            return
        self.true_tactile = self.reader.read(d)
        self.tactile = self.sensor(self.true_tactile, self.time, self.cfg.control_dt)
        self._history.append(self.tactile)
        self.status = self.task.evaluate(self)
        self.termination, self.reason = self._check_stop()

    def _instability(self, warn0: list[int]) -> str | None:
        """Why the last step diverged, or None."""
        d = self.data
        warned = [mujoco.mjtWarning(w).name for w, n in zip(_BAD_WARNINGS, warn0) if d.warning[w].number > n]
        if warned:
            return f"MuJoCo warned {', '.join(warned)}"
        if not (np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all()):
            return "the simulation state became non-finite"
        speed = float(np.abs(self.qvel).max())
        if speed > self.cfg.max_joint_speed:
            return f"a joint moved at {speed:.0f} rad/s (limit {self.cfg.max_joint_speed:g})"
        return None

    def _end_unstable(self, why: str) -> None:
        """End as unstable, back at the state before the diverging step: observations stay finite."""
        mujoco.mj_setState(self.model, self.data, self._state, self._state_spec)
        mujoco.mj_forward(self.model, self.data)
        self.termination, self.reason = "unstable", why

    def _check_stop(self) -> tuple[str | None, str | None]:
        if self.status.success:
            return "success", None
        if self.status.failure:
            return "failure", self.status.failure
        d = self.data
        q = d.qpos[self.qpos_adr]
        margin = self.cfg.joint_limit_margin
        out = np.flatnonzero((q < self.low - margin) | (q > self.high + margin))
        if len(out):
            return "protective_stop", f"joint {JOINTS[out[0]]} passed its range by more than {margin:g} rad"
        force = self.max_contact_force()
        if force > self.cfg.max_contact_force:
            return "protective_stop", f"a contact force of {force:.0f} N on the robot (limit {self.cfg.max_contact_force:g} N)"
        palm = d.site_xpos[self.palm_site]
        if (palm < self.cfg.workspace_low).any() or (palm > self.cfg.workspace_high).any():
            return "workspace", f"the palm left the workspace at {np.round(palm, 3).tolist()}"
        if self.steps >= self.max_steps:
            return "timeout", f"the task's {self.task.timeout_s:g} s ran out"
        return None, None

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

    def calm(self) -> None:
        """Remove every disturbance from now on: the task's own (``Task.calm``), the pushes and friction
        drop, and a sensor fault. What the DAgger labeller's counterfactual copy runs under."""
        self.task.calm(self)
        if self.disturbances is not None:
            self.disturbances.calm(self)
        self.sensor.fault = None

    # ---- helpers for tasks and experts ---------------------------------------------------------
    def expert_action(self, blind: float | None = None) -> np.ndarray:
        """The task expert's ``(18,)`` command at the current state, clipped to the joint ranges.
        ``blind``: the force-blind expert with its swept parameter at this value, blindfolded."""
        if blind is None:
            a = self.task.expert(self)
        else:
            with self.blindfold():
                a = self.task.expert(self, blind=float(blind))
        return np.clip(np.asarray(a, dtype=np.float64), self.low, self.high).astype(np.float32)

    @contextmanager
    def blindfold(self):
        """Within: touch, contact forces and the task's hidden properties raise ``BlindfoldError``."""
        self._blind = self.task._blindfolded = True
        try:
            yield self
        finally:
            self._blind = self.task._blindfolded = False

    def _check_sight(self, what: str) -> None:
        if self._blind:
            raise BlindfoldError(f"{self.task.name}: the force-blind expert read {what}")

    def pad_forces(self) -> np.ndarray:
        """``(5, 3)`` true resultant force on each pad (N, pad frame; +z presses): what touch feels."""
        self._check_sight("the pad forces")
        return self.true_tactile.sum(1, dtype=np.float64)

    def pad_slip(self) -> np.ndarray:
        """``(5,)`` share of each pad's loaded taxels that slip (0 while the pad sticks, 1 sliding)."""
        self._check_sight("the pads' slip")
        return self.reader.slip_share.copy()

    def object_velocity(self) -> np.ndarray:
        """``(5, 3)`` velocity (m/s) of the task's object relative to each pad, at the pad's centre,
        in the pad frame (x, y tangential, z the inward normal); zeros for a task without an object.

        Privileged, for the contact metrics' slip rule: the rigid-body velocity field of the object
        minus the pad's, both evaluated at the pad centre from MuJoCo's ``cvel`` of the last substep.
        """
        self._check_sight("the object's velocity")
        if self.object_body is None:
            return np.zeros((len(self._pad_bodies), 3))
        sites = self._pad_sites
        at = self.data.site_xpos[sites]  # (5, 3) pad centres, world
        rel = self._point_velocity(self.object_body, at) - self._point_velocity(self._pad_bodies, at)
        frames = self.data.site_xmat[sites].reshape(-1, 3, 3)  # columns: the pad axes in world
        return np.einsum("fji,fj->fi", frames, rel)

    def _point_velocity(self, body, at: np.ndarray) -> np.ndarray:
        """World velocity of the points ``at`` (P, 3) moving with ``body`` (one id or P ids)."""
        d, m = self.data, self.model
        cvel = d.cvel[body]  # (rot, lin) about the subtree com of the body's root
        origin = d.subtree_com[m.body_rootid[body]]
        return cvel[..., 3:] + np.cross(cvel[..., :3], at - origin)

    def contact_force(self, geoms_a, geoms_b=None) -> float:
        """Total normal force (N) of the contacts between geom sets ``a`` and ``b`` (``b=None``:
        any other geom). ``a`` and ``b`` are ids or boolean masks over the model's geoms."""
        self._check_sight("a contact force")
        return self.reader.normal_force_between(self.data, _mask(self.model, geoms_a), _mask(self.model, geoms_b))

    def set_robot_qpos(self, q: np.ndarray) -> None:
        """Teleport the robot (tests and hand-made states); also sets the servo targets."""
        self.data.qpos[self.qpos_adr] = q
        self.data.qvel[self.dof_adr] = 0.0
        self.data.ctrl[:STATE_DIM] = np.clip(q, self.low, self.high)
        mujoco.mj_forward(self.model, self.data)


def _mask(model: mujoco.MjModel, geoms) -> np.ndarray | None:
    """A boolean mask over the model's geoms from ids or a mask (None stays None)."""
    if geoms is None:
        return None
    g = np.asarray(geoms)
    if g.dtype == bool:
        return g
    mask = np.zeros(model.ngeom, dtype=bool)
    mask[np.atleast_1d(g).astype(int)] = True
    return mask
