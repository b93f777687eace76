"""Button Press: press a latching push button on a pedestal of unknown height [SPEC 7].

Rubric: 1.0 once the button is pressed, else 0; the episode then ends. *Pressed* means latched and
let go: the button has come to rest in its latch window (``latch_travel`` of its 4 mm travel or
more), where the latch's pawl drops in and holds it, and the finger has eased off (its force on
the cap is under ``ease_force``). A lamp on the pedestal then lights, as the paper's indicator does
(the cameras see it). A force over the break limit held for ``break_time`` breaks the button: the
episode ends in failure with credit 0.

The mechanism, updated at control rate:

| part | physics |
|---|---|
| detent | the cap sits on a detent, a dry-friction hold (the slide joint's ``frictionloss``): with the return spring's preload it resists up to the hidden *actuation force*, then gives way |
| give | once the cap has moved ``GIVE`` of its travel the detent has snapped: the hold drops to ``RESIDUAL_HOLD``, only the weak return spring resists, and the felt force collapses |
| latch | a button resting (slower than ``REST_SPEED``) at ``latch_travel`` or deeper is caught by the pawl and stays down |
| break | the limit is ``break_ratio`` times the actuation force: pressing on after the give, onto the end stop, with the force a stiff button needed breaks a soft one |
| re-arm | a button that springs back to its top unlatched is held by the detent again |

Hidden (``hidden_rng``): the actuation force, 1-6 N by default, and with it the break limit. Seen
(``rng``): the pedestal's position and height (2-10 cm). Nothing that a camera sees depends on the
actuation force before the lamp lights.

Why this design (the paper's button has a spring): a spring's force grows with travel, so a press
deep enough for the stiffest spring works on every one of them. A detent with a hidden breakaway
force and a break limit close above it leaves no fixed press that works across the range: less
than the actuation force never moves the button, more than ``break_ratio`` times it breaks it. And
a button held down is not yet pressed: the latch needs the finger to let go, so the press must
stop when the button gives, which only touch tells.

How the hand presses: the arm holds the hand still, palm down at a pitch of 0.25 rad, with the
straight index finger's pad ``HOVER`` above the cap. The index MCP servo presses: its target leads
its measured angle by a *lead*, and with the finger blocked on the cap the pad force is about
``PRESS_GAIN`` times the lead. Physics choices, and why:

- The pitch is flatter than the 0.45 rad at which the straight pad faces down: flexing the MCP then
  moves the pad more nearly along the cap's normal (less shear for the force), and the contact
  still lies on the pad's taxels, 0.2 rad off its centre. At 0.25 rad the arm cannot reach 0.48 m
  out at y = 0 (elbow limit), so the pedestal range starts at 0.50 m (0.48 before), 12 cm deep
  as before.
- The cap is smooth (friction ``CAP_FRICTION`` = 0.3, set by contact priority): on a grippy cap the
  pad locked in whatever shear the press had built, and the same lead gave 30 % less force on the
  end stop than on the detent. On the smooth cap the pad slides to the shear the finger's statics
  set, and a lead gives the same force at both (within 10 %).
- The break counts a *held* overload (``break_time``, 0.1 s): execution noise knocks the pad by a
  few newtons for one control step, while a press held on the end stop lasts many steps.

Expert (full): fly above the button at cruise height, turn the hand to its pressing pose, lower
the pad to just above the cap, then ramp the press (``RAMP`` per control step) while feeling the
index pad's normal force (``sim.pad_forces()``). When the felt force falls below ``GIVE_DROP`` of
its peak the detent has given: it keeps a light touch (``LIGHT``: more than the return spring, less
than the ease-off force), which carries the button onto its stop, where the pawl catches it. A
press with no latch ``GIVE_WAIT`` after a give starts over. The press keeps a little touch memory
(the ramp's lead, the peak force, when the give was felt), cleared whenever the pad leaves the cap:
from any state the expert flies back and presses afresh, so DAgger can query it anywhere.

Expert (force-blind, ``blind`` = the press force command, N): the same approach and ramp, capped at
the fixed force (lead ``blind / PRESS_GAIN``), held for ``BLIND_HOLD``, then let go (the finger
lifts) for ``BLIND_RELEASE``, and again. It reads the pedestal's pose (``sim.data.xpos``), the
hand's pose (``xpos``/``xmat``), the joint angles (``sim.proprio``) and the clock; never touch, a
contact force, the hidden force or the button's travel. A fixed force works only on buttons whose
actuation force lies between about ``blind / break_ratio`` and ``blind``.
"""
from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from retouch_rl.envs.expert_utils import POINT, hand_and_pad, hand_palm_down, reach, rotate_toward, step_toward
from retouch_rl.envs.params import Param, draw
from retouch_rl.envs.robot import JOINTS
from retouch_rl.envs.spec_utils import WORLD_CONAFFINITY, WORLD_CONTYPE, set_contact
from retouch_rl.envs.tactile import PAD_RADIUS
from retouch_rl.envs.task import BlindSweep, Task, register_task

PEDESTAL_HALF = (0.04, 0.04, 0.06)
CAP_RADIUS, CAP_HALF = 0.016, 0.006
CAP_GAP = 0.001  # m, the cap's underside above the pedestal top at rest
TRAVEL = 0.004  # m, full button travel (to the end stop)
GIVE = 0.15  # travel fraction past which the detent has snapped
REARM = 0.05  # travel fraction under which an unlatched button is held by the detent again
REST_SPEED = 0.005  # m/s: a button slower than this rests
RESIDUAL_HOLD = 0.02  # N, dry friction of the button once its detent has snapped
SPRING = 30.0  # N/m, return spring (its preload is the ``return_force`` parameter)
BUTTON_DAMPING = 0.5  # N s/m
CAP_FRICTION = 0.3  # a smooth plastic cap: the pad slides to its natural shear instead of locking one in
LAMP_RADIUS, LAMP_HALF = 0.009, 0.0015
LAMP_XY = (0.027, -0.027)  # on the pedestal top, at the corner the hand leaves free
LAMP_OFF, LAMP_ON = (0.15, 0.2, 0.15, 1.0), (0.3, 1.0, 0.35, 1.0)

PITCH = 0.25  # rad: hand tilt; the straight index pad meets the cap 0.2 rad off its centre
TURN = 0.08  # rad per control step, the largest turn of the hand toward its pose
TURNED = 0.03  # largest rotation-matrix entry error of a hand that has turned to its pose
CRUISE = 0.05  # m above the station at which the hand flies in
INDEX_MCP = JOINTS.index("index_mcp")
INDEX = 1  # the index pad's row in ``sim.pad_forces()``
PRESS_GAIN = 40.0  # N of pad force per rad of MCP lead (the servo's 3 N m/rad), the finger blocked on the cap
HOVER = 0.0005  # m: the station, where the straight pad waits above the cap's rest top; flexion makes the touch
PRESS_LATERAL = 0.006  # m, pad-to-cap-axis offset within which the expert presses
SEAT_SPEED = 0.0025  # m per control step over the last centimetre above the station
PRESS_BAND = 0.005  # m the pad may rise above the station while pressing (the arm yields)
APPROACH_LATERAL = 0.003  # m, offset under which the expert descends onto the cap
RAMP = 0.2  # N per control step (10 N/s)
MAX_PRESS = 12.0  # N, the most the full expert's ramp presses with
GIVE_DROP = 0.6  # a fall of the felt force below this share of its peak is the give
MIN_PEAK = 0.5  # N, a peak under this is too light to have met the detent
LIGHT = 0.7  # N, the touch that carries a given button into its latch
GIVE_WAIT = 0.5  # s after a give without a latch before the expert presses again
RELEASE_LEAD = -0.1  # rad, letting go: the finger lifts off the cap
BLIND_HOLD, BLIND_RELEASE = 0.4, 0.3  # s, the force-blind expert holds its force, then lets go


@dataclass
class _Press:
    """Touch memory of one press at the cap (cleared when the pad leaves it)."""

    active: bool = False  # a press is under way
    lead: float = 0.0  # rad, the ramp's current MCP lead
    peak: float = 0.0  # N, largest index pad force felt in this press
    gave_at: float | None = None  # sim time the give was felt
    held_at: float | None = None  # sim time the force-blind ramp reached its fixed force
    asked: tuple | None = None  # (sim time, blind) of the last answer, and the answer (rad)
    answer: float = 0.0


@register_task
class ButtonPress(Task):
    name = "ButtonPress"
    instruction = "press the button"
    settings = ("standard",)
    timeout_s = 60.0
    params = {
        "standard": {
            "height": Param((0.02, 0.10), "pedestal top above the table, m (seen)", minimum=0.0),
            "x": Param((0.50, 0.62), "pedestal centre, distance from the robot base, m (seen)", minimum=0.3),
            "y": Param((-0.12, 0.12), "pedestal centre, sideways, m (seen)"),
            "actuation_force": Param((1.0, 6.0), "push that breaks the detent, N (hidden)", minimum=0.1),
            "break_ratio": Param(1.2, "break limit / actuation force", minimum=1.0),
            "break_time": Param(0.1, "how long a force over the break limit must be held to break it, s",
                                minimum=0.0),
            "latch_travel": Param(0.6, "travel (share of the 4 mm) from which the latch holds the button",
                                  minimum=GIVE + 0.05),
            "ease_force": Param(1.0, "finger force on the cap under which the finger has eased off, N",
                                minimum=0.05),
            "return_force": Param(0.2, "return spring's push on the button at its top, N", minimum=0.0),
        },
    }
    blind = BlindSweep("press_force", "N", (1.0, 1.75, 2.5, 3.25, 4.0, 4.75, 5.5, 6.25, 7.0),
                       "press force command (MCP lead times PRESS_GAIN): ramped to, held, let go")

    def build(self, spec, cfg):
        ped = spec.worldbody.add_body(name="pedestal", pos=[0.55, 0.0, 0.0])
        g = ped.add_geom(name="pedestal", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(PEDESTAL_HALF),
                         rgba=[0.3, 0.35, 0.5, 1])
        set_contact(g, cfg, contype=WORLD_CONTYPE, conaffinity=WORLD_CONAFFINITY | 2 | 4, condim=3)
        spec.add_material(name="button_lamp", rgba=list(LAMP_OFF))
        ped.add_geom(name="button_lamp", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[LAMP_RADIUS, LAMP_HALF, 0],
                     pos=[*LAMP_XY, PEDESTAL_HALF[2] + LAMP_HALF], material="button_lamp", contype=0, conaffinity=0)
        button = ped.add_body(name="button", pos=[0, 0, PEDESTAL_HALF[2] + CAP_HALF + CAP_GAP])
        button.gravcomp = 1.0
        j = button.add_joint(name="button", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 0, 1],
                             range=[-TRAVEL, 0.0], stiffness=SPRING)
        j.damping = [BUTTON_DAMPING, 0, 0]
        j.solref_limit = list(cfg.contact_solref)  # a stiff end stop and latch
        cap = button.add_geom(name="button_cap", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                              size=[CAP_RADIUS, CAP_HALF, 0], rgba=[0.85, 0.15, 0.12, 1], mass=0.02)
        set_contact(cap, cfg, contype=WORLD_CONTYPE, conaffinity=WORLD_CONAFFINITY | 2 | 4, condim=4)
        cap.friction = [CAP_FRICTION, *cfg.friction[1:]]
        cap.priority = 1  # the cap's friction, not the pad's larger one, sets the pair's
        spec.add_exclude(bodyname1="pedestal", bodyname2="button")  # the cap slides into its housing

    def bind(self, sim):
        m = sim.model
        self.pedestal = sim.body_id("pedestal")
        self.cap = sim.geom_id("button_cap")
        self.joint = sim.joint_id("button")
        self.qadr = int(m.jnt_qposadr[self.joint])
        self.dof = int(m.jnt_dofadr[self.joint])
        self.lamp = int(m.geom_matid[sim.geom_id("button_lamp")])
        self.pad_site = sim.site_id("index_pad_frame")  # at the pad sphere's centre
        self.hand_geom, self._pad_local = hand_and_pad(sim, self.pad_site)

    def reset(self, sim, rng):
        super().reset(sim, rng)
        m, d, p = sim.model, sim.data, self.p
        self.height = draw(rng, p.height)
        m.body_pos[self.pedestal] = [draw(rng, p.x), draw(rng, p.y), self.height - PEDESTAL_HALF[2]]
        force = draw(self.hidden_rng, p.actuation_force)
        self.set_hidden(actuation_force=force, break_force=p.break_ratio * force)
        self.actuation_force, self.break_force = force, p.break_ratio * force
        m.qpos_spring[self.qadr] = p.return_force / SPRING  # the spring presses the cap onto its top stop
        m.jnt_range[self.joint] = [-TRAVEL, 0.0]
        m.dof_frictionloss[self.dof] = self._hold()
        d.qpos[self.qadr] = 0.0
        self._set_lamp(m, False)
        self.armed, self.latched = True, False
        self.overload = 0.0  # s the finger's force has been over the break limit
        self.force = 0.0  # N, the finger's force on the cap at the last evaluation
        self._press = _Press()

    # ---- state ---------------------------------------------------------------------------------
    def travel(self, sim) -> float:
        """Button travel as a share of the full travel, 0 (up) to 1 (on the end stop)."""
        return float(-sim.data.qpos[self.qadr] / TRAVEL)

    def rest_top(self, sim) -> np.ndarray:
        """World position of the centre of the cap's top face at rest (seen: it follows the pedestal)."""
        return sim.data.xpos[self.pedestal] + np.array([0.0, 0.0, PEDESTAL_HALF[2] + CAP_GAP + 2 * CAP_HALF])

    def _hold(self) -> float:
        """The detent's dry-friction hold (N): with the spring's preload it resists the actuation force."""
        return max(self.actuation_force - self.p.return_force, RESIDUAL_HOLD)

    def _set_lamp(self, m, on: bool) -> None:
        m.mat_rgba[self.lamp] = LAMP_ON if on else LAMP_OFF
        m.mat_emission[self.lamp] = 0.8 if on else 0.0

    def _mechanism(self, sim, travel: float) -> None:
        """The detent's snap and re-arm (updated at control rate)."""
        m = sim.model
        if self.armed and travel > GIVE:
            self.armed = False
            m.dof_frictionloss[self.dof] = RESIDUAL_HOLD
        elif not self.armed and not self.latched and travel < REARM:
            self.armed = True
            m.dof_frictionloss[self.dof] = self._hold()

    # ---- rubric --------------------------------------------------------------------------------
    def evaluate(self, sim):
        travel = self.travel(sim)
        self._mechanism(sim, travel)
        self.force = sim.contact_force(self.hand_geom, self.cap)
        self.overload = self.overload + sim.cfg.control_dt if self.force > self.break_force else 0.0
        broken = self.overload >= self.p.break_time - 1e-9 and self.force > self.break_force
        # The latch's pawl drops in once the button rests in its window (not while it is still
        # driven down); from then on it holds the button there. Pressed: latched and let go.
        resting = abs(float(sim.data.qvel[self.dof])) < REST_SPEED
        if not self.latched and travel >= self.p.latch_travel and resting and not broken:
            self.latched = True
            sim.model.jnt_range[self.joint] = [-TRAVEL, -self.p.latch_travel * TRAVEL]
        pressed = self.latched and self.force < self.p.ease_force and not broken
        if pressed:
            self._set_lamp(sim.model, True)
        failure = (f"the button broke: {self.force:.1f} N held over its {self.break_force:.1f} N limit"
                   if broken else None)
        return self.award(1.0 if pressed else 0.0, success=pressed, failure=failure, pressed=pressed)

    # ---- expert --------------------------------------------------------------------------------
    def expert(self, sim, blind=None):
        d = sim.data
        r, p = d.xmat[sim.ik.hand_body].reshape(3, 3), d.xpos[sim.ik.hand_body]
        goal_rot = hand_palm_down(PITCH)
        rot = rotate_toward(r, goal_rot, TURN)
        pad = p + r @ self._pad_local  # the straight finger's pad centre
        station = self.rest_top(sim) + np.array([0.0, 0.0, PAD_RADIUS + HOVER])

        def go(target, lead=None):
            a = reach(sim, self.pad_site, target, POINT, rot)
            if lead is not None:
                a[INDEX_MCP] = sim.proprio[INDEX_MCP] + lead
            return a

        lateral = float(np.linalg.norm((pad - station)[:2]))
        # Pressing, the arm yields a little (about 0.5 mm/N): the press goes on within a band.
        pressing = self._press.active and pad[2] < station[2] + PRESS_BAND
        if not (pressing or pad[2] < station[2] + 0.0015) or lateral > PRESS_LATERAL:
            self._press = _Press()
            turned = np.abs(r - goal_rot).max() < TURNED
            cruise = station[2] + CRUISE
            if lateral > APPROACH_LATERAL:
                # Rise to cruise height when low and off to the side, then line up over the cap
                # (staying at cruise height until the hand has turned to its pressing pose).
                if pad[2] < station[2] + 0.02 and lateral > 0.01:
                    return go(step_toward(pad, np.array([pad[0], pad[1], cruise]), 0.012))
                z = max(station[2] + 0.01, min(pad[2], cruise)) if turned else cruise
                return go(step_toward(pad, np.array([station[0], station[1], z]), 0.012))
            if not turned:
                return go(np.array([station[0], station[1], max(pad[2], station[2] + 0.01)]))
            # Over the cap: lower the pad onto it, slowly over the last centimetre (no knock).
            return go(step_toward(pad, station, 0.012 if pad[2] > station[2] + 0.01 else SEAT_SPEED))
        return go(station, self._lead(sim, blind))

    def _lead(self, sim, blind) -> float:
        """The index MCP lead (rad) of this control step of the press; asked twice at one state, it
        answers the same (the touch memory advances once per control step)."""
        key = (sim.time, blind)
        if self._press.active and self._press.asked == key:
            return self._press.answer
        lead = self._next_lead(sim, blind)
        self._press.asked, self._press.answer = key, lead
        return lead

    def _next_lead(self, sim, blind) -> float:
        pr, now = self._press, sim.time
        pr.active = True
        if blind is not None:
            if pr.held_at is not None and now - pr.held_at >= BLIND_HOLD + BLIND_RELEASE:
                self._press = pr = _Press(active=True)  # let go long enough: press again
            if pr.held_at is not None and now - pr.held_at >= BLIND_HOLD:
                return RELEASE_LEAD
            pr.lead = min(pr.lead + RAMP / PRESS_GAIN, blind / PRESS_GAIN)
            if pr.held_at is None and pr.lead >= blind / PRESS_GAIN:
                pr.held_at = now
            return pr.lead
        felt = float(sim.pad_forces()[INDEX, 2])
        pr.peak = max(pr.peak, felt)
        if pr.gave_at is None and pr.peak >= MIN_PEAK and felt < GIVE_DROP * pr.peak:
            pr.gave_at = now
        if pr.gave_at is not None:
            if now - pr.gave_at < GIVE_WAIT:
                return LIGHT / PRESS_GAIN
            self._press = pr = _Press(active=True)  # no latch came: that was no give of the detent
        pr.lead = min(pr.lead + RAMP / PRESS_GAIN, MAX_PRESS / PRESS_GAIN)
        return pr.lead
