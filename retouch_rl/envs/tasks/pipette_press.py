"""Pipette Press: pick the pipette up out of its rack and press its plunger to the first stop,
against a spring no camera shows [SPEC 7].

Rubric (the paper's, with a stop): 0.4 once the pipette is lifted out of its rack (its tip
``LIFT`` above the rack, the hand holding it); +0.3 once, so lifted, the plunger is pressed
>= 1/3 of its stroke; +0.3 once it has stayed in the band [1/2, ``bottom_out``] of the stroke for
``hold_s`` in a row (the episode then ends). Pressing past ``bottom_out`` (into the blow-out
stroke, which would spoil the sample) loses the press stages (``keep_best=False``): the 1/3
credit comes back only when the plunger is drawn up and pressed again, and the hold restarts.
The grasp credit, once earned, stays.

The pipette (a free body standing with its tip in the rack's hole): a slim barrel, a flat finger
rest (the flange) on top, and the plunger's cap standing proud of the flange on a vertical slide
(stroke ``TRAVEL``). The cap's top is a shallow dome whose centre of curvature lies on the line
where the finger pads meet the flange (``DOME_RADIUS``, see the grip).

Hidden (``hidden_rng``): the plunger spring's preload (its force at rest, the force that starts
the plunger moving) and its stiffness. Seen (``rng``): the rack's position, height and yaw. The
cap rests on a rigid top stop (a hard joint limit), so two springs render alike until pressed.

Why this design: the force that holds the plunger in the band is preload + stiffness * travel,
1-9 N over the hidden range, while a band holds only 3 mm (0.1-0.9 N) of it. The thumb's servo is
soft (``PRESS_KP``: about 6 mm of pad travel per newton), so a fixed thumb flexion (or a fixed
press force) lands in the band only for the springs that happen to match it; the expert instead
feels the cap push back and adds exactly that force to its flexion target.

The grip (why not the old fist): the index (spread out, ``index_abd`` -0.3) and middle pads hold
the flange from below on either side of the barrel and the opposed thumb's pad presses the cap:
the pads carry the whole load (a syringe grip), the thumb pad being the presser. The pipette hangs
on the two finger pads, free to rock about the line through them, and the thumb's pad does not
move straight down the axis as it flexes (this hand's thumb tip swings on an arc about 18 degrees
off it): on a flat cap that drags the pipette into a tilt that its pads' friction resists, and the
press stalls. The dome fixes this: with its centre of curvature on the pads' line, the pipette's
rocking slides the dome under the pad without lifting it, so the pipette just turns a few degrees
with the thumb (about 0.1 rad at the first stop) and the dome's normal passes through the pads'
line (no tipping moment). The grip's geometry (the posture ``GRIP``, the pinch axis, where the
flange sits in the hand and the thumb angle that touches the cap) is computed from the hand's
kinematics in ``bind``.

Expert: from beside the rack, the hand turned palm up with the pinch axis vertical, the finger
pads pass under the flange (the barrel between index and middle), rise under it and lift the
pipette ``LIFT_TARGET`` (the thumb resting on the cap with a touch below any preload), then the
thumb presses. Each step it re-reads the pipette's pose and its own joints, so it re-grasps a
pipette that slipped back into the rack and stands clear of one that fell.

Pressing (a soft position servo with force feed-forward): the thumb's flexion target is the angle
at which its pad would touch the cap at rest (from the thumb's and the pipette's poses), plus the
aimed depth over the pad's lever, plus lever * force / ``PRESS_KP``.
- Full expert: force = the thumb pad's felt force along the plunger (``sim.pad_forces()``), so at
  rest the servo's extra torque balances the spring exactly and the pad settles at the aimed depth
  whatever the spring; the aim ramps ``RAMP`` per step from the depth reached (so it stops, no
  overshoot) up to the band's middle ``AIM``, corrected for the pad's sink into the cap under the
  felt force (``SINK``). The depth it reaches is the travel a policy could infer from the thumb's
  angle once touch shows the pad on the cap.
- Force-blind expert (``blind`` = the press force in N it assumes): the same target with that
  fixed force and no ramp (it cannot see how far the plunger went). It reads the pipette's pose
  (``sim.data.xpos/xmat``), the robot's joints (``sim.proprio``) and kinematics; never touch,
  contact forces, the spring or the plunger's travel (its target does not depend on it).
"""
from __future__ import annotations

import mujoco
import numpy as np

from retouch_rl.envs import params
from retouch_rl.envs.expert_utils import hand_posture, reach, rotate_toward, step_toward
from retouch_rl.envs.params import Param
from retouch_rl.envs.robot import HOME
from retouch_rl.envs.spec_utils import WORLD_CONAFFINITY, WORLD_CONTYPE, set_contact
from retouch_rl.envs.tactile import PAD_RADIUS
from retouch_rl.envs.task import BlindSweep, Task, register_task
from retouch_rl.schema import FINGERS

# The pipette, in its own frame: origin at the barrel's lower end, z up its axis (m, kg).
TIP_RADIUS, TIP_LEN = 0.0035, 0.025  # the tip stands in the rack's hole
BARREL_RADIUS, BARREL_LEN = 0.007, 0.09
FLANGE_RADIUS, FLANGE_HALF = 0.024, 0.002
CAP_RADIUS, CAP_HEIGHT = 0.012, 0.020  # the cap stands CAP_HEIGHT proud of the flange at rest
TRAVEL = 0.012  # the plunger's stroke
STACK = 2 * FLANGE_HALF + CAP_HEIGHT  # from the flange's underside (the pads' line) to the cap's top
DOME_RADIUS = STACK + 0.001  # centre of curvature just below the pads' line: rocking stays stable
DOME_HEIGHT = CAP_RADIUS ** 2 / DOME_RADIUS  # ellipsoid semi-axis giving that curvature at the top
HEAD_HEIGHT = DOME_HEIGHT + 0.0015  # the button head (dome on a short cylinder), above the flange at full stroke
ROD_RADIUS = 0.004
LIP_HALF, LIP_GAP = (0.02, 0.0015, 0.0025), 0.0015  # the rib under the flange that locates the pads
MASSES = {"tip": 0.003, "barrel": 0.02, "flange": 0.01, "cap": 0.003}
SPRING_DAMPING = 1.0  # N s/m, on the plunger
RACK_HALF = (0.03, 0.03, 0.06)  # the rack block; its top is the stand, with a square hole
HOLE_HALF, HOLE_DEPTH = 0.0055, 0.028  # a loose holder: a tilted pipette does not jam
RIGID_LIMIT = [0.9999, 0.9999, 0.001, 0.5, 2.0]  # solimp of the plunger's stops: no give under the preload

# The grip (hand posture; the thumb_mcp entry is replaced by the angle that touches the cap).
THUMB_MCP = 1  # index of thumb_mcp in the hand posture (12,)
GRIP = hand_posture(thumb_rot=1.66, thumb_mcp=0.05, thumb_ip=-0.2, index_abd=-0.3, index_mcp=-0.1, index_pip=1.2,
                    middle_mcp=-0.1, middle_pip=1.2)
GRIP_JOINTS = ("thumb_rot", "thumb_mcp", "thumb_ip", "index_abd", "index_mcp", "index_pip", "middle_mcp", "middle_pip")
GRIP_DAMPING = 1.0
THUMB_OPEN = -0.2  # thumb_mcp while the flange passes under the thumb
PRESS_KP, PRESS_DAMPING = 0.7, 0.3  # thumb_mcp servo (N m/rad, N m s/rad): a soft presser
APPROACH_YAW = np.pi / 2  # the fingers point along the pipette's +y, toward the lip

# Expert geometry and rates (m, rad, per control step).
DROP = 0.006  # the finger pads pass this far under the flange on the way in
APPROACH = 0.08  # the slide in starts this far back along the fingers
LIFT_TARGET = 0.05  # the tip is lifted this far above the rack's top
PRESS_LIFT = 0.02  # m: the thumb presses once the tip is this far out of the rack
HELD_SPAN = 0.015  # m: the flange stays this near the pads' grip point while held (servos give, noise)
SEATED = 0.001  # m: the thumb pad is on the cap once this close to its rest top (from the poses)
LIFT_STEP = 0.002  # m per step while lifting
SLIDE_TOL = 0.015  # m off the way in that the hand may stray (arm noise, lag) and still go on
HOVER = 0.08  # rise this far above the pre-grasp point before flying in
HOLD_FORCE = 0.6  # N: the thumb pad's hold on the cap while lifting, below any preload
AIM = 0.65  # aimed travel, share of the stroke (the band's middle)
POSITION_GAIN = 1.0
RAMP = 0.2  # the aim grows at most this share of the stroke per step past the depth reached
SINK = (0.00015, 0.00007)  # the pad's sink into the dome (m, + m/N * felt force): measured
MAX_TILT = 0.5  # rad: beyond this the pipette has fallen over and the expert stands clear
# The rubric's thresholds.
LIFT = 0.01  # m of the tip above the rack's top
HELD_FORCE = 0.1  # N between hand and pipette


@register_task
class PipettePress(Task):
    name = "PipettePress"
    instruction = "pick up the pipette and press its button"
    settings = ("standard",)
    timeout_s = 60.0
    params = {
        "standard": {
            "preload": Param((1.0, 10.0), "plunger spring's force at rest, N (hidden)", minimum=0.0),
            "stiffness": Param((5.0, 40.0), "plunger spring's stiffness, N/m (hidden)", minimum=1.0),
            "height": Param((0.02, 0.08), "rack top above the table, m (seen)", minimum=0.0),
            "x": Param((0.48, 0.58), "rack centre, distance from the robot base, m (seen)", minimum=0.3),
            "y": Param((-0.08, 0.08), "rack centre, sideways, m (seen)"),
            "yaw": Param((-0.4, 0.0), "rack (and pipette) yaw, rad (seen): the arm reaches these best", minimum=-0.6),
            "bottom_out": Param(0.8, "travel (share of the 10 mm stroke) past which the press has bottomed "
                                "out: the press stages are lost", minimum=0.5),
            "hold_s": Param(1.0, "time the plunger must stay in [1/2, bottom_out] of its stroke, s", minimum=0.0),
        },
    }
    blind = BlindSweep("press_force", "N", (1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0),
                       "the press force the thumb's target assumes (the full expert feels it): "
                       "1-10 N spans the 1.2-9.6 N the band needs over the hidden springs")

    # ---- model ---------------------------------------------------------------------------------
    def build(self, spec, cfg):
        spec.actuator("thumb_mcp").set_to_position(kp=PRESS_KP)
        for name in GRIP_JOINTS:
            spec.joint(name).damping = [PRESS_DAMPING if name == "thumb_mcp" else GRIP_DAMPING, 0.0, 0.0]
        aff = WORLD_CONAFFINITY | 2 | 4
        rack = spec.worldbody.add_body(name="rack")
        h, d = RACK_HALF, HOLE_DEPTH / 2
        wall = (h[0] - HOLE_HALF) / 2
        boxes = [((0, 0, -h[2] - d), (h[0], h[1], h[2] - d))]  # under the hole
        boxes += [((sx * (HOLE_HALF + wall), 0, -d), (wall, h[1], d)) for sx in (-1, 1)]
        boxes += [((0, sy * (HOLE_HALF + wall), -d), (HOLE_HALF, wall, d)) for sy in (-1, 1)]
        for k, (pos, size) in enumerate(boxes):
            g = rack.add_geom(name=f"rack_{k}", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(size), pos=list(pos),
                              rgba=[0.3, 0.3, 0.35, 1])
            set_contact(g, cfg, contype=WORLD_CONTYPE, conaffinity=aff, condim=3)
        pip = spec.worldbody.add_body(name="pipette")
        pip.add_freejoint(name="pipette")
        parts = [
            ("tip", mujoco.mjtGeom.mjGEOM_CAPSULE, [TIP_RADIUS, TIP_LEN / 2 - TIP_RADIUS, 0], -TIP_LEN / 2, [0.95] * 3),
            ("barrel", mujoco.mjtGeom.mjGEOM_CYLINDER, [BARREL_RADIUS, BARREL_LEN / 2, 0], BARREL_LEN / 2,
             [0.9, 0.9, 0.92]),
            ("flange", mujoco.mjtGeom.mjGEOM_CYLINDER, [FLANGE_RADIUS, FLANGE_HALF, 0], BARREL_LEN + FLANGE_HALF,
             [0.2, 0.45, 0.8]),
        ]
        for name, typ, size, z, rgb in parts:
            g = pip.add_geom(name=name, type=typ, size=size, pos=[0, 0, z], rgba=[*rgb, 1], mass=MASSES[name])
            set_contact(g, cfg, contype=WORLD_CONTYPE, conaffinity=aff, condim=4)
        # The finger rest's lip: a rib under the flange's +y side, just past the finger pads.
        lip = pip.add_geom(name="lip", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(LIP_HALF),
                           pos=[0, PAD_RADIUS + LIP_GAP + LIP_HALF[1], BARREL_LEN - LIP_HALF[2]],
                           rgba=[0.2, 0.45, 0.8, 1], mass=0.0)
        set_contact(lip, cfg, contype=WORLD_CONTYPE, conaffinity=aff, condim=4)
        cap = pip.add_body(name="cap", pos=[0, 0, BARREL_LEN + 2 * FLANGE_HALF])
        j = cap.add_joint(name="plunger", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 0, 1], range=[-TRAVEL, 0.0])
        j.damping = [SPRING_DAMPING, 0.0, 0.0]
        j.solref_limit, j.solimp_limit = [0.002, 1.0], RIGID_LIMIT
        j.armature = 0.01  # the light cap needs some inertia for its hard stops
        rod = CAP_HEIGHT - HEAD_HEIGHT  # the plunger's rod runs into the barrel; the button head stays above
        red = [0.85, 0.2, 0.15, 1]
        geoms = [cap.add_geom(name="rod", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[ROD_RADIUS, rod / 2, 0],
                              pos=[0, 0, rod / 2], rgba=red, mass=MASSES["cap"] / 2),
                 cap.add_geom(name="cap", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                              size=[CAP_RADIUS, (HEAD_HEIGHT - DOME_HEIGHT) / 2, 0],
                              pos=[0, 0, rod + (HEAD_HEIGHT - DOME_HEIGHT) / 2], rgba=red, mass=MASSES["cap"] / 2),
                 cap.add_geom(name="dome", type=mujoco.mjtGeom.mjGEOM_ELLIPSOID,
                              size=[CAP_RADIUS, CAP_RADIUS, DOME_HEIGHT], pos=[0, 0, CAP_HEIGHT - DOME_HEIGHT],
                              rgba=red, mass=0.0)]
        for g in geoms:
            set_contact(g, cfg, contype=WORLD_CONTYPE, conaffinity=aff, condim=4)
        spec.add_exclude(bodyname1="pipette", bodyname2="cap")  # the plunger slides into the barrel

    def bind(self, sim):
        m = sim.model
        self.rack = sim.body_id("rack")
        self.body = sim.body_id("pipette")
        self.geoms = np.array([sim.geom_id(n) for n in ("tip", "barrel", "flange", "lip", "rod", "cap", "dome")])
        self.qadr = int(m.jnt_qposadr[sim.joint_id("pipette")])
        self.plunger = sim.joint_id("plunger")
        self.plunger_qadr = int(m.jnt_qposadr[self.plunger])
        hand = m.body("hand").id
        self.hand_geom = np.isin(m.geom_bodyid, [b for b in sim._robot_bodies() if b >= hand])
        self.pads = np.array([sim.geom_id(f"{f}_pad") for f in FINGERS])
        self.thumb_site = sim.site_id("thumb_pad_frame")
        self.thumb_body = int(m.geom_bodyid[self.pads[0]])
        self.mcp_dof = int(sim.dof_adr[6 + THUMB_MCP])
        self._jac = np.zeros((3, m.nv))
        self._grip_geometry(sim)

    def _grip_geometry(self, sim) -> None:
        """From the hand's kinematics at ``GRIP``: the thumb angle whose pad meets the cap's top at
        rest while the finger pads are under the flange (``grip_hand``), the pinch axis (``axis_local``,
        finger pads' midpoint to the thumb pad) and where the flange's underside centre sits
        (``grip_local``), in the hand frame from the palm site."""
        m = sim.model
        d = mujoco.MjData(m)
        sites = [sim.site_id(f"{f}_pad_frame") for f in ("thumb", "index", "middle")]

        def pads(hand):
            d.qpos[sim.qpos_adr] = np.r_[HOME[:6], hand]
            mujoco.mj_kinematics(m, d)
            rot = d.xmat[sim.ik.hand_body].reshape(3, 3)
            return [rot.T @ (d.site_xpos[s] - d.site_xpos[sim.palm_site]) for s in sites]

        lo, hi = THUMB_OPEN, 1.0
        hand = GRIP.copy()
        for _ in range(40):  # bisect the thumb angle: pad-to-pad gap = the stack
            hand[THUMB_MCP] = (lo + hi) / 2
            thumb, index, middle = pads(hand)
            gap = np.linalg.norm(thumb - (index + middle) / 2) - 2 * PAD_RADIUS
            lo, hi = (hand[THUMB_MCP], hi) if gap > STACK else (lo, hand[THUMB_MCP])
        self.grip_hand = hand
        mid = (index + middle) / 2
        self.axis_local = (thumb - mid) / np.linalg.norm(thumb - mid)
        self.grip_local = mid + PAD_RADIUS * self.axis_local
        fingers = np.array([0.0, 0.0, 1.0]) - self.axis_local[2] * self.axis_local
        self.fingers_local = fingers / np.linalg.norm(fingers)  # the fingers' way, across the axis

    def reset(self, sim, rng):
        super().reset(sim, rng)
        m, d, p = sim.model, sim.data, self.p
        self.height = params.draw(rng, p.height)
        yaw = params.draw(rng, p.yaw)
        xy = [params.draw(rng, p.x), params.draw(rng, p.y)]
        quat = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
        m.body_pos[self.rack] = [*xy, self.height]
        m.body_quat[self.rack] = quat
        d.qpos[self.qadr:self.qadr + 7] = [*xy, self.height + 0.0005, *quat]
        h = self.hidden_rng
        stiffness, preload = params.draw(h, p.stiffness), params.draw(h, p.preload)
        m.jnt_stiffness[self.plunger] = stiffness
        m.qpos_spring[self.plunger_qadr] = preload / stiffness  # the spring's rest length past the top stop
        d.qpos[self.plunger_qadr] = 0.0
        self.set_hidden(stiffness=stiffness, preload=preload)
        self.band_since: float | None = None

    # ---- state ---------------------------------------------------------------------------------
    def travel(self, sim) -> float:
        """The plunger's travel, share of its stroke: 0 at the top stop, 1 bottomed."""
        return max(0.0, float(-sim.data.qpos[self.plunger_qadr] / TRAVEL))

    def axis(self, sim) -> np.ndarray:
        return sim.data.xmat[self.body].reshape(3, 3)[:, 2]

    def flange(self, sim) -> np.ndarray:
        """The flange's underside centre (world): where the finger pads hold it."""
        return sim.data.xpos[self.body] + self.axis(sim) * BARREL_LEN

    def tip_lift(self, sim) -> float:
        """Height (m) of the pipette's tip over the rack's top (negative: in the hole)."""
        return float(sim.data.xpos[self.body][2] - TIP_LEN * self.axis(sim)[2] - self.height)

    # ---- rubric --------------------------------------------------------------------------------
    def evaluate(self, sim):
        held = sim.contact_force(self.hand_geom, self.geoms) > HELD_FORCE
        lifted = held and self.tip_lift(sim) > LIFT
        x = self.travel(sim)
        r = self.status.rubric
        over = x > self.p.bottom_out
        third = not over and (r.get("third", False) or (lifted and x >= 1 / 3))
        in_band = lifted and 0.5 <= x <= self.p.bottom_out
        if not in_band:
            self.band_since = None
        elif self.band_since is None:
            self.band_since = sim.time
        done = in_band and sim.time - self.band_since >= self.p.hold_s - 1e-9
        grasped = lifted or r.get("lifted", False)
        return self.award(0.4 * grasped + 0.3 * third + 0.3 * done, success=done, keep_best=False,
                          lifted=grasped, third=third, held=done)

    # ---- expert --------------------------------------------------------------------------------
    def grip_rotation(self, yaw: float) -> np.ndarray:
        """Hand rotation with the pinch axis up and the fingers pointing along ``yaw``."""
        u, w = self.axis_local, self.fingers_local
        world = np.array([[0.0, np.cos(yaw), -np.sin(yaw)], [0.0, np.sin(yaw), np.cos(yaw)], [1.0, 0.0, 0.0]])
        return world @ np.stack([u, w, np.cross(u, w)])

    def thumb_depth(self, sim) -> tuple[float, float, np.ndarray]:
        """``(depth, lever, jac)``: how far (m) the thumb pad's lowest point is past the cap's rest
        top along the pipette's axis (from the thumb's pose and the pipette's), how far it goes
        along the axis per rad of thumb flexion (m/rad), and that point's Jacobian column (3,)."""
        m, d = sim.model, sim.data
        a = self.axis(sim)
        point = d.geom_xpos[self.pads[0]] - PAD_RADIUS * a
        depth = STACK - (point - self.flange(sim)) @ a
        mujoco.mj_jac(m, d, self._jac, None, point, self.thumb_body)
        jac = self._jac[:, self.mcp_dof].copy()
        return float(depth), float(-jac @ a), jac

    def thumb_target(self, sim, aim: float, torque: float, gain: float = 1.0) -> float:
        """thumb_mcp target that rests the pad ``aim`` (m) past the cap's rest top while the servo
        holds ``torque`` (N m) against the cap: the touching angle, the aim over the lever, the lead."""
        depth, lever, _ = self.thumb_depth(sim)
        return float(sim.proprio[6 + THUMB_MCP]) + gain * (aim - depth) / lever + torque / PRESS_KP

    def hold(self, sim) -> float:
        """The thumb_mcp target that rests the pad on the cap's top with ``HOLD_FORCE``."""
        return self.thumb_target(sim, 0.0, self.thumb_depth(sim)[1] * HOLD_FORCE)

    def press(self, sim, blind) -> float:
        """The thumb_mcp target of the press (see the module docstring)."""
        depth, lever, jac = self.thumb_depth(sim)
        if blind is not None:
            return self.thumb_target(sim, AIM * TRAVEL + SINK[0] + SINK[1] * blind, lever * blind, POSITION_GAIN)
        felt = sim.data.site_xmat[self.thumb_site].reshape(3, 3) @ sim.pad_forces()[0]  # on the pad (world)
        force = max(float(felt @ self.axis(sim)), 0.0)
        aim = min(AIM * TRAVEL + SINK[0] + SINK[1] * force, max(depth, 0.0) + RAMP * TRAVEL)
        return self.thumb_target(sim, aim, max(-float(jac @ felt), 0.0), POSITION_GAIN)

    def expert(self, sim, blind=None):
        d = sim.data
        rack = d.xmat[self.rack].reshape(3, 3)  # the pipette stands in it with the rack's yaw
        yaw = APPROACH_YAW + float(np.arctan2(rack[1, 0], rack[0, 0]))  # the fingers along the pipette's +y
        goal_rot = self.grip_rotation(yaw)
        hand_now = d.xmat[sim.ik.hand_body].reshape(3, 3)
        rot = rotate_toward(hand_now, goal_rot, 0.08)
        grip = d.site_xpos[sim.palm_site] + hand_now @ self.grip_local
        fingers = np.array([np.cos(yaw), np.sin(yaw), 0.0])

        def go(target, hand):
            return reach(sim, sim.palm_site, target - rot @ self.grip_local, hand, rot)

        hand = self.grip_hand.copy()
        opened = hand.copy()
        opened[THUMB_MCP] = THUMB_OPEN
        flange = self.flange(sim)
        below = flange - np.array([0.0, 0.0, DROP])
        pre = below - APPROACH * fingers
        safe = pre + np.array([0.0, 0.0, HOVER])
        if self.axis(sim)[2] < np.cos(MAX_TILT):  # fallen over: this grip cannot take it up
            return go(step_toward(grip, np.array([grip[0], grip[1], safe[2]]), 0.012), opened)
        rel = grip - flange
        under = np.linalg.norm(rel[:2]) < HELD_SPAN and -DROP - HELD_SPAN < rel[2] < HELD_SPAN
        seated = self.thumb_depth(sim)[0] > -3 * SEATED  # the thumb is (nearly) on the cap: keep holding
        if under and (seated or rel[2] > 0.002 - DROP or np.linalg.norm(rel[:2]) < 0.002):
            # The finger pads under the flange: seat the thumb on the cap, lift the pipette straight up
            # out of the rack, then press.
            lift = self.tip_lift(sim)
            pressing = lift > PRESS_LIFT
            hand[THUMB_MCP] = self.press(sim, blind) if pressing else self.hold(sim)
            # Up out of the rack to LIFT_TARGET: the hand moves the flange toward its goal; still in the hole,
            # the pads centre under the flange and rise once the thumb is on, never yanking a jammed tip.
            goal = sim.data.xpos[self.rack] + np.array([0.0, 0.0, TIP_LEN + LIFT_TARGET + BARREL_LEN])
            target = step_toward(grip, grip + goal - flange, LIFT_STEP)
            if lift < 0.0:
                target[:2] = flange[:2]
            if not pressing:  # rise only with the thumb on the cap, and never far ahead of the flange
                seated = self.thumb_depth(sim)[0] > -SEATED
                target[2] = min(target[2], flange[2] + (LIFT_STEP if seated else 0.0))
            return go(target, hand)
        aligned = np.abs(hand_now - goal_rot).max() < 0.05
        if aligned and _near_segment(grip, pre, below, SLIDE_TOL):
            return go(step_toward(grip, below, 0.004), opened)  # slide in under the flange
        if aligned and _near_segment(grip, safe, pre, 2 * SLIDE_TOL):
            return go(step_toward(grip, pre, 0.01), opened)  # down beside the rack
        # Anywhere else: rise clear of the pipette first, then fly to above the pre-grasp point.
        low = grip[2] < safe[2] - 0.02 and np.linalg.norm((grip - flange)[:2]) < 0.15
        goal = np.array([grip[0], grip[1], safe[2]]) if low else safe
        return go(step_toward(grip, goal, 0.012), opened)


def _near_segment(p: np.ndarray, a: np.ndarray, b: np.ndarray, tol: float) -> bool:
    """Whether point ``p`` lies within ``tol`` of the segment ``a``-``b``."""
    ab = b - a
    t = np.clip((p - a) @ ab / max(ab @ ab, 1e-12), 0.0, 1.0)
    return float(np.linalg.norm(p - (a + t * ab))) < tol
