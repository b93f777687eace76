"""Sponge Wipe: push a sponge over a board and wipe off every mark, at an unknown height [SPEC 7].

Rubric: 0.5 once some mark is removed; +0.5 once all are removed (the episode then ends). A mark
is removed when the sponge passes over it (the mark lies under the sponge's footprint) while the
sponge presses on the board with a normal force of at least ``WIPE_FORCE``.

Randomized per episode (seeded): the board's height (setting ``standard``: 7.5 / 9 / 10.5 cm;
setting ``height``: the unseen 2.5 / 5 cm), its position, the marks' positions, the sponge's pose,
mass and friction. The height is what touch tells: the cameras see the board, but the policy
must feel when the sponge meets it and how hard it is pressing.

Expert: the four straight fingers' pads on the sponge's top (palm down), like a hand wiping a
table. Each step it reads the sponge's pose, the marks left and the sponge-board force: away from
the sponge it flies above it and descends onto it; on it, it regulates the pressing force by the
fingertip height and drags the sponge toward the nearest remaining mark. A sponge that slid out
from under the fingers is approached again.

Physics: the board and the sponge's underside are slippery (friction 0.2-0.4; the fingers grip
the sponge at their 1.0, a pair taking the larger), the sponge is a little soft (solref 10 ms),
and the task switches the model to MuJoCo's ``implicit`` integrator (a spinning free sponge
diverges under ``implicitfast``; see ``build``).
"""
from __future__ import annotations

import mujoco
import numpy as np

from retouch_rl.envs.expert_utils import OPEN, hand_palm_down, reach, step_toward
from retouch_rl.envs.robot import HOME
from retouch_rl.envs.spec_utils import WORLD_CONAFFINITY, WORLD_CONTYPE, set_contact
from retouch_rl.envs.task import Task, register_task

HEIGHTS = {"standard": (0.075, 0.09, 0.105), "height": (0.025, 0.05)}  # m, board top above the table
BOARD_HALF = (0.12, 0.16, 0.07)  # a pedestal sunk into the table to the episode's height
SPONGE_HALF = (0.035, 0.045, 0.012)  # x (along the fingers), y (across the hand), z
N_MARKS, MARK_RADIUS = 3, 0.012
MARK_REGION = (0.07, 0.11)  # marks lie within +-x, +-y of the board centre
MARK_SPACING = 0.06  # m, minimum distance between two marks
WIPE_FORCE = 3.0  # N, sponge-on-board normal force that wipes a mark
BOARD_X, BOARD_Y = (0.53, 0.58), (-0.04, 0.04)  # the sponge and marks stay >= 0.46 m out: within reach, palm down
PITCH = 0.45  # straight finger pads face down
PRESS_FORCE = 8.0  # N, the expert's target sponge-board force
SPEED = 0.004  # m per control step while wiping (0.2 m/s)


@register_task
class SpongeWipe(Task):
    name = "SpongeWipe"
    instruction = "wipe the marks off the board with the sponge"
    settings = ("standard", "height")
    timeout_s = 60.0

    def build(self, spec, cfg):
        board = spec.worldbody.add_body(name="board", pos=[0.53, 0.0, 0.09 - BOARD_HALF[2]])
        g = board.add_geom(name="board", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(BOARD_HALF),
                           rgba=[0.85, 0.86, 0.88, 1])
        set_contact(g, cfg, contype=WORLD_CONTYPE, conaffinity=WORLD_CONAFFINITY | 2 | 4, condim=3)
        g.friction = [0.3, 0.005, 0.0001]  # a smooth, wet board: the sponge slides on it
        for k in range(N_MARKS):  # marks are paint: seen, never touched
            board.add_geom(name=f"mark_{k}", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[MARK_RADIUS, 0.0005, 0],
                           pos=[0, 0, BOARD_HALF[2] + 0.0005], rgba=[0.25, 0.18, 0.1, 1], contype=0, conaffinity=0)
        sponge = spec.worldbody.add_body(name="sponge", pos=[0.53, 0.0, 0.09 + SPONGE_HALF[2]])
        sponge.add_freejoint(name="sponge")
        s = sponge.add_geom(name="sponge", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(SPONGE_HALF),
                            rgba=[0.95, 0.8, 0.2, 1], mass=0.04)
        set_contact(s, cfg, contype=WORLD_CONTYPE, conaffinity=WORLD_CONAFFINITY | 2 | 4, condim=4)
        s.friction = [0.3, 0.005, 0.0001]  # pair friction is the max: fingers grip it at theirs (1.0)
        s.solref = [0.01, 1.0]  # a little give, as foam has
        # The implicit integrator keeps the Coriolis terms' derivatives, which implicitfast drops:
        # a spinning free sponge (flicked off the board) diverged under implicitfast in 26 of 60
        # drop tests (0 of 60 here), at about 25 % more physics time.
        spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICIT

    def bind(self, sim):
        m = sim.model
        self.board = sim.body_id("board")
        self.board_geom = sim.geom_id("board")
        self.marks = np.array([sim.geom_id(f"mark_{k}") for k in range(N_MARKS)])
        self.sponge = sim.body_id("sponge")
        self.sponge_geom = sim.geom_id("sponge")
        self.qadr = int(m.jnt_qposadr[sim.joint_id("sponge")])
        self.mark_rgba = m.geom_rgba[self.marks[0]].copy()
        self.tips = np.array([sim.site_id(f"{f}_tip") for f in ("index", "middle", "ring", "little")])
        hand_bodies = [b for b in sim._robot_bodies() if b >= m.body("hand").id]
        self.hand_geom = np.isin(m.geom_bodyid, hand_bodies)
        self._force = np.zeros(6)
        self.contact_local = _open_hand_point(sim, self.tips[:3])

    def reset(self, sim, rng):
        super().reset(sim, rng)
        m, d = sim.model, sim.data
        self.height = float(rng.choice(HEIGHTS[self.setting]))
        centre = np.array([rng.uniform(*BOARD_X), rng.uniform(*BOARD_Y)])
        m.body_pos[self.board] = [*centre, self.height - BOARD_HALF[2]]
        marks = _spaced_points(rng, N_MARKS, MARK_REGION, MARK_SPACING)
        m.geom_pos[self.marks, :2] = marks
        m.geom_rgba[self.marks] = self.mark_rgba
        self.remaining = np.ones(N_MARKS, bool)
        # The sponge starts on the board away from the marks' centroid, so every mark needs a wipe.
        start = -np.sign(marks.mean(0)) * np.array([0.05, 0.07]) + rng.uniform(-0.015, 0.015, 2)
        yaw = rng.uniform(-0.3, 0.3)
        d.qpos[self.qadr: self.qadr + 7] = [*(centre + start), self.height + SPONGE_HALF[2],
                                            np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
        m.body_mass[self.sponge] = rng.uniform(0.03, 0.06)
        m.geom_friction[self.board_geom, 0] = rng.uniform(0.2, 0.4)
        m.geom_friction[self.sponge_geom, 0] = m.geom_friction[self.board_geom, 0]

    # ---- state ---------------------------------------------------------------------------------
    def mark_xy(self, sim) -> np.ndarray:
        """(N_MARKS, 2) world positions of the marks."""
        return sim.data.geom_xpos[self.marks, :2]

    def press_force(self, sim) -> float:
        """Normal force (N) between the sponge and the board."""
        return self._contact_force(sim, lambda other: other == self.board_geom)

    def hand_force(self, sim) -> float:
        """Normal force (N) between the hand and the sponge."""
        return self._contact_force(sim, lambda other: self.hand_geom[other])

    def _contact_force(self, sim, is_other) -> float:
        d = sim.data
        total = 0.0
        for i in range(d.ncon):
            c = d.contact[i]
            if self.sponge_geom not in (c.geom1, c.geom2) or c.efc_address < 0:
                continue
            other = c.geom2 if c.geom1 == self.sponge_geom else c.geom1
            if is_other(other):
                mujoco.mj_contactForce(sim.model, d, i, self._force)
                total += self._force[0]
        return total

    def under_sponge(self, sim, xy: np.ndarray) -> np.ndarray:
        """Which of the points ``xy`` (N, 2) lie under the sponge's footprint."""
        d = sim.data
        r = d.xmat[self.sponge].reshape(3, 3)[:2, :2]
        local = (xy - d.xpos[self.sponge][:2]) @ r
        return (np.abs(local) <= np.array(SPONGE_HALF[:2])).all(-1)

    # ---- rubric --------------------------------------------------------------------------------
    def evaluate(self, sim):
        if self.press_force(sim) >= WIPE_FORCE:
            wiped = self.remaining & self.under_sponge(sim, self.mark_xy(sim))
            if wiped.any():
                self.remaining &= ~wiped
                sim.model.geom_rgba[self.marks[wiped], 3] = 0.0  # the camera sees the mark vanish
        n_wiped = int(N_MARKS - self.remaining.sum())
        some, every = n_wiped > 0, n_wiped == N_MARKS
        return self.award(0.5 * some + 0.5 * every, success=every, some_removed=some, all_removed=every)

    # ---- expert --------------------------------------------------------------------------------
    def expert(self, sim, blind=None):
        d = sim.data
        rot = hand_palm_down(PITCH)
        # Control the point between the index, middle and ring pads *of the straight hand*, rigid
        # in the hand frame: the real fingertips bend back under load, and steering them would
        # wind the arm further every step.
        palm = d.site_xpos[sim.palm_site]
        contact = palm + d.xmat[sim.ik.hand_body].reshape(3, 3) @ self.contact_local
        sponge = d.xpos[self.sponge].copy()
        top = sponge[2] + SPONGE_HALF[2]

        def go(target):
            return reach(sim, sim.palm_site, target - rot @ self.contact_local, OPEN, rot)

        lateral = np.linalg.norm((contact - sponge)[:2])
        if self.hand_force(sim) > 0.5 and lateral < 0.025:
            # On the sponge: drag it toward the nearest mark left, pressing with a depth set by
            # the sponge-board force (proportional, about the depth that gives PRESS_FORCE).
            marks = self.mark_xy(sim)[self.remaining]
            goal_xy = contact[:2]
            if len(marks):
                near = marks[np.argmin(np.linalg.norm(marks - sponge[:2], axis=1))]
                goal_xy = contact[:2] + step_toward(sponge[:2], near, SPEED) - sponge[:2]
            depth = float(np.clip(0.005 + 0.0005 * (PRESS_FORCE - self.press_force(sim)), 0.0, 0.012))
            return go(np.array([*goal_xy, top - depth]))
        cruise = top + 0.05
        if lateral > 0.008:
            # Away from the sponge: rise to cruise height when low and off to the side, then go over it.
            if contact[2] < top + 0.03 and lateral > 0.02:
                return go(step_toward(contact, np.array([contact[0], contact[1], cruise]), 0.012))
            goal = np.array([sponge[0], sponge[1], max(min(contact[2], cruise), top + 0.01)])
            return go(step_toward(contact, goal, 0.012))
        # Over the sponge: descend onto it (the fingers are compliant; aim a little into it).
        return go(step_toward(contact, np.array([sponge[0], sponge[1], top - 0.005]), 0.006))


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
