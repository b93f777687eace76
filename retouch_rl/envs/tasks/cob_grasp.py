"""Cob Grasp: pinch a small corn cob standing on a pedestal of unknown height, lift it and hold it
without slip [SPEC 7].

Rubric: 0.4 once the cob is lifted (its base >= ``LIFT`` above the pedestal, the hand touching
it); +0.3 once it is lifted in a stable pinch posture (thumb pad and an index or middle pad on
it, the cob upright within ``MAX_TILT``); +0.3 once that pinch has held for 3 s in a row with the
cob moving less than ``SLIP`` in the hand (the episode then ends).

Randomized per episode (seeded): the pedestal's position and height (2-10 cm), the cob's mass
(40-120 g) and friction. Setting ``position``: the pedestal stands outside the training region
(a ring around it), to test positions never seen in training. The cob stands in a low collar (a
holder) on the pedestal, so a cob set back down stays upright on it.

Physics: the cob has condim 6 (rolling friction), and the task switches the model to MuJoCo's
``implicit`` integrator: a thin spinning body diverges under ``implicitfast`` (see below).

Expert: a precision pinch from above. Fingers down, thumb opposed, the index and middle fingers
and the thumb open; the pinch point (between the thumb and index pads) comes down over the cob's
upper part, the thumb and the two fingers close on it, and the hand lifts it 10 cm. Each step it
re-reads the cob's pose: a cob that slipped out is grasped again, one held askew is set back in
its holder and pinched again, one knocked off its pedestal is left alone (this hand cannot pick a
cob up lying on the table).
"""
from __future__ import annotations

import mujoco
import numpy as np

from retouch_rl.envs.expert_utils import hand_down, hand_posture, reach, step_toward
from retouch_rl.envs.spec_utils import WORLD_CONAFFINITY, WORLD_CONTYPE, set_contact
from retouch_rl.envs.task import Task, register_task

COB_RADIUS, COB_HALF = 0.012, 0.04  # m: a small cob, 8 cm tall
PEDESTAL_HALF = (0.03, 0.03, 0.06)
COLLAR = (0.0135, 0.003, 0.006)  # inner half-width, wall half-thickness, half-height (m)
HEIGHT_RANGE = (0.02, 0.10)  # m, pedestal top above the table
TRAIN_X, TRAIN_Y = (0.48, 0.58), (-0.08, 0.08)  # the training region
TEST_X, TEST_Y = (0.42, 0.64), (-0.15, 0.15)  # `position`: here, but outside TRAIN (+ MARGIN)
MARGIN = 0.01
MASS_RANGE = (0.04, 0.12)  # kg
NOMINAL_MASS = 0.08
# A solid cylinder this thin has an axial inertia 8x below its transverse one; spinning (e.g.
# knocked off its pedestal) at the 2 ms step its explicit gyroscopic term then diverges in free
# flight (seen at ~40 rad/s). The axial inertia is raised to 2/3 of the transverse one, which
# keeps it stable beyond 200 rad/s and changes nothing a grasp depends on (mass, shape, friction).
AXIAL_INERTIA_RATIO = 2 / 3
LIFT = 0.05  # m, the rubric's lift of the cob's base above the pedestal
LIFT_TARGET = 0.10  # m, the expert lifts this high
MAX_TILT = 0.35  # rad
ROLL_FRICTION = 0.002  # m
HOLD_S, SLIP = 3.0, 0.01
PINCH_DEPTH = 0.022  # m, the pinch point sits this far below the cob's top
# Midway between the thumb and index pads of the open pinch hand (pads at x = 0.057 and -0.023,
# measured from the hand's kinematics), in the hand frame relative to the palm site.
PINCH_LOCAL = np.array([0.018, 0.03, 0.09])
CURLED = dict(ring_mcp=1.6, ring_pip=1.8, little_mcp=1.6, little_pip=1.8)
OPEN_PINCH = hand_posture(thumb_rot=1.6, thumb_mcp=-0.2, index_mcp=-0.2, middle_mcp=-0.2, **CURLED)
# Closing: the fingers' distal joints curl more than the thumb's, so the index and middle pads
# meet the cob as high as the (shorter) thumb's pad and the pinch holds it upright (tilt < 0.1 rad).
CLOSE_PINCH = hand_posture(thumb_rot=1.6, thumb_mcp=0.7, thumb_ip=-0.2, index_mcp=0.9, index_pip=1.0,
                           middle_mcp=0.9, middle_pip=1.0, **CURLED)
SQUEEZE = 0.25  # rad: the pinch closes this far past the fingers' current angles (a bounded grip)


@register_task
class CobGrasp(Task):
    name = "CobGrasp"
    instruction = "pick up the corn cob"
    settings = ("standard", "position")
    timeout_s = 60.0

    def build(self, spec, cfg):
        ped = spec.worldbody.add_body(name="pedestal", pos=[0.53, 0.0, 0.06 - PEDESTAL_HALF[2]])
        g = ped.add_geom(name="pedestal", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(PEDESTAL_HALF),
                         rgba=[0.35, 0.45, 0.35, 1])
        set_contact(g, cfg, contype=WORLD_CONTYPE, conaffinity=WORLD_CONAFFINITY | 2 | 4, condim=3)
        # A low collar round the cob's foot (a cob holder): a cob dropped back onto the pedestal
        # stays on it, nearly upright, instead of toppling off.
        w, t, hc = COLLAR
        top = PEDESTAL_HALF[2] + hc
        for k, (x, y, hx, hy) in enumerate([(w + t, 0, t, w + 2 * t), (-w - t, 0, t, w + 2 * t),
                                            (0, w + t, w, t), (0, -w - t, w, t)]):
            wall = ped.add_geom(name=f"collar_{k}", type=mujoco.mjtGeom.mjGEOM_BOX, size=[hx, hy, hc],
                                pos=[x, y, top], rgba=[0.3, 0.4, 0.3, 1])
            set_contact(wall, cfg, contype=WORLD_CONTYPE, conaffinity=WORLD_CONAFFINITY | 2 | 4, condim=3)
        # The implicit integrator keeps the Coriolis terms' derivatives, which implicitfast drops:
        # a thin cob spinning after a knock diverged under implicitfast in 25 of 60 drop tests
        # (0 of 60 here), at about 25 % more physics time.
        spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICIT
        cob = spec.worldbody.add_body(name="cob", pos=[0.53, 0.0, 0.06 + COB_HALF])
        cob.add_freejoint(name="cob")
        cob.explicitinertial = True
        cob.mass, cob.inertia = NOMINAL_MASS, list(_inertia(NOMINAL_MASS))
        cob.ipos, cob.iquat = [0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]  # centre of mass at the body origin
        c = cob.add_geom(name="cob", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[COB_RADIUS, COB_HALF, 0],
                         rgba=[0.95, 0.8, 0.25, 1])
        set_contact(c, cfg, contype=WORLD_CONTYPE, conaffinity=WORLD_CONAFFINITY | 2 | 4, condim=6)
        c.solref = [0.008, 1.0]  # a thin, light body: a softer contact keeps the pinch stable
        # Rolling friction (condim 6): a dropped cob stops rolling, and soft pads resist it turning.
        c.friction = [cfg.friction[0], cfg.friction[1], ROLL_FRICTION]
        for k in range(4):  # kernel rows: looks only
            a = k * np.pi / 2
            cob.add_geom(type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.003, COB_HALF * 0.85, 0],
                         pos=[COB_RADIUS * np.cos(a), COB_RADIUS * np.sin(a), 0], rgba=[0.9, 0.7, 0.15, 1],
                         contype=0, conaffinity=0, mass=0.0)

    def bind(self, sim):
        m = sim.model
        self.pedestal = sim.body_id("pedestal")
        self.body = sim.body_id("cob")
        self.geom = sim.geom_id("cob")
        self.qadr = int(m.jnt_qposadr[sim.joint_id("cob")])
        self.dof = int(m.jnt_dofadr[sim.joint_id("cob")])
        hand_bodies = [b for b in sim._robot_bodies() if b >= m.body("hand").id]
        self.hand_geom = np.isin(m.geom_bodyid, hand_bodies)
        self.pads = {f: sim.geom_id(f"{f}_pad") for f in ("thumb", "index", "middle")}

    def reset(self, sim, rng):
        super().reset(sim, rng)
        m, d = sim.model, sim.data
        self.height = rng.uniform(*HEIGHT_RANGE)
        self.xy = _position(rng, self.setting)
        m.body_pos[self.pedestal] = [*self.xy, self.height - PEDESTAL_HALF[2]]
        d.qpos[self.qadr: self.qadr + 7] = [*self.xy, self.height + COB_HALF, 1, 0, 0, 0]
        self.mass = rng.uniform(*MASS_RANGE)
        m.body_mass[self.body] = self.mass
        m.body_inertia[self.body] = _inertia(self.mass)
        m.geom_friction[self.geom, 0] = rng.uniform(0.8, 1.2)
        self.held_since: float | None = None
        self.hold_ref: np.ndarray | None = None  # cob position in the hand frame when the hold began

    # ---- state ---------------------------------------------------------------------------------
    def base_lift(self, sim) -> float:
        """Height of the cob's base above the pedestal top (m), tilt ignored."""
        return float(sim.data.xpos[self.body][2] - COB_HALF - self.height)

    def tilt(self, sim) -> float:
        return float(np.arccos(np.clip(sim.data.xmat[self.body][8], -1, 1)))

    def in_hand(self, sim) -> np.ndarray:
        d = sim.data
        hand = sim.ik.hand_body
        return d.xmat[hand].reshape(3, 3).T @ (d.xpos[self.body] - d.xpos[hand])

    def touching(self, sim) -> set[int]:
        """Geoms of the hand that touch the cob."""
        d = sim.data
        n = d.ncon
        g1, g2 = d.contact.geom1[:n], d.contact.geom2[:n]
        other = np.where(g1 == self.geom, g2, np.where(g2 == self.geom, g1, -1))
        return set(other[(other >= 0)][self.hand_geom[other[other >= 0]]].tolist())

    def pinched(self, sim, touching: set[int] | None = None) -> bool:
        """Thumb pad and index or middle pad on the cob."""
        t = self.touching(sim) if touching is None else touching
        return self.pads["thumb"] in t and (self.pads["index"] in t or self.pads["middle"] in t)

    # ---- rubric --------------------------------------------------------------------------------
    def evaluate(self, sim):
        touch = self.touching(sim)
        lifted = self.base_lift(sim) >= LIFT and len(touch) > 0
        stable = lifted and self.pinched(sim, touch) and self.tilt(sim) <= MAX_TILT
        if stable and self.held_since is not None and np.linalg.norm(self.in_hand(sim) - self.hold_ref) > SLIP:
            stable_hold = False  # slipped in the hand: the hold starts again from here
        else:
            stable_hold = stable
        if not stable_hold:
            self.held_since, self.hold_ref = None, None
        if stable and self.held_since is None:
            self.held_since, self.hold_ref = sim.time, self.in_hand(sim)
        held = self.held_since is not None and sim.time - self.held_since >= HOLD_S - 1e-9
        r = self.status.rubric
        credit = 0.4 * (lifted or r.get("lifted", False)) + 0.3 * (stable or r.get("stable_grasp", False)) + 0.3 * held
        return self.award(credit, success=held, lifted=lifted, stable_grasp=stable, held=held)

    # ---- expert --------------------------------------------------------------------------------
    def expert(self, sim, blind=None):
        d = sim.data
        rot = hand_down()
        cob = d.xpos[self.body].copy()
        axis = d.xmat[self.body].reshape(3, 3)[:, 2]
        top = cob + COB_HALF * axis
        grasp = cob + (COB_HALF - PINCH_DEPTH) * axis  # on the cob's axis, however it leans
        palm = d.site_xpos[sim.palm_site]
        pinch = palm + d.xmat[sim.ik.hand_body].reshape(3, 3) @ PINCH_LOCAL

        def go(target, hand):
            return reach(sim, sim.palm_site, target - rot @ PINCH_LOCAL, hand, rot)

        tilt = self.tilt(sim)
        if tilt > 0.6:  # knocked over (off its holder): stand clear
            return go(step_toward(pinch, np.array([pinch[0], pinch[1], top[2] + 0.12]), 0.01), OPEN_PINCH)
        lateral = np.linalg.norm((pinch - grasp)[:2])
        if self.pinched(sim) and lateral < 0.02:
            if tilt > MAX_TILT:
                # Held askew: set it back down in its holder and let go, to pinch it again upright.
                if self.base_lift(sim) > 0.004:
                    return go(step_toward(pinch, pinch - [0, 0, self.base_lift(sim)], 0.004), self.squeeze(sim))
                return go(pinch, OPEN_PINCH)
            # Pinched: lift until the cob's base is LIFT_TARGET above the pedestal, however far it slipped.
            goal = pinch + np.array([0.0, 0.0, LIFT_TARGET - self.base_lift(sim)])
            return go(step_toward(pinch, goal, 0.004), self.squeeze(sim))
        settling = np.linalg.norm(d.qvel[self.dof: self.dof + 6]) > 0.05
        if tilt > MAX_TILT - 0.05 and settling:  # still settling after a release: wait just above it, open
            return go(step_toward(pinch, grasp + [0, 0, 0.03], 0.006), OPEN_PINCH)
        hand_open = np.abs(sim.proprio[6:] - OPEN_PINCH).max() < 0.3
        near = np.linalg.norm(pinch - grasp)
        if near < 0.006 or (near < 0.015 and not hand_open and tilt < MAX_TILT):
            # At the cob, or it just slipped from the half-closed pinch: close on it where it is.
            return go(step_toward(pinch, grasp, 0.006), self.squeeze(sim))
        cruise = top[2] + 0.05
        if hand_open and lateral < 0.006 and pinch[2] < cruise + 0.01:
            return go(step_toward(pinch, grasp, 0.006), OPEN_PINCH)  # straight down onto the cob
        if pinch[2] < top[2] + 0.03 and lateral > 0.015:
            return go(step_toward(pinch, np.array([pinch[0], pinch[1], cruise]), 0.012), OPEN_PINCH)
        return go(step_toward(pinch, np.array([grasp[0], grasp[1], cruise]), 0.012), OPEN_PINCH)

    @staticmethod
    def squeeze(sim) -> np.ndarray:
        """Close the pinch at most ``SQUEEZE`` rad past the fingers' current angles: once they
        touch the cob the servos then press with a bounded torque (kp * SQUEEZE)."""
        return np.minimum(CLOSE_PINCH, np.maximum(sim.proprio[6:] + SQUEEZE, OPEN_PINCH))


def _inertia(mass: float) -> np.ndarray:
    """Diagonal inertia (kg m^2) of the cob: a solid cylinder's transverse moment, and the axial
    moment raised to ``AXIAL_INERTIA_RATIO`` of it (see above)."""
    transverse = mass * (3 * COB_RADIUS**2 + (2 * COB_HALF) ** 2) / 12
    return np.array([transverse, transverse, AXIAL_INERTIA_RATIO * transverse])


def _position(rng: np.random.Generator, setting: str) -> np.ndarray:
    """The pedestal's (x, y): in the training region, or (``position``) in the ring around it."""
    if setting == "standard":
        return np.array([rng.uniform(*TRAIN_X), rng.uniform(*TRAIN_Y)])
    while True:
        p = np.array([rng.uniform(*TEST_X), rng.uniform(*TEST_Y)])
        in_x = TRAIN_X[0] - MARGIN <= p[0] <= TRAIN_X[1] + MARGIN
        in_y = TRAIN_Y[0] - MARGIN <= p[1] <= TRAIN_Y[1] + MARGIN
        if not (in_x and in_y):
            return p
