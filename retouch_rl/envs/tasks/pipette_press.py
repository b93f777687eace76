"""Pipette Press: grasp a pipette standing in its rack and press its spring-loaded plunger button
with the thumb [SPEC 7].

Rubric: 0.4 once the pipette is grasped (the palm and at least two fingers on it); +0.3 once the
button is depressed >= 1/3 of its travel while grasped; +0.3 once it is depressed >= 1/2 of its
travel while grasped (the episode then ends).

The pipette: a barrel on a vertical slide in its rack (it can be lifted out; it rests on the
rack's stop), a head on top of the barrel that reaches forward over the fist, and at the head's
end the plunger button on a sprung slide joint (a preloaded spring: it resists from the first
millimetre). The button sits where the thumb of a hand holding the barrel can press it.

Randomized per episode (seeded): the rack's position, height (2-8 cm) and yaw (+-0.2 rad), the
spring's stiffness (150-400 N/m; the images do not show it), the pipette's mass and friction.

Expert: a side power grasp of the barrel (palm toward the pipette, finger row vertical, thumb on
top beside the head), then the thumb flexes onto the button, pressing further each step until
the button reaches 60 % of its travel. Each step it re-reads the pipette's pose, the hand's
contacts and the button's travel, so it retracts and approaches again whenever the grasp is lost.
"""
from __future__ import annotations

import mujoco
import numpy as np

from retouch_rl.envs.expert_utils import hand_posture, hand_side, reach, rotate_toward, step_toward
from retouch_rl.envs.spec_utils import WORLD_CONAFFINITY, WORLD_CONTYPE, set_contact
from retouch_rl.envs.task import Task, register_task

BARREL_RADIUS, BARREL_HALF = 0.012, 0.05  # m; the barrel runs from the rack's top up to 10 cm
HEAD_HALF = (0.035, 0.008, 0.005)  # the head over the barrel, reaching forward (+x of the pipette)
HEAD_X = 0.03
BUTTON_X = 0.057  # m, button axis in front of the barrel axis
BUTTON_RADIUS, BUTTON_HALF = 0.011, 0.004
TRAVEL = 0.012  # m, full button travel
PRELOAD = 0.006  # m, the spring's rest length beyond the top stop
RACK_HALF = (0.04, 0.04, 0.06)
HEIGHT_RANGE = (0.02, 0.08)  # m, rack top above the table
X_RANGE, Y_RANGE, YAW_RANGE = (0.48, 0.58), (-0.08, 0.08), (-0.2, 0.2)
STIFFNESS_RANGE = (150.0, 400.0)  # N/m
LIFT_RANGE = 0.05  # m the pipette can be drawn up out of its rack
# Where the hand holds the barrel: the barrel axis at GRASP_LOCAL (hand frame, relative to the palm
# site), the hand's y = 0 plane GRASP_Z above the barrel's bottom (finger row below the head).
GRASP_LOCAL = np.array([0.012, 0.0, 0.028])
GRASP_Z = 0.056
APPROACH = 0.07  # m: the pre-grasp stands off on the pipette's -y side (the palm faces +y)
PRESS_GOAL = 0.6  # the expert presses to this fraction of the travel
THUMB_ROT = 0.2
CLOSE = hand_posture(thumb_rot=THUMB_ROT, index_mcp=1.5, index_pip=1.5, middle_mcp=1.5, middle_pip=1.5,
                     ring_mcp=1.5, ring_pip=1.5, little_mcp=1.5, little_pip=1.5)
OPEN = hand_posture(thumb_rot=THUMB_ROT)
THUMB_MCP = 1  # index of thumb_mcp in the hand posture (12,)
# Pressing, the thumb's target leads its angle by THUMB_LEAD (a bounded press of about
# kp * lead / 6.5 cm = 14 N, enough for the stiffest spring), never past THUMB_MAX.
THUMB_LEAD, THUMB_MAX = 0.3, 0.9


@register_task
class PipettePress(Task):
    name = "PipettePress"
    instruction = "pick up the pipette and press its button"
    settings = ("standard",)
    timeout_s = 60.0

    def build(self, spec, cfg):
        rack = spec.worldbody.add_body(name="rack", pos=[0.53, 0.0, 0.05 - RACK_HALF[2]])
        g = rack.add_geom(name="rack", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(RACK_HALF), rgba=[0.3, 0.3, 0.35, 1])
        set_contact(g, cfg, contype=WORLD_CONTYPE, conaffinity=WORLD_CONAFFINITY | 2 | 4, condim=3)
        pip = rack.add_body(name="pipette", pos=[0, 0, RACK_HALF[2]])
        j = pip.add_joint(name="pipette", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 0, 1], range=[0.0, LIFT_RANGE])
        j.damping = [0.5, 0, 0]
        pip.add_geom(name="barrel", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[BARREL_RADIUS, BARREL_HALF, 0],
                     pos=[0, 0, BARREL_HALF], rgba=[0.9, 0.9, 0.92, 1], mass=0.03)
        pip.add_geom(name="head", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(HEAD_HALF),
                     pos=[HEAD_X, 0, 2 * BARREL_HALF + HEAD_HALF[2]], rgba=[0.2, 0.45, 0.8, 1], mass=0.01)
        pip.add_geom(name="tip", type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.004, 0.02, 0], pos=[0, 0, -0.01],
                     rgba=[0.95, 0.95, 0.95, 1], contype=0, conaffinity=0, mass=0.0)  # sits in the rack
        for geom in pip.geoms[:2]:
            set_contact(geom, cfg, contype=WORLD_CONTYPE, conaffinity=WORLD_CONAFFINITY | 2 | 4, condim=4)
        top = 2 * BARREL_HALF + 2 * HEAD_HALF[2]
        button = pip.add_body(name="button", pos=[BUTTON_X, 0, top + BUTTON_HALF + 0.001])
        bj = button.add_joint(name="button", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 0, 1],
                              range=[-TRAVEL, 0.0], stiffness=250.0, springref=PRELOAD)
        bj.damping = [1.0, 0, 0]
        cap = button.add_geom(name="button", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[BUTTON_RADIUS, BUTTON_HALF, 0],
                              rgba=[0.85, 0.2, 0.15, 1], mass=0.005)
        set_contact(cap, cfg, contype=WORLD_CONTYPE, conaffinity=WORLD_CONAFFINITY | 2 | 4, condim=4)
        spec.add_exclude(bodyname1="rack", bodyname2="pipette")  # the barrel slides inside the rack
        spec.add_exclude(bodyname1="pipette", bodyname2="button")  # the button slides into the head

    def bind(self, sim):
        m = sim.model
        self.rack = sim.body_id("rack")
        self.pipette = sim.body_id("pipette")
        self.geoms = np.array([sim.geom_id("barrel"), sim.geom_id("head"), sim.geom_id("button")])
        self.joint = sim.joint_id("pipette")
        self.button = sim.joint_id("button")
        self.qadr = int(m.jnt_qposadr[self.joint])
        self.button_qadr = int(m.jnt_qposadr[self.button])
        hand = m.body("hand").id
        self.hand_geom = np.isin(m.geom_bodyid, [b for b in sim._robot_bodies() if b >= hand])
        self.palm_body = hand
        self.finger_bodies = {m.body(f"{f}_{k}").id for f in ("index", "middle", "ring", "little")
                              for k in ("proximal", "distal")}

    def reset(self, sim, rng):
        super().reset(sim, rng)
        m, d = sim.model, sim.data
        self.height = rng.uniform(*HEIGHT_RANGE)
        self.yaw = rng.uniform(*YAW_RANGE)
        xy = [rng.uniform(*X_RANGE), rng.uniform(*Y_RANGE)]
        m.body_pos[self.rack] = [*xy, self.height - RACK_HALF[2]]
        m.body_quat[self.rack] = [np.cos(self.yaw / 2), 0, 0, np.sin(self.yaw / 2)]
        self.stiffness = rng.uniform(*STIFFNESS_RANGE)
        m.jnt_stiffness[self.button] = self.stiffness
        m.body_mass[self.pipette] = rng.uniform(0.025, 0.05)
        m.geom_friction[self.geoms[0], 0] = rng.uniform(0.7, 1.1)
        d.qpos[self.qadr] = 0.0
        d.qpos[self.button_qadr] = 0.0

    # ---- state ---------------------------------------------------------------------------------
    def travel(self, sim) -> float:
        """Button travel as a fraction of the full travel, 0 (up) to 1 (bottomed out)."""
        return max(0.0, float(-sim.data.qpos[self.button_qadr] / TRAVEL))  # the preload presses it onto the stop

    def rest_base(self, sim) -> np.ndarray:
        """Where the barrel's bottom is when the pipette rests in its rack (world)."""
        d = sim.data
        return d.xpos[self.rack] + d.xmat[self.rack].reshape(3, 3) @ np.array([0.0, 0.0, RACK_HALF[2]])

    def hand_bodies_on(self, sim) -> set[int]:
        """Hand bodies touching the barrel or the head (the pipette's handle)."""
        d = sim.data
        n = d.ncon
        g1, g2 = d.contact.geom1[:n], d.contact.geom2[:n]
        handle = self.geoms[:2]
        other = np.where(np.isin(g1, handle), g2, np.where(np.isin(g2, handle), g1, -1))
        other = other[other >= 0]
        return set(sim.model.geom_bodyid[other[self.hand_geom[other]]].tolist())

    def grasped(self, sim) -> bool:
        """The palm and at least two finger links on the handle."""
        bodies = self.hand_bodies_on(sim)
        return self.palm_body in bodies and len(bodies & self.finger_bodies) >= 2

    # ---- rubric --------------------------------------------------------------------------------
    def evaluate(self, sim):
        grasped = self.grasped(sim)
        travel = self.travel(sim) if grasped else 0.0
        third, half = travel >= 1 / 3 - 1e-9, travel >= 0.5 - 1e-9
        r = self.status.rubric
        credit = (0.4 * (grasped or r.get("grasped", False)) + 0.3 * (third or r.get("third", False))
                  + 0.3 * (half or r.get("half", False)))
        return self.award(credit, success=half, grasped=grasped, third=third, half=half)

    # ---- expert --------------------------------------------------------------------------------
    def expert(self, sim, blind=None):
        d = sim.data
        goal_rot = hand_side(self.yaw)
        hand_now = d.xmat[sim.ik.hand_body].reshape(3, 3)
        rot = rotate_toward(hand_now, goal_rot, 0.08)
        aligned = np.abs(hand_now - goal_rot).max() < 0.1
        grip = d.site_xpos[sim.palm_site] + hand_now @ GRASP_LOCAL  # the hand's barrel point

        def go(target, hand):
            return reach(sim, sim.palm_site, target - rot @ GRASP_LOCAL, hand, rot)

        base = self.rest_base(sim)  # grasp it where it stands (following it up would draw it out)
        grasp = base + np.array([0.0, 0.0, GRASP_Z])
        side = goal_rot[:, 0]  # the palm normal: the hand approaches along it
        pre = grasp - APPROACH * side
        safe = pre + np.array([0.0, 0.0, 0.08])
        on = self.hand_bodies_on(sim)
        if self.grasped(sim) or (self.palm_body in on and np.linalg.norm(grip - grasp) < 0.01):
            hand = CLOSE.copy()
            if self.grasped(sim):
                # Press: flex the thumb past where it is, until the button reaches the goal travel.
                thumb = float(sim.proprio[6 + THUMB_MCP])
                hand[THUMB_MCP] = min(THUMB_MAX, thumb + THUMB_LEAD) if self.travel(sim) < PRESS_GOAL else thumb
            return go(step_toward(grip, grasp, 0.006), hand)  # held where it stands in its rack
        if np.linalg.norm(grip - grasp) < 0.006:
            return go(grasp, CLOSE)  # at the barrel: close the fist
        fingers_open = np.abs(sim.proprio[6:] - OPEN).max() < 0.3
        if aligned and fingers_open and _near_segment(grip, pre, grasp, 0.012):
            return go(step_toward(grip, grasp, 0.006), OPEN)  # palm onto the barrel
        if aligned and fingers_open and _near_segment(grip, safe, pre, 0.015):
            return go(step_toward(grip, pre, 0.01), OPEN)
        # Anywhere else: rise clear of the pipette first, then fly to above the pre-grasp point.
        low = grip[2] < safe[2] - 0.02 and np.linalg.norm((grip - grasp)[:2]) < 0.15
        goal = np.array([grip[0], grip[1], safe[2]]) if low else safe
        return go(step_toward(grip, goal, 0.012), OPEN)


def _near_segment(p: np.ndarray, a: np.ndarray, b: np.ndarray, tol: float) -> bool:
    """Whether point ``p`` lies within ``tol`` of the segment ``a``-``b``."""
    ab = b - a
    t = np.clip((p - a) @ ab / max(ab @ ab, 1e-12), 0.0, 1.0)
    return float(np.linalg.norm(p - (a + t * ab))) < tol
