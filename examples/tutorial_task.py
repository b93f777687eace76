"""GentlePress: a task defined outside the package (the tutorial of ``docs/envs.md``).

Press a rigid pad on the table with the index fingertip and hold a gentle force: 1.5 to 3.5 N for
0.2 s. Only touch tells the force, so the expert ramps its press while reading the index pad
(``sim.pad_forces()``) and holds once the force is in the window. Pressing over 8 N fails.

Rubric: 0.5 once the fingertip touches the pad, 1.0 (success) once the force has stayed in the
window for ``hold_time``.

Register it with ``retouch-rl collect task_modules=[examples/tutorial_task.py] task=GentlePress``,
or import this file before ``make_env("GentlePress")``. Run as a script, it checks its expert.
"""
from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from retouch_rl.envs.expert_utils import POINT, hand_and_pad, hand_palm_down, reach, rotate_toward, step_toward
from retouch_rl.envs.params import Param, draw
from retouch_rl.envs.spec_utils import WORLD_CONAFFINITY, WORLD_CONTYPE, set_contact
from retouch_rl.envs.tactile import PAD_RADIUS
from retouch_rl.envs.task import Task, register_task

# The pressing pose and finger gain of the built-in ButtonPress expert: the same hand, the same press.
from retouch_rl.envs.tasks.button_press import HOVER, INDEX, INDEX_MCP, PITCH, PRESS_GAIN, TURN

PAD_HALF = (0.03, 0.03, 0.02)  # m, the pad block's half sizes
TOUCH = 0.3  # N on the index pad that counts as touching
RAMP = 0.25  # N per control step of the press ramp
LIFT = 0.012  # m per control step, the largest move of the fingertip


@dataclass
class _Press:
    """Touch memory of one press: the MCP lead the ramp has reached (cleared off the pad)."""

    lead: float = 0.0
    asked: float | None = None  # sim time of the last answer, so a second query answers the same


@register_task
class GentlePress(Task):
    name = "GentlePress"
    instruction = "press the pad gently"
    settings = ("standard",)
    timeout_s = 8.0
    params = {
        "standard": {
            "x": Param((0.52, 0.58), "pad centre, distance from the robot base, m (seen)", minimum=0.3),
            "y": Param((-0.05, 0.05), "pad centre, sideways, m (seen)"),
            "low": Param(1.5, "least force of the window, N", minimum=0.1),
            "high": Param(3.5, "largest force of the window, N", minimum=0.2),
            "crush": Param(8.0, "force that fails the task, N", minimum=0.5),
            "hold_time": Param(0.2, "time the force must stay in the window, s", minimum=0.0),
        },
    }

    def build(self, spec, cfg):
        body = spec.worldbody.add_body(name="gentle_pad", pos=[0.55, 0.0, PAD_HALF[2]])
        geom = body.add_geom(name="gentle_pad", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(PAD_HALF),
                             rgba=[0.2, 0.55, 0.3, 1])
        set_contact(geom, cfg, contype=WORLD_CONTYPE, conaffinity=WORLD_CONAFFINITY | 2 | 4, condim=4)

    def bind(self, sim):
        self.body, self.geom = sim.body_id("gentle_pad"), sim.geom_id("gentle_pad")
        self.pad_site = sim.site_id("index_pad_frame")
        self.hand_geoms, self.pad_local = hand_and_pad(sim, self.pad_site)  # the point the expert steers

    def reset(self, sim, rng):
        super().reset(sim, rng)
        sim.model.body_pos[self.body] = [draw(rng, self.p.x), draw(rng, self.p.y), PAD_HALF[2]]
        self.held = 0.0  # s the force has been in the window
        self.press = _Press()

    def evaluate(self, sim):
        force = sim.contact_force(self.hand_geoms, self.geom)
        in_window = self.p.low <= force <= self.p.high
        self.held = self.held + sim.cfg.control_dt if in_window else 0.0
        done = self.held >= self.p.hold_time - 1e-9
        crushed = force > self.p.crush
        credit = 1.0 if done else (0.5 if force > TOUCH else 0.0)
        return self.award(credit, success=done and not crushed,
                          failure=f"pressed {force:.1f} N, over {self.p.crush:.1f} N" if crushed else None,
                          touched=force > TOUCH, held=done)

    def expert(self, sim, blind=None):
        d = sim.data
        r, p = d.xmat[sim.ik.hand_body].reshape(3, 3), d.xpos[sim.ik.hand_body]
        rot = rotate_toward(r, hand_palm_down(PITCH), TURN)
        pad = p + r @ self.pad_local
        top = d.xpos[self.body] + np.array([0.0, 0.0, PAD_HALF[2]])
        station = top + np.array([0.0, 0.0, PAD_RADIUS + HOVER])
        target = np.array([station[0], station[1], max(station[2], pad[2] - LIFT)])
        if np.linalg.norm(pad - station) > 0.003:  # fly in: over the pad first, then down onto it
            self.press = _Press()
            if np.linalg.norm((pad - station)[:2]) > 0.003:
                target = np.array([station[0], station[1], max(pad[2], station[2] + 0.01)])
            action = reach(sim, self.pad_site, step_toward(pad, target, LIFT), POINT, rot)
            return action
        action = reach(sim, self.pad_site, station, POINT, rot)
        action[INDEX_MCP] = sim.proprio[INDEX_MCP] + self._lead(sim, blind)
        return action

    def _lead(self, sim, blind) -> float:
        """The index MCP lead (rad): ramp while the felt force is under the window's middle, then hold."""
        if self.press.asked == sim.time:
            return self.press.lead
        goal = 0.5 * (self.p.low + self.p.high) if blind is None else blind
        felt = goal if blind is not None else float(sim.pad_forces()[INDEX, 2])
        if blind is not None or felt < goal:
            self.press.lead = min(self.press.lead + RAMP / PRESS_GAIN, goal / PRESS_GAIN)
        self.press.asked = sim.time
        return self.press.lead


if __name__ == "__main__":  # check the expert before collecting: each seeded episode a success
    from retouch_rl.envs import expert_policy, make_env

    env = make_env("GentlePress", render=False, expert_labels=True)
    for seed in range(3):
        env.set_seed(seed)
        td = env.rollout(400, expert_policy(), break_when_any_done=True)
        print(f"seed {seed}: score {float(td['next', 'score'][-1]):.2f} after {td.shape[-1]} steps")
