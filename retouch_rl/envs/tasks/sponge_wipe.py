"""Sponge Wipe: wipe the marks off a board with a sponge of unknown softness [SPEC 7, 10].

Rubric [SPEC 7]: 0.5 once some mark is removed; +0.5 once all are removed (the episode then ends).
Pressing too hard scratches the board: the episode ends in failure with the credit earned.

Touch decides [SPEC 10]. The sponge is a scouring layer (green, on the board) under a foam block
(yellow, where the fingers press), joined by a slide joint: the foam gives nothing below
``foam_give`` (1 N) and then ``foam_stiffness`` N/m more per metre pressed in, up to its 4.5 cm
travel. The stiffness is the hidden property: log-uniform in 150-1000 N/m from ``hidden_rng``, in a
sponge that looks the same. Paint comes off in proportion to the pressing force times the distance
the sponge slides over it (Archard's wear law: a still press wipes nothing), and only while the
sponge-board force is at least ``wipe_force`` (5 N); a force above ``scratch_force`` (7.5 N) held
for ``scratch_time`` (0.3 s) scratches the board. A fixed press depth ``d`` below the uncompressed
top gives about ``F = (d + P/k) / (1/k_f + 1/k)``, with the fingers and pads ``k_f`` ~ 1.9 kN/m in
series with the foam: the full expert ends up pressing 11 mm into the stiffest foam and 37 mm into
the softest for the same force, so any one depth fits at most ~40 % of the sponges (audit: 0.43 at
16 mm), too light (nothing wiped) or too hard (scratched) on the rest.

Why not a hidden board height (the review's reading): the cameras see the board and the sponge, and
the probe renders the first touch; a 17 um change of the sponge's rest height already changed two
pixels by 141 levels (of 255). The board height stays a visible per-episode draw from ``rng``
(``standard``: 7.5 / 9 / 10.5 cm, ``height``: the unseen 2.5 / 5 cm), and what no camera shows is
inside the sponge. The foam's give is Coulomb friction on the joint (foam hysteresis: pressed in
slowly it sinks ``(F - P)/k``, eased off by less than ``2P`` it stays), not a spring preloaded
against a stop: the top then stays exactly at rest under a first touch below 1 N whatever its
stiffness (the soft stop's give made the rest height depend on the stiffness by 17 um), and the
spring's rest length carries the top's weight, so at reset and first touch two sponges of other
stiffness render alike (``vision_max_px`` 0). The sponge's mass is fixed and its friction drawn
from ``rng``: both shift its pose before the press, so they cannot be hidden.

Why these magnitudes: stiffer than ~1 kN/m the fingers' compliance sets the force whatever the
foam, and softer than 150 N/m the foam would need more than its travel. ``scratch_time`` is the
excess a scratch takes to grind in (the leaky time above ``scratch_force``: time below pays it
back): the execution noise of DAgger (0.01 rad on the arm joints) kicks the pads 5-15 mm for a few
steps, several newtons, which a 0.1 s limit failed on 8 of 12 seeds and 0.3 s on 3 of 12. Strokes
run at 75 mm/s: at 0.125-0.2 m/s the base stuck and slipped on the board and the arm's lag swung
the force by 1.3-3 N (standard deviation; 0.3 N at 75 mm/s).

Expert (closed loop, state feedback): the four straight fingers' pads on the foam (palm down), like
a hand wiping a table. Away from the sponge it flies above it and descends to 3 mm above the
uncompressed top; on it, it circles the sponge round the nearest mark with paint left (12 mm
circles, the mark stays under the footprint) and sets the press: the full expert feels the pads'
normal force (``pad_forces``, index to little) and aims 40 % into the window, pressing in 0.3 mm
per N short (at most 0.5 mm a step) and easing off 1 mm per N over (at most 3 mm a step: easing off
is safe, overshooting is not); the force-blind expert (``blind`` = press depth, m) puts the pad
point that depth below the uncompressed top, reached at 0.5 mm a step. Both step from the arm's
servo target (its forward kinematics; the arm settles 0-6 mm above it under the press and trails it
by up to 6 mm while stroking), clamped to within 6 mm of the arm's actual pad point (0.5 mm above
it) so that a perturbed command is not built on. The blind expert reads only the sponge base's
pose, the marks' places and paint left (a camera sees them fade), the robot's joint positions and
servo targets; never touch, contact forces, the foam joint or the stiffness.

Physics: the board and the scouring layer are slippery (friction 0.2-0.4; the fingers grip the foam
at their 1.0), both sponge parts are soft on contact (solref 20 ms, as foam is; stiffer contacts
chattered), and the task uses MuJoCo's ``implicit`` integrator (with the earlier one-body sponge, a
spinning free sponge diverged under ``implicitfast`` in 26 of 60 drop tests and in 0 of 60 under
``implicit``, at ~25 % more physics time).
"""
from __future__ import annotations

import mujoco
import numpy as np

from retouch_rl.envs.expert_utils import OPEN, hand_palm_down, reach, step_toward
from retouch_rl.envs.params import Param, Value, draw
from retouch_rl.envs.robot import HOME
from retouch_rl.envs.spec_utils import WORLD_CONAFFINITY, WORLD_CONTYPE, set_contact
from retouch_rl.envs.task import BlindSweep, Task, register_task

BOARD_HALF = (0.12, 0.16, 0.07)  # a pedestal sunk into the table to the episode's height
FOOT_HALF = (0.035, 0.045)  # sponge footprint: x (along the fingers), y (across the hand)
BASE_HALF_Z, TOP_HALF_Z = 0.005, 0.025  # the scouring layer on the board; the foam above it
BASE_MASS, TOP_MASS = 0.035, 0.01  # kg
TRAVEL = 0.045  # m, how far the foam presses in before it bottoms out on the scouring layer
FOAM_DAMPING = 3.0  # N s/m, the foam's viscous part
SOFT_CONTACT = (0.02, 1.0)  # solref of the sponge's contacts
N_MARKS, MARK_RADIUS = 3, 0.012
MARK_REGION = (0.07, 0.11)  # marks lie within +-x, +-y of the board centre
MARK_SPACING = 0.06  # m, minimum distance between two marks
BOARD_X, BOARD_Y = (0.53, 0.58), (-0.04, 0.04)  # the sponge and marks stay >= 0.46 m out: within reach, palm down
PITCH = 0.45  # straight finger pads face down
SPEED = 0.0015  # m per control step while wiping (75 mm/s)
CIRCLE = 0.012  # m, radius of the expert's wiping circles round a mark
CENTRING = 0.0003  # m per control step by which the pads drift back toward the sponge's centre
GAP = 0.003  # m above the uncompressed top where the fast descent stops
PRESS_GAIN, PRESS_STEP = 0.0003, 0.0005  # m per N short of the target, largest step in (m)
RELEASE_GAIN, RELEASE_STEP = 0.001, 0.003  # m per N over the target, largest step out (m)
TARGET_SHARE = 0.4  # how far into the force window the expert aims (noise kicks overshoot)
ARM_LAG = 0.006  # m, how far the arm settles from its targets while pressing and stroking


@register_task
class SpongeWipe(Task):
    name = "SpongeWipe"
    instruction = "wipe the marks off the board with the sponge"
    settings = ("standard", "height")
    timeout_s = 60.0
    params = {
        "standard": {
            "board_height": Param((0.075, 0.09, 0.105), "board top above the table, m (seen)", choices=True,
                                  minimum=0.02),
            "foam_stiffness": Param((150.0, 1000.0), "foam stiffness past its give, N/m (hidden, log-uniform)",
                                    minimum=10.0),
            "foam_give": Param(1.0, "force the foam holds before it gives (its hysteresis), N", minimum=0.3),
            "wipe_force": Param(5.0, "sponge-board force from which paint comes off, N", minimum=0.1),
            "scratch_force": Param(7.5, "sponge-board force that scratches the board if held, N", minimum=0.5),
            "scratch_time": Param(0.3, "time above scratch_force (less the time below) that scratches, s",
                                  minimum=0.02),
            "paint_work": Param(0.5, "force times sliding distance that wipes one mark, N m", minimum=0.001),
            "friction": Param((0.2, 0.4), "board-sponge sliding friction", minimum=0.01),
        },
        "height": {
            "board_height": Param((0.025, 0.05), "board top above the table, m (seen): unseen heights", choices=True,
                                  train=(0.075, 0.09, 0.105), test=(0.025, 0.05), minimum=0.02),
        },
    }
    blind = BlindSweep("press_depth", "m", (0.004, 0.007, 0.01, 0.013, 0.016, 0.02, 0.024, 0.028, 0.033, 0.04),
                       "pad point below the sponge's uncompressed top; the full expert presses 9-36 mm")

    def build(self, spec, cfg):
        board = spec.worldbody.add_body(name="board", pos=[0.53, 0.0, 0.09 - BOARD_HALF[2]])
        g = board.add_geom(name="board", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(BOARD_HALF),
                           rgba=[0.85, 0.86, 0.88, 1])
        set_contact(g, cfg, contype=WORLD_CONTYPE, conaffinity=WORLD_CONAFFINITY | 2 | 4, condim=3)
        for k in range(N_MARKS):  # marks are paint: seen, never touched
            board.add_geom(name=f"mark_{k}", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[MARK_RADIUS, 0.0005, 0],
                           pos=[0, 0, BOARD_HALF[2] + 0.0005], rgba=[0.25, 0.18, 0.1, 1], contype=0, conaffinity=0)
        sponge = spec.worldbody.add_body(name="sponge", pos=[0.53, 0.0, 0.09 + BASE_HALF_Z])
        sponge.add_freejoint(name="sponge")
        s = sponge.add_geom(name="sponge", type=mujoco.mjtGeom.mjGEOM_BOX, size=[*FOOT_HALF, BASE_HALF_Z],
                            rgba=[0.2, 0.5, 0.25, 1], mass=BASE_MASS)
        set_contact(s, cfg, contype=WORLD_CONTYPE, conaffinity=WORLD_CONAFFINITY | 2 | 4, condim=4)
        s.solref = list(SOFT_CONTACT)
        top = sponge.add_body(name="sponge_top", pos=[0, 0, BASE_HALF_Z + TOP_HALF_Z])
        j = top.add_joint(name="foam", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 0, 1], range=[-TRAVEL, 0.0])
        j.damping = [FOAM_DAMPING, 0, 0]
        j.solref_limit = [0.004, 1.0]
        t = top.add_geom(name="sponge_top", type=mujoco.mjtGeom.mjGEOM_BOX, size=[*FOOT_HALF, TOP_HALF_Z],
                         rgba=[0.95, 0.8, 0.2, 1], mass=TOP_MASS)
        # The foam meets the hand only (arm and finger bits): it sinks into the board's box unseen.
        set_contact(t, cfg, contype=0, conaffinity=2 | 4, condim=4)
        t.solref = list(SOFT_CONTACT)
        spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICIT

    def bind(self, sim):
        m = sim.model
        self.board = sim.body_id("board")
        self.board_geom = sim.geom_id("board")
        self.marks = np.array([sim.geom_id(f"mark_{k}") for k in range(N_MARKS)])
        self.sponge = sim.body_id("sponge")
        self.sponge_geom = sim.geom_id("sponge")
        self.top = sim.body_id("sponge_top")
        self.top_geom = sim.geom_id("sponge_top")
        self.sponge_geoms = np.array([self.sponge_geom, self.top_geom])
        self.qadr = int(m.jnt_qposadr[sim.joint_id("sponge")])
        foam = sim.joint_id("foam")
        self.foam_qadr, self.foam_dof = int(m.jnt_qposadr[foam]), int(m.jnt_dofadr[foam])
        self.foam = foam
        self.mark_rgba = m.geom_rgba[self.marks[0]].copy()
        self.board_rgba = m.geom_rgba[self.board_geom].copy()
        self.tips = np.array([sim.site_id(f"{f}_tip") for f in ("index", "middle", "ring", "little")])
        hand_bodies = [b for b in sim._robot_bodies() if b >= m.body("hand").id]
        self.hand_geom = np.isin(m.geom_bodyid, hand_bodies)
        self.contact_local = _open_hand_point(sim, self.tips[:3])
        self._kin = mujoco.MjData(m)  # forward kinematics of the servo targets
        g = float(np.linalg.norm(m.opt.gravity))
        self.top_weight = TOP_MASS * g
        self.weight = (BASE_MASS + TOP_MASS) * g  # N: the board feels it besides the hand's press

    def reset(self, sim, rng):
        super().reset(sim, rng)
        m, d, p = sim.model, sim.data, self.p
        self.height = draw(rng, p.board_height, choices=True)
        centre = np.array([rng.uniform(*BOARD_X), rng.uniform(*BOARD_Y)])
        m.body_pos[self.board] = [*centre, self.height - BOARD_HALF[2]]
        marks = _spaced_points(rng, N_MARKS, MARK_REGION, MARK_SPACING)
        m.geom_pos[self.marks, :2] = marks
        m.geom_rgba[self.marks] = self.mark_rgba
        self.paint = np.ones(N_MARKS)  # share of each mark's paint left
        # The sponge starts on the board away from the marks' centroid, so every mark needs a wipe.
        start = -np.sign(marks.mean(0)) * np.array([0.05, 0.07]) + rng.uniform(-0.015, 0.015, 2)
        yaw = rng.uniform(-0.3, 0.3)
        d.qpos[self.qadr: self.qadr + 7] = [*(centre + start), self.height + BASE_HALF_Z,
                                            np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
        m.geom_friction[[self.board_geom, self.sponge_geom], 0] = draw(rng, p.friction)
        k = _log_uniform(self.hidden_rng, p.foam_stiffness)
        m.jnt_stiffness[self.foam] = k
        m.dof_frictionloss[self.foam_dof] = p.foam_give
        m.qpos_spring[self.foam_qadr] = self.top_weight / k  # the foam carries the top at rest
        self.set_hidden(foam_stiffness=k)
        self._local = None  # the marks in the sponge's frame at the last evaluation
        self._over = 0.0  # s above scratch_force, less the time below since
        self.force = 0.0

    # ---- state ---------------------------------------------------------------------------------
    def mark_xy(self, sim) -> np.ndarray:
        """(N_MARKS, 2) world positions of the marks."""
        return sim.data.geom_xpos[self.marks, :2]

    def marks_local(self, sim) -> np.ndarray:
        """(N_MARKS, 2) the marks in the sponge's footprint frame."""
        d = sim.data
        r = d.xmat[self.sponge].reshape(3, 3)[:2, :2]
        return (self.mark_xy(sim) - d.xpos[self.sponge][:2]) @ r

    def rest_top(self, sim) -> float:
        """World height (m) of the sponge's top face when the foam is not pressed in."""
        return float(sim.data.xpos[self.sponge][2] + BASE_HALF_Z + 2 * TOP_HALF_Z)

    def compression(self, sim) -> float:
        """How far the foam is pressed in (m)."""
        return float(-sim.data.qpos[self.foam_qadr])

    # ---- rubric --------------------------------------------------------------------------------
    def evaluate(self, sim):
        p = self.p
        self.force = sim.contact_force(self.sponge_geom, self.board_geom)
        dt = sim.cfg.control_dt
        self._over = max(0.0, self._over + (dt if self.force > p.scratch_force else -dt))
        local = self.marks_local(sim)
        if self._local is not None and self.force >= p.wipe_force:
            under = (np.abs(local) <= np.array(FOOT_HALF)).all(-1)
            slid = np.linalg.norm(local - self._local, axis=1)
            self.paint = np.where(under, np.maximum(self.paint - self.force * slid / p.paint_work, 0.0), self.paint)
            left = self.paint[:, None]  # the camera sees each mark fade into the board, then go
            sim.model.geom_rgba[self.marks] = left * self.mark_rgba + (1 - left) * self.board_rgba
            sim.model.geom_rgba[self.marks[self.paint <= 0], 3] = 0.0
        self._local = local
        n_wiped = int((self.paint <= 0).sum())
        some, every = n_wiped > 0, n_wiped == N_MARKS
        failure = None
        if self._over >= p.scratch_time:
            failure = (f"the sponge pressed the board harder than {p.scratch_force:g} N for {p.scratch_time:g} s: "
                       "the board is scratched")
        return self.award(0.5 * some + 0.5 * every, success=every and failure is None, failure=failure,
                          some_removed=some, all_removed=every)

    # ---- expert --------------------------------------------------------------------------------
    def expert(self, sim, blind=None):
        d = sim.data
        rot = hand_palm_down(PITCH)
        # Control the point between the index, middle and ring pads *of the straight hand*, rigid
        # in the hand frame: the real fingertips bend back under load, and steering them would
        # wind the arm further every step.
        contact = d.site_xpos[sim.palm_site] + d.xmat[sim.ik.hand_body].reshape(3, 3) @ self.contact_local
        sponge = d.xpos[self.sponge].copy()
        top = self.rest_top(sim)

        def go(target):
            return reach(sim, sim.palm_site, target - rot @ self.contact_local, OPEN, rot)

        lateral = np.linalg.norm((contact - sponge)[:2])
        if lateral < 0.025 and contact[2] < top + GAP + 0.001:
            return go(self._wipe(sim, contact, sponge, top, blind))
        cruise = top + 0.05
        if lateral > 0.008:
            # Away from the sponge: rise to cruise height when low and off to the side, then go over it.
            if contact[2] < top + 0.03 and lateral > 0.02:
                return go(step_toward(contact, np.array([contact[0], contact[1], cruise]), 0.012))
            goal = np.array([sponge[0], sponge[1], max(min(contact[2], cruise), top + 0.01)])
            return go(step_toward(contact, goal, 0.012))
        return go(step_toward(contact, np.array([sponge[0], sponge[1], top + GAP]), 0.006))

    def _wipe(self, sim, contact: np.ndarray, sponge: np.ndarray, top: float, blind: float | None) -> np.ndarray:
        """(3,) the pad point's next target on the sponge: a stroke round the nearest mark left and
        the press (felt, or ``blind`` m below the uncompressed top)."""
        cmd = self._commanded_point(sim)
        # The arm settles 0-6 mm above its target under the press and trails it by up to 6 mm
        # while stroking: a target further off is a disturbance (a perturbed command), not a press
        # or a stroke to build on.
        cmd[2] = np.clip(cmd[2], contact[2] - ARM_LAG, contact[2] + 0.0005)
        xy = contact[:2] + _clip_norm(cmd[:2] - contact[:2], ARM_LAG)
        xy = xy + _clip_norm(sponge[:2] - contact[:2], CENTRING)  # drift back over the sponge's centre
        left = self.paint > 0
        if left.any() and contact[2] < top - 0.001:  # pressed into the foam: the sponge follows
            marks = self.mark_xy(sim)[left]
            near = marks[np.argmin(np.linalg.norm(marks - sponge[:2], axis=1))]
            xy = xy + step_toward(sponge[:2], _circle_step(sponge[:2], near), SPEED) - sponge[:2]
        if blind is not None:
            return np.array([*xy, step_toward(cmd[2:], np.array([top - blind]), PRESS_STEP)[0]])
        p = self.p
        target = p.wipe_force + TARGET_SHARE * (p.scratch_force - p.wipe_force) - self.weight
        short = target - float(sim.pad_forces()[1:, 2].sum())  # N; in slowly, out fast
        dz = min(PRESS_GAIN * short, PRESS_STEP) if short > 0 else max(RELEASE_GAIN * short, -RELEASE_STEP)
        return np.array([*xy, cmd[2] - dz])

    def _commanded_point(self, sim) -> np.ndarray:
        """(3,) where the arm's servo targets put the straight-hand pad point (m): the press
        integrates there, since the arm trails its targets by a few millimetres."""
        k = self._kin
        k.qpos[sim.qpos_adr] = sim.data.ctrl[:len(sim.qpos_adr)]
        mujoco.mj_kinematics(sim.model, k)
        return k.site_xpos[sim.palm_site] + k.xmat[sim.ik.hand_body].reshape(3, 3) @ self.contact_local


def _log_uniform(rng: np.random.Generator, value: Value) -> float:
    """A number log-uniform in a ``(low, high)`` range (or the number itself)."""
    if not isinstance(value, tuple):
        return float(value)
    return float(np.exp(rng.uniform(np.log(value[0]), np.log(value[1]))))


def _clip_norm(v: np.ndarray, limit: float) -> np.ndarray:
    n = np.linalg.norm(v)
    return v if n <= limit else v * (limit / n)


def _circle_step(pos: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """The point of the ``CIRCLE`` round ``centre`` a ``SPEED`` arc on from ``pos``'s bearing."""
    rel = pos - centre
    ang = np.arctan2(rel[1], rel[0]) + SPEED / CIRCLE
    return centre + CIRCLE * np.array([np.cos(ang), np.sin(ang)])


def _open_hand_point(sim, sites) -> np.ndarray:
    """Mean of ``sites`` with the hand open (fingers straight), relative to the palm site, in the
    hand frame."""
    d = mujoco.MjData(sim.model)
    d.qpos[sim.qpos_adr] = HOME
    mujoco.mj_kinematics(sim.model, d)
    r = d.xmat[sim.ik.hand_body].reshape(3, 3)
    return r.T @ (d.site_xpos[sites].mean(0) - d.site_xpos[sim.palm_site])


def _spaced_points(rng: np.random.Generator, n: int, half: tuple[float, float], spacing: float) -> np.ndarray:
    """``n`` points uniform in the box ``+-half`` at least ``spacing`` apart (rejection sampling)."""
    pts: list[np.ndarray] = []
    while len(pts) < n:
        p = rng.uniform(-np.array(half), np.array(half))
        if all(np.linalg.norm(p - q) >= spacing for q in pts):
            pts.append(p)
    return np.stack(pts)
