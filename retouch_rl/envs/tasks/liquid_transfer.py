"""Liquid Transfer: take a dropper, aspirate from the source vial, dispense into the beaker [SPEC 7].

Rubric: 0.3 once the dropper is grasped (held by the hand, lifted off its holder); +0.3 once it
has aspirated (held volume >= half its capacity); +0.4 once >= half a capacity has been dispensed
into the beaker (the episode then ends). Timeout 120 s.

Liquid is state, not fluid [SPEC 10]: the dropper holds ``volume`` (ml). The bulb is squeezed when
the fingertip pads' total normal force on it passes the bulb's threshold (its randomized
stiffness: exactly what the taxels feel). Each control step, a squeezed bulb aspirates at
``RATE`` while the tip is below the source's liquid surface, dispenses into the beaker while the
tip is inside or just above the beaker's opening, and spills anywhere else.

Physics: the bulb is rubber, with a softer contact (``BULB_SOLREF``) than the rigid objects; the
dropper is hollow (``HOLLOW_INERTIA``). Both keep a hard squeeze on this light body stable.

Randomized per episode (seeded): holder, source and beaker positions, liquid level, dropper mass,
bulb friction and squeeze threshold (32-48 N on the pads; the images do not show it). The beaker
is transparent.
Setting ``lighting``: the two scene lights and the headlight change colour, brightness and
direction during the episode (random phases and frequencies per episode).

Expert: a side power grasp of the bulb (as for a bottle), holding it with a light grip (finger
targets a little past the measured fingers) and squeezing with the fingers fully closed. Each
step it reads the dropper, tip and volumes: not held -> grasp it where it stands; held and not
full -> carry the tip over the source at a cruise height, lower it below the surface, squeeze;
full -> release the squeeze, carry the tip over the beaker, lower it into the opening, squeeze.
"""
from __future__ import annotations

import mujoco
import numpy as np

from retouch_rl.envs.expert_utils import OPEN, hand_posture, hand_side, reach, rotate_toward, step_toward
from retouch_rl.envs.spec_utils import WORLD_CONAFFINITY, WORLD_CONTYPE, set_contact
from retouch_rl.envs.task import Task, register_task

# Dropper (m): a rubber bulb (grasped like a bottle) over a glass tube.
BULB_R, BULB_HALF = 0.03, 0.035
TUBE_R, TUBE_HALF = 0.006, 0.05
TIP_BELOW = BULB_HALF + 2 * TUBE_HALF  # tip below the bulb centre
BULB_SOLREF = 0.01  # s, contact time constant of the rubber bulb
CAPACITY = 1.0  # ml
RATE = 2.5  # ml/s through a squeezed bulb
SQUEEZE_RANGE = (32.0, 48.0)  # N on the pads, bulb threshold
MASS_RANGE = (0.03, 0.08)  # kg
HOLLOW_INERTIA = 2.0  # inertia / that of a solid of the same shape and mass
# Holder: a post with a square well that keeps the dropper upright, bulb resting on its top.
HOLDER_HALF, HOLDER_TOP, WELL_HALF = 0.015, 0.105, 0.009
# Vessels: octagonal glass walls on a base disc.
SOURCE_R, SOURCE_H = 0.035, 0.06  # inner radius, rim height
BEAKER_R, BEAKER_H = 0.04, 0.07
WALL, BASE = 0.004, 0.004
LEVEL_RANGE = (0.02, 0.04)  # m, source liquid surface above the table
HOLDER_XY = ((0.50, 0.56), (-0.17, -0.13))
SOURCE_XY = ((0.52, 0.58), (-0.02, 0.02))
BEAKER_XY = ((0.52, 0.58), (0.13, 0.17))
ABOVE_TARGET = 0.05  # m: a tip up to this far above the beaker's rim still dispenses into it
LIFTED = 0.02  # m above its rest pose: the dropper has been taken

GRASP_UP = 0.002  # m: the grasp centre sits this far above the bulb centre
GRASP_DEPTH = 0.042  # m: the grasp centre lies this far in front of the hand's axis (palmar)
CLOSE = hand_posture(index_mcp=1.5, index_pip=1.5, middle_mcp=1.5, middle_pip=1.5,
                     ring_mcp=1.5, ring_pip=1.5, little_mcp=1.5, little_pip=1.5)
LIGHT_GRIP = 0.06  # rad: a holding grip commands the fingers this far past where they are
APPROACH_Y = -0.07  # m: the pre-grasp stands off the bulb on the -y side (the palm faces +y)
HOVER_LOW, HOVER_HIGH = (0.35, -0.3), (0.75, 0.3)  # xy box where the hand waits by a fallen dropper
CRUISE = 0.06  # m: the tip travels this high above the taller vessel's rim


@register_task
class LiquidTransfer(Task):
    name = "LiquidTransfer"
    instruction = "use the dropper to transfer liquid into the beaker"
    settings = ("standard", "lighting")
    timeout_s = 120.0

    # ---- model ---------------------------------------------------------------------------------
    def build(self, spec, cfg):
        # The implicit integrator keeps the Coriolis terms' derivatives, which implicitfast drops:
        # a light dropper spinning after a knock can diverge under implicitfast.
        spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICIT
        world = spec.worldbody
        drop = world.add_body(name="dropper", pos=[0.53, -0.15, HOLDER_TOP + BULB_HALF])
        drop.add_freejoint(name="dropper")
        bulb = drop.add_geom(name="dropper_bulb", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[BULB_R, BULB_HALF, 0],
                             rgba=[0.75, 0.2, 0.15, 1], mass=0.04)
        set_contact(bulb, cfg, contype=WORLD_CONTYPE, conaffinity=WORLD_CONAFFINITY | 2 | 4, condim=4)
        bulb.solref = [BULB_SOLREF, 1.0]  # rubber: softer than the rigid objects (and stable on a light body)
        # A capsule (rounded glass tip): smooth, analytic contacts with the vessel and holder walls.
        tube = drop.add_geom(name="dropper_tube", type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                             size=[TUBE_R, TUBE_HALF - TUBE_R, 0], pos=[0, 0, -BULB_HALF - TUBE_HALF],
                             rgba=[0.8, 0.9, 0.95, 0.4], mass=0.005)
        set_contact(tube, cfg, contype=WORLD_CONTYPE, conaffinity=WORLD_CONAFFINITY | 2 | 4, condim=4)
        drop.add_site(name="dropper_tip", pos=[0, 0, -TIP_BELOW], size=[0.002, 0, 0], group=5)
        self._add_holder(world, cfg)
        _add_vessel(world, cfg, "source", SOURCE_R, SOURCE_H, [0.8, 0.85, 0.9, 0.35])
        _add_vessel(world, cfg, "beaker", BEAKER_R, BEAKER_H, [0.75, 0.88, 0.95, 0.2])
        liquid = world.add_body(name="source_liquid", pos=[0.55, 0.0, 0.0])
        liquid.add_geom(name="source_liquid", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                        size=[SOURCE_R - 0.002, LEVEL_RANGE[1] / 2, 0], rgba=[0.2, 0.45, 0.9, 0.35],
                        contype=0, conaffinity=0, mass=0.0)
        # Dynamic-lighting lamps (constant in the standard setting).
        world.add_light(name="lamp_left", pos=[0.3, 0.6, 1.0], dir=[0.3, -0.6, -1.0], castshadow=False,
                        diffuse=[0.3, 0.3, 0.3])
        world.add_light(name="lamp_right", pos=[0.9, -0.6, 1.0], dir=[-0.4, 0.6, -1.0], castshadow=False,
                        diffuse=[0.3, 0.3, 0.3])

    @staticmethod
    def _add_holder(world, cfg):
        body = world.add_body(name="holder", pos=[0.53, -0.15, 0.0])
        t = (HOLDER_HALF - WELL_HALF) / 2
        for k, (dx, dy, hx, hy) in enumerate([
            (HOLDER_HALF - t, 0, t, HOLDER_HALF), (-HOLDER_HALF + t, 0, t, HOLDER_HALF),
            (0, HOLDER_HALF - t, WELL_HALF, t), (0, -HOLDER_HALF + t, WELL_HALF, t),
        ]):
            g = body.add_geom(name=f"holder_{k}", type=mujoco.mjtGeom.mjGEOM_BOX, size=[hx, hy, HOLDER_TOP / 2],
                              pos=[dx, dy, HOLDER_TOP / 2], rgba=[0.35, 0.3, 0.28, 1])
            set_contact(g, cfg, contype=WORLD_CONTYPE, conaffinity=WORLD_CONAFFINITY | 2 | 4, condim=3)

    def bind(self, sim):
        m = sim.model
        self.body = sim.body_id("dropper")
        self.bulb = sim.geom_id("dropper_bulb")
        self.qadr = int(m.jnt_qposadr[sim.joint_id("dropper")])
        self.tip = sim.site_id("dropper_tip")
        # A hollow bulb and tube: thin-walled, about twice the inertia of the solid the geoms imply.
        self.inertia_per_kg = HOLLOW_INERTIA * m.body_inertia[self.body] / m.body_mass[self.body]
        self.holder = sim.body_id("holder")
        self.source = sim.body_id("source")
        self.beaker = sim.body_id("beaker")
        self.liquid = sim.body_id("source_liquid")
        hand_root = m.body("hand").id
        robot = [b for b in range(m.nbody) if m.body_rootid[b] == m.body("arm_base").id and b >= hand_root]
        self.hand_geom = np.isin(m.geom_bodyid, robot)
        self.pad_geom = np.zeros(m.ngeom, dtype=bool)
        self.pad_geom[[p.geom for p in sim.reader.pads]] = True
        self.lamps = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_LIGHT, n) for n in ("top", "lamp_left", "lamp_right")]
        self.light_nominal = (m.light_diffuse[self.lamps].copy(), m.light_dir[self.lamps].copy(),
                              m.vis.headlight.diffuse.copy(), m.vis.headlight.ambient.copy())
        self._force6 = np.zeros(6)

    def reset(self, sim, rng):
        super().reset(sim, rng)
        m, d = sim.model, sim.data
        hx, hy = rng.uniform(*HOLDER_XY[0]), rng.uniform(*HOLDER_XY[1])
        m.body_pos[self.holder] = [hx, hy, 0.0]
        self.rest_z = HOLDER_TOP + BULB_HALF
        d.qpos[self.qadr: self.qadr + 7] = [hx, hy, self.rest_z, 1, 0, 0, 0]
        sx, sy = rng.uniform(*SOURCE_XY[0]), rng.uniform(*SOURCE_XY[1])
        m.body_pos[self.source] = [sx, sy, 0.0]
        self.level = float(rng.uniform(*LEVEL_RANGE))
        # The liquid column is a fixed-size cylinder sunk into the table to show this level.
        m.body_pos[self.liquid] = [sx, sy, self.level - LEVEL_RANGE[1] / 2]
        m.body_pos[self.beaker] = [rng.uniform(*BEAKER_XY[0]), rng.uniform(*BEAKER_XY[1]), 0.0]
        mass = rng.uniform(*MASS_RANGE)
        m.body_mass[self.body] = mass
        m.body_inertia[self.body] = self.inertia_per_kg * mass  # keep the rigid body consistent
        m.geom_friction[self.bulb, 0] = rng.uniform(0.8, 1.2)
        self.squeeze_n = float(rng.uniform(*SQUEEZE_RANGE))
        self.volume = 0.0  # ml in the dropper
        self.dispensed = 0.0  # ml in the beaker
        self.spilled = 0.0
        diffuse, direction, head_d, head_a = self.light_nominal
        m.light_diffuse[self.lamps] = diffuse
        m.light_dir[self.lamps] = direction
        m.vis.headlight.diffuse[:] = head_d
        m.vis.headlight.ambient[:] = head_a
        # Lighting setting: per-lamp frequency (0.1-0.5 Hz), phase and colour swing.
        self.light_freq = rng.uniform(0.1, 0.5, size=4)
        self.light_phase = rng.uniform(0, 2 * np.pi, size=4)
        self.light_tint = rng.uniform(0.5, 1.0, size=(4, 3))

    # ---- state ---------------------------------------------------------------------------------
    def tip_pos(self, sim) -> np.ndarray:
        return sim.data.site_xpos[self.tip].copy()

    def grip_force(self, sim) -> float:
        """Squeeze on the bulb: the total normal force (N) of the fingertip pads on it, which is
        what the taxels feel (the links and palm add a wedging reaction, not a squeeze)."""
        d = sim.data
        total = 0.0
        for i in range(d.ncon):
            g1, g2 = d.contact.geom1[i], d.contact.geom2[i]
            other = g2 if g1 == self.bulb else g1 if g2 == self.bulb else -1
            if other >= 0 and self.pad_geom[other]:
                mujoco.mj_contactForce(sim.model, d, i, self._force6)
                total += abs(self._force6[0])
        return total

    def hand_contacts(self, sim) -> int:
        """Number of distinct hand bodies touching the dropper."""
        d = sim.data
        n = d.ncon
        g1, g2 = d.contact.geom1[:n], d.contact.geom2[:n]
        mine = sim.model.geom_bodyid[g1] == self.body
        other = np.where(mine, g2, np.where(sim.model.geom_bodyid[g2] == self.body, g1, -1))
        other = other[other >= 0]
        other = other[self.hand_geom[other]]
        return len(set(sim.model.geom_bodyid[other].tolist()))

    def squeezed(self, sim) -> bool:
        return self.grip_force(sim) >= self.squeeze_n

    def submerged(self, sim) -> bool:
        """The tip is inside the source vial, below the liquid surface."""
        tip, c = self.tip_pos(sim), sim.data.xpos[self.source]
        return bool(np.linalg.norm(tip[:2] - c[:2]) < SOURCE_R and tip[2] < self.level)

    def over_beaker(self, sim) -> bool:
        """The tip is inside the beaker or just above its opening."""
        tip, c = self.tip_pos(sim), sim.data.xpos[self.beaker]
        return bool(np.linalg.norm(tip[:2] - c[:2]) < BEAKER_R - 0.005 and tip[2] < BEAKER_H + ABOVE_TARGET)

    def tilt(self, sim) -> float:
        return float(np.arccos(np.clip(sim.data.xmat[self.body][8], -1, 1)))

    def grasped(self, sim) -> bool:
        lifted = sim.data.xpos[self.body][2] >= self.rest_z + LIFTED
        return bool(lifted and self.hand_contacts(sim) >= 2)

    # ---- liquid and lights, once per control step ---------------------------------------------
    def before_step(self, sim):
        if self.setting == "lighting":
            self._animate_lights(sim)
        if not self.squeezed(sim):
            return
        flow = RATE * sim.cfg.control_dt
        if self.submerged(sim):
            self.volume = min(CAPACITY, self.volume + flow)
            return
        out = min(self.volume, flow)
        self.volume -= out
        if self.over_beaker(sim):
            self.dispensed += out
        else:
            self.spilled += out

    def _animate_lights(self, sim):
        m = sim.model
        s = 0.5 + 0.5 * np.sin(2 * np.pi * self.light_freq * sim.time + self.light_phase)  # (4,) in [0, 1]
        diffuse, direction, head_d, head_a = self.light_nominal
        gain = (0.3 + 1.7 * s)[:, None] * self.light_tint  # (4, 3): dim to bright, tinted
        m.light_diffuse[self.lamps] = np.clip(diffuse * gain[:3], 0, 1)
        swing = 0.6 * np.sin(2 * np.pi * self.light_freq[:3] * 0.7 * sim.time + self.light_phase[::-1][:3])
        sway = direction.copy()
        sway[:, 0] += swing
        sway[:, 1] -= swing
        m.light_dir[self.lamps] = sway / np.linalg.norm(sway, axis=1, keepdims=True)
        m.vis.headlight.diffuse[:] = np.clip(head_d * gain[3], 0, 1)
        m.vis.headlight.ambient[:] = np.clip(head_a * (0.4 + 0.9 * s[3]), 0, 1)

    # ---- rubric --------------------------------------------------------------------------------
    def evaluate(self, sim):
        grasped = self.grasped(sim)
        aspirated = self.volume >= 0.5 * CAPACITY
        dispensed = self.dispensed >= 0.5 * CAPACITY
        r = self.status.rubric
        got = {"grasped": grasped or r.get("grasped", False), "aspirated": aspirated or r.get("aspirated", False),
               "dispensed": dispensed or r.get("dispensed", False)}
        credit = 0.3 * got["grasped"] + 0.3 * got["aspirated"] + 0.4 * got["dispensed"]
        return self.award(credit, success=got["dispensed"], grasped=grasped, aspirated=aspirated, dispensed=dispensed)

    # ---- expert --------------------------------------------------------------------------------
    def held(self, sim) -> bool:
        rel = self._in_hand(sim)
        return self.hand_contacts(sim) >= 3 and abs(rel[0] - GRASP_DEPTH) < 0.02 and abs(rel[1]) < 0.05

    def _in_hand(self, sim) -> np.ndarray:
        d = sim.data
        r = d.xmat[sim.ik.hand_body].reshape(3, 3)
        return r.T @ (d.xpos[self.body] - d.xpos[sim.ik.hand_body])

    def expert(self, sim, blind=None):
        d = sim.data
        g = d.site_xpos[sim.grasp_site].copy()
        hand_now = d.xmat[sim.ik.hand_body].reshape(3, 3)
        rot = rotate_toward(hand_now, hand_side(), 0.08)
        if self.tilt(sim) > 0.6:  # knocked over (it cannot be re-grasped upright): hover clear of it
            drop = d.xpos[self.body]
            clear = np.array([*np.clip(drop[:2] - [0.0, 0.12], HOVER_LOW, HOVER_HIGH), 0.3])  # it may roll away
            return reach(sim, sim.grasp_site, step_toward(g, clear, 0.01), OPEN, rot)
        if not self.held(sim):
            return self._grasp(sim, g, hand_now, rot)
        tip = self.tip_pos(sim)
        light = np.clip(sim.proprio[6:].astype(np.float64) + LIGHT_GRIP * (CLOSE > 0), OPEN, CLOSE)
        squeezing = self.squeezed(sim)
        if self.volume > 0.0 and self.over_beaker(sim):
            started = self.volume < CAPACITY - 1e-6 or squeezing
            if started or tip[2] < BEAKER_H + 0.02:
                return reach(sim, sim.grasp_site, g, CLOSE, rot)  # dispense: squeeze until empty
        if self.volume >= CAPACITY - 1e-6:
            if squeezing:  # full: let go of the bulb before leaving the liquid
                return reach(sim, sim.grasp_site, g, light, rot)
            vessel, goal_z = self.beaker, BEAKER_H + 0.01
        else:
            if self.submerged(sim) and tip[2] < self.level - 0.008:
                return reach(sim, sim.grasp_site, g, CLOSE, rot)  # squeeze: aspirate
            vessel, goal_z = self.source, max(0.012, self.level - 0.015)
        target = self._carry(sim, tip, d.xpos[vessel], goal_z)
        return reach(sim, sim.grasp_site, g + target - tip, light, rot)

    @staticmethod
    def _carry(sim, tip, center, goal_z) -> np.ndarray:
        """Next tip position: rise to the cruise height, travel over ``center``, descend to ``goal_z``."""
        cruise = max(SOURCE_H, BEAKER_H) + CRUISE
        lateral = np.linalg.norm((tip - center)[:2])
        if lateral > 0.006:
            if tip[2] < cruise - 0.02 and lateral > 0.015:
                goal = np.array([tip[0], tip[1], cruise])
            else:
                goal = np.array([center[0], center[1], cruise])
            return step_toward(tip, goal, 0.008)
        return step_toward(tip, np.array([center[0], center[1], goal_z]), 0.005)

    def _grasp(self, sim, g, hand_now, rot):
        """Side power grasp of the bulb where it stands (as for a bottle)."""
        bulb = sim.data.xpos[self.body].copy()
        site = sim.grasp_site
        aligned = np.abs(hand_now - hand_side()).max() < 0.1
        grasp = bulb + np.array([0.0, 0.0, GRASP_UP])
        pre = grasp + np.array([0.0, APPROACH_Y, 0.0])
        safe = np.array([pre[0], pre[1], bulb[2] + BULB_HALF + 0.12])
        if np.linalg.norm(g - grasp) < 0.006 or (self.hand_contacts(sim) >= 1 and np.linalg.norm(g - grasp) < 0.015):
            return reach(sim, site, grasp, CLOSE, rot)  # at the bulb: close the hand
        fingers_open = np.abs(sim.proprio[6:] - OPEN).max() < 0.3
        if aligned and fingers_open and _near_segment(g, pre, grasp, 0.012):
            return reach(sim, site, step_toward(g, grasp, 0.006), OPEN, rot)  # palm onto the bulb
        if aligned and fingers_open and _near_segment(g, safe, pre, 0.015):
            return reach(sim, site, step_toward(g, pre, 0.01), OPEN, rot)
        low = g[2] < safe[2] - 0.02 and np.linalg.norm((g - bulb)[:2]) < 0.15
        goal = np.array([g[0], g[1], safe[2]]) if low else safe
        return reach(sim, site, step_toward(g, goal, 0.012), OPEN, rot)


def _add_vessel(world, cfg, name: str, radius: float, height: float, rgba) -> None:
    """A static open vessel: a base disc and eight wall staves (an octagon of inner radius ``radius``)."""
    body = world.add_body(name=name, pos=[0.55, 0.0, 0.0])
    g = body.add_geom(name=f"{name}_base", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[radius + WALL, BASE / 2, 0],
                      pos=[0, 0, BASE / 2], rgba=list(rgba))
    set_contact(g, cfg, contype=WORLD_CONTYPE, conaffinity=WORLD_CONAFFINITY | 2 | 4, condim=3)
    chord = (radius + WALL) * np.tan(np.pi / 8)
    for k in range(8):
        a = k * np.pi / 4
        g = body.add_geom(name=f"{name}_wall_{k}", type=mujoco.mjtGeom.mjGEOM_BOX,
                          size=[WALL / 2, chord, height / 2],
                          pos=[(radius + WALL / 2) * np.cos(a), (radius + WALL / 2) * np.sin(a), height / 2],
                          quat=[np.cos(a / 2), 0, 0, np.sin(a / 2)], rgba=list(rgba))
        set_contact(g, cfg, contype=WORLD_CONTYPE, conaffinity=WORLD_CONAFFINITY | 2 | 4, condim=3)


def _near_segment(p: np.ndarray, a: np.ndarray, b: np.ndarray, tol: float) -> bool:
    """Whether point ``p`` lies within ``tol`` of the segment ``a``-``b``."""
    ab = b - a
    t = np.clip((p - a) @ ab / max(ab @ ab, 1e-12), 0.0, 1.0)
    return float(np.linalg.norm(p - (a + t * ab))) < tol
