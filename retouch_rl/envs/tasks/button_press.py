"""Button Press: press a spring-loaded button on a pedestal of unknown height [SPEC 7].

Rubric: 1.0 once the button is pressed (travel >= 60 %), else 0; the episode then ends.

Randomized per episode (seeded): pedestal position and height (2-10 cm), button spring stiffness
(150-400 N/m) and friction. The images show where the button is but not how stiff it is, and its
travel starts only at contact: touch tells the policy when it has made contact and pressed.

Expert: index finger out (pad facing down), fly above the button, descend on it at a bounded
speed until the button reports pressed. It reads the button's pose and travel from the state, so
it resumes correctly from any state (e.g. after being pushed off).
"""
from __future__ import annotations

import mujoco
import numpy as np

from retouch_rl.envs.expert_utils import POINT, hand_palm_down, reach, step_toward
from retouch_rl.envs.spec_utils import WORLD_CONAFFINITY, WORLD_CONTYPE, set_contact
from retouch_rl.envs.task import Task, register_task

PEDESTAL_HALF = (0.04, 0.04, 0.06)
CAP_RADIUS, CAP_HALF = 0.016, 0.006
TRAVEL = 0.012  # m, full button travel
PRESSED = 0.6  # fraction of the travel that counts as pressed
HEIGHT_RANGE = (0.02, 0.10)  # m, pedestal top above the table
X_RANGE, Y_RANGE = (0.48, 0.60), (-0.12, 0.12)
STIFFNESS_RANGE = (150.0, 400.0)  # N/m
PITCH = 0.45  # rad: hand tilt at which the straight index pad faces down


@register_task
class ButtonPress(Task):
    name = "ButtonPress"
    instruction = "press the button"
    settings = ("standard",)
    timeout_s = 60.0

    def build(self, spec, cfg):
        ped = spec.worldbody.add_body(name="pedestal", pos=[0.55, 0.0, 0.0])
        g = ped.add_geom(name="pedestal", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(PEDESTAL_HALF),
                         rgba=[0.3, 0.35, 0.5, 1])
        set_contact(g, cfg, contype=WORLD_CONTYPE, conaffinity=WORLD_CONAFFINITY | 2 | 4, condim=3)
        button = ped.add_body(name="button", pos=[0, 0, PEDESTAL_HALF[2] + CAP_HALF + 0.001])
        button.gravcomp = 1.0
        j = button.add_joint(name="button", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 0, 1],
                             range=[-TRAVEL, 0.0], stiffness=250.0, springref=0.0)
        j.damping = [1.5, 0, 0]
        cap = button.add_geom(name="button_cap", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                              size=[CAP_RADIUS, CAP_HALF, 0], rgba=[0.85, 0.15, 0.12, 1], mass=0.02)
        set_contact(cap, cfg, contype=WORLD_CONTYPE, conaffinity=WORLD_CONAFFINITY | 2 | 4, condim=4)
        spec.add_exclude(bodyname1="pedestal", bodyname2="button")  # the cap slides into its housing

    def bind(self, sim):
        m = sim.model
        self.pedestal = sim.body_id("pedestal")
        self.cap = sim.geom_id("button_cap")
        self.joint = sim.joint_id("button")
        self.qadr = int(m.jnt_qposadr[self.joint])
        self.dof = int(m.jnt_dofadr[self.joint])
        self.tip = sim.site_id("index_tip")

    def reset(self, sim, rng):
        super().reset(sim, rng)
        m = sim.model
        self.height = rng.uniform(*HEIGHT_RANGE)
        x, y = rng.uniform(*X_RANGE), rng.uniform(*Y_RANGE)
        m.body_pos[self.pedestal] = [x, y, self.height - PEDESTAL_HALF[2]]
        m.jnt_stiffness[self.joint] = rng.uniform(*STIFFNESS_RANGE)
        m.geom_friction[self.cap, 0] = rng.uniform(0.7, 1.2)

    def travel(self, sim) -> float:
        """Button travel as a fraction of the full travel, 0 (up) to 1 (bottomed out)."""
        return float(-sim.data.qpos[self.qadr] / TRAVEL)

    def evaluate(self, sim):
        pressed = self.travel(sim) >= PRESSED
        return self.award(1.0 if pressed else 0.0, success=pressed, pressed=pressed)

    def expert(self, sim, blind=None):
        d = sim.data
        top = d.geom_xpos[self.cap] + np.array([0.0, 0.0, CAP_HALF])
        tip = d.site_xpos[self.tip]  # lowest point of the index pad
        lateral = np.linalg.norm((tip - top)[:2])
        if lateral > 0.006:
            # Lift to a cruise height above the button first, then line up over it.
            cruise = top[2] + 0.05
            if tip[2] < top[2] + 0.03 and lateral > 0.02:
                goal = np.array([tip[0], tip[1], cruise])
            else:
                goal = np.array([top[0], top[1], max(cruise - 0.02, min(tip[2], cruise))])
            target = step_toward(tip, goal, 0.012)
        else:
            # Over the button: descend, then push the tip up to 1 cm below where it is. The finger
            # is compliant, so a target at the measured tip would stall against the spring.
            goal = top - np.array([0.0, 0.0, TRAVEL + 0.004])
            if tip[2] > top[2] + 0.01:
                target = step_toward(tip, goal, 0.006)
            else:
                target = np.array([top[0], top[1], max(goal[2], tip[2] - 0.01)])
            target[:2] = top[:2]
        return reach(sim, self.tip, target, POINT, hand_palm_down(PITCH))
