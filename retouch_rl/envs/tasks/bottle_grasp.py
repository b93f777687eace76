"""Bottle Grasp: lift a transparent bottle of unknown mass and hold it [SPEC 7].

Rubric: 0.5 once the bottle is lifted >= 15 cm; +0.5 once it has stayed lifted for 3 s in a row
(the episode then ends).

Randomized per episode (seeded): position, mass (0.15 / 0.3 / 0.5 kg; all bottles look the same,
rendered transparent), friction. Setting ``pull``: after 1 s of stable lift a downward force on the
bottle grows at 30 N/s until the bottle is dislodged (it slips 1.5 cm in the hand or falls below
the lift height) or reaches 150 N; then it stops and the episode goes on. The hold credit then
counts only once the pull is over, so the policy must recover the lift.

Expert: a side power grasp. Open hand, fingers horizontal and the finger row vertical, the palm
comes to the bottle sideways, the four fingers wrap it against the palm and its heel; then it
lifts to 20 cm above the table and holds. Each step it re-reads the bottle's pose: a bottle that
slipped in the hand is lifted higher, one that left the hand is grasped again.
"""
from __future__ import annotations

import mujoco
import numpy as np

from retouch_rl.envs.expert_utils import OPEN, hand_posture, hand_side, reach, rotate_toward, step_toward
from retouch_rl.envs.spec_utils import WORLD_CONAFFINITY, WORLD_CONTYPE, set_contact
from retouch_rl.envs.task import Task, register_task

RADIUS, HALF_HEIGHT = 0.03, 0.07
MASSES = (0.15, 0.3, 0.5)  # kg
X_RANGE, Y_RANGE = (0.48, 0.58), (-0.10, 0.08)
LIFT = 0.15  # m, the rubric's lift height
HOLD_S = 3.0
GRASP_Z = 0.102  # m above the bottle base, where the grasp centre meets the bottle (thumb just above the top)
LIFT_TARGET = 0.20  # m, the expert lifts the bottle's base this high
PULL_AFTER_S, PULL_RATE, PULL_MAX, SLIP = 1.0, 30.0, 150.0, 0.015
CLOSE = hand_posture(index_mcp=1.5, index_pip=1.5, middle_mcp=1.5,
                     middle_pip=1.5, ring_mcp=1.5, ring_pip=1.5, little_mcp=1.5, little_pip=1.5)
APPROACH_Y = -0.07  # m: the pre-grasp stands off the bottle on the -y side (the palm faces +y)
HOVER = np.array([0.45, -0.2, 0.3])  # where the grasp centre waits if the bottle was knocked over


@register_task
class BottleGrasp(Task):
    name = "BottleGrasp"
    instruction = "pick up the bottle and hold it"
    settings = ("standard", "pull")
    timeout_s = 60.0

    def build(self, spec, cfg):
        body = spec.worldbody.add_body(name="bottle", pos=[0.55, 0.0, HALF_HEIGHT])
        body.add_freejoint(name="bottle")
        g = body.add_geom(name="bottle", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[RADIUS, HALF_HEIGHT, 0],
                          rgba=[0.75, 0.88, 0.95, 0.25], mass=0.3)
        set_contact(g, cfg, contype=WORLD_CONTYPE, conaffinity=WORLD_CONAFFINITY | 2 | 4, condim=4)
        body.add_geom(name="bottle_cap", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[RADIUS * 0.5, 0.004, 0],
                      pos=[0, 0, HALF_HEIGHT + 0.002], rgba=[0.7, 0.75, 0.8, 0.3], contype=0,
                      conaffinity=0, mass=0.0)

    def bind(self, sim):
        m = sim.model
        self.body = sim.body_id("bottle")
        self.geom = sim.geom_id("bottle")
        self.qadr = int(m.jnt_qposadr[sim.joint_id("bottle")])
        hand_bodies = [b for b in range(m.nbody) if m.body_rootid[b] == m.body("arm_base").id]
        self.hand_geom = np.isin(m.geom_bodyid, [b for b in hand_bodies if b >= m.body("hand").id])

    def reset(self, sim, rng):
        super().reset(sim, rng)
        m, d = sim.model, sim.data
        x, y = rng.uniform(*X_RANGE), rng.uniform(*Y_RANGE)
        d.qpos[self.qadr: self.qadr + 7] = [x, y, HALF_HEIGHT, 1, 0, 0, 0]
        self.mass = float(rng.choice(MASSES))
        m.body_mass[self.body] = self.mass
        m.geom_friction[self.geom, 0] = rng.uniform(0.7, 1.1)
        self.lifted_since: float | None = None  # sim time the current lift began
        self.held_since: float | None = None  # sim time the current creditable hold began
        self.pull_force = 0.0
        self.pull_state = "off" if self.setting == "pull" else "none"  # off -> on -> done
        self.pull_ref: np.ndarray | None = None  # bottle position in the hand frame when the pull began
        d.xfrc_applied[self.body] = 0.0
        self.phase = "fly"  # the expert's last phase (fly/rise/descend/beside/approach/close/lift/fallen)

    # ---- state ---------------------------------------------------------------------------------
    def base_height(self, sim) -> float:
        """Height of the bottle's base above the table (m), tilt ignored."""
        return float(sim.data.xpos[self.body][2] - HALF_HEIGHT)

    def in_hand(self, sim) -> np.ndarray:
        """Bottle centre in the hand frame."""
        d = sim.data
        r = d.xmat[sim.ik.hand_body].reshape(3, 3)
        return r.T @ (d.xpos[self.body] - d.xpos[sim.ik.hand_body])

    def hand_contacts(self, sim) -> int:
        """Number of distinct hand bodies touching the bottle."""
        d = sim.data
        n = d.ncon
        g1, g2 = d.contact.geom1[:n], d.contact.geom2[:n]
        other = np.where(g1 == self.geom, g2, np.where(g2 == self.geom, g1, -1))
        other = other[other >= 0]
        other = other[self.hand_geom[other]]
        return len(set(sim.model.geom_bodyid[other].tolist()))

    def tilt(self, sim) -> float:
        return float(np.arccos(np.clip(sim.data.xmat[self.body][8], -1, 1)))

    # ---- disturbance ---------------------------------------------------------------------------
    def before_step(self, sim):
        if self.pull_state == "off" and self.lifted_since is not None and sim.time - self.lifted_since >= PULL_AFTER_S:
            self.pull_state, self.pull_ref = "on", self.in_hand(sim)
        if self.pull_state == "on":
            slip = np.linalg.norm(self.in_hand(sim) - self.pull_ref)
            if slip >= SLIP or self.base_height(sim) < LIFT or self.pull_force >= PULL_MAX:
                self.pull_state, self.pull_force = "done", 0.0
            else:
                self.pull_force += PULL_RATE * sim.cfg.control_dt
        sim.data.xfrc_applied[self.body, 2] = -self.pull_force

    # ---- rubric --------------------------------------------------------------------------------
    def evaluate(self, sim):
        t = sim.time
        lifted = self.base_height(sim) >= LIFT and self.hand_contacts(sim) >= 1
        self.lifted_since = (self.lifted_since if self.lifted_since is not None else t) if lifted else None
        creditable = lifted and self.pull_state in ("none", "done")
        self.held_since = (self.held_since if self.held_since is not None else t) if creditable else None
        held = self.held_since is not None and t - self.held_since >= HOLD_S - 1e-9
        credit = 0.5 * (lifted or self.status.rubric.get("lifted", False)) + 0.5 * held
        return self.award(credit, success=held, lifted=lifted, held=held)

    # ---- expert --------------------------------------------------------------------------------
    def expert(self, sim, blind=None):
        d = sim.data
        bottle = d.xpos[self.body].copy()
        site = sim.grasp_site
        g = d.site_xpos[site].copy()
        hand_now = d.xmat[sim.ik.hand_body].reshape(3, 3)
        rot = rotate_toward(hand_now, hand_side(), 0.08)
        aligned = np.abs(hand_now - hand_side()).max() < 0.1
        grasp = np.array([bottle[0], bottle[1], bottle[2] - HALF_HEIGHT + GRASP_Z])
        pre = grasp + np.array([0.0, APPROACH_Y, 0.0])
        safe = np.array([pre[0], pre[1], bottle[2] + HALF_HEIGHT + 0.12])
        if self.tilt(sim) > 0.6:
            self.phase = "fallen"
            return reach(sim, site, step_toward(g, HOVER, 0.01), OPEN, rot)  # knocked over: stand clear
        rel = self.in_hand(sim)
        near = np.linalg.norm(g - grasp) < 0.015 or (abs(rel[0] - 0.042) < 0.02 and abs(rel[1]) < 0.05)
        if self.hand_contacts(sim) >= 3 and near:
            # Gripped: lift until the bottle's base is at LIFT_TARGET, however far it slipped.
            self.phase = "lift"
            goal = g + np.array([0.0, 0.0, LIFT_TARGET - self.base_height(sim)])
            return reach(sim, site, step_toward(g, goal, 0.004), CLOSE, rot)
        if np.linalg.norm(g - grasp) < 0.006 or (self.hand_contacts(sim) >= 1 and np.linalg.norm(g - grasp) < 0.015):
            self.phase = "close"
            return reach(sim, site, step_toward(g, grasp, 0.003), CLOSE, rot)  # at the bottle: close
        ready = np.abs(hand_now - hand_side()).max() < 0.2 and np.abs(sim.proprio[6:] - OPEN).max() < 0.5
        side = g[1] - bottle[1]  # < 0: on the palm's side of the bottle, where the approach is free
        off_line = max(abs(g[0] - grasp[0]), abs(g[2] - grasp[2]))
        if ready and side < -0.005 and off_line < 0.03:
            # In the approach corridor: line up in x and z, then slide the palm onto the bottle.
            self.phase = "approach"
            goal = grasp if off_line < 0.012 else np.array([grasp[0], g[1], grasp[2]])
            return reach(sim, site, step_toward(g, goal, 0.004), OPEN, rot)
        if ready and side < -0.03 and np.linalg.norm((g - pre)[[0, 2]]) < 0.1:
            self.phase = "beside"
            return reach(sim, site, step_toward(g, pre, 0.01), OPEN, rot)  # beside it: to the pre-grasp
        if ready and _near_segment(g, safe, pre, 0.02):
            self.phase = "descend"
            return reach(sim, site, step_toward(g, pre, 0.01), OPEN, rot)  # descend to the pre-grasp
        # Anywhere else: rise clear of the bottle first, then fly to above the pre-grasp point.
        low = g[2] < safe[2] - 0.02 and np.linalg.norm((g - bottle)[:2]) < 0.15
        self.phase = "rise" if low else "fly"
        goal = np.array([g[0], g[1], safe[2]]) if low else safe
        return reach(sim, site, step_toward(g, goal, 0.012), OPEN, rot)


def _near_segment(p: np.ndarray, a: np.ndarray, b: np.ndarray, tol: float) -> bool:
    """Whether point ``p`` lies within ``tol`` of the segment ``a``-``b``."""
    ab = b - a
    t = np.clip((p - a) @ ab / max(ab @ ab, 1e-12), 0.0, 1.0)
    return float(np.linalg.norm(p - (a + t * ab))) < tol
