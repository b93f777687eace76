"""Bottle Grasp: lift a transparent bottle of unknown weight and hold it [SPEC 7].

Rubric (the paper's): 0.5 once the bottle is lifted >= 15 cm (the hand touching it); +0.5 once it
has stayed lifted for 3 s in a row (the episode then ends). Two endings in failure, what was earned
before staying (``info["reason"]`` says which): a bottle squeezed past its crush limit, and a bottle
that fell over (this hand cannot stand it up again, so the rest of the timeout could earn nothing).

Hidden, per episode (``hidden_rng``): the bottle's mass (log-uniform over ``mass``: from a little
to a lot of contents) and its friction (the bottle's geom has contact priority over the pads, so
its friction is the contact's). The crush limit follows the fill, ``crush_per_kg * mass`` (the
contents stiffen the wall). Holding needs a total normal grip of at least ``mass * g / friction``;
the crush limit is 1.65-2.9 times that (3.67 times the weight), so the safe grip window is narrow
and sits elsewhere every episode: mostly where the weight puts it, its lower edge where the
friction does. The grip is the total normal force between the hand and the bottle, averaged over
``crush_window_s`` (a wall buckles under a sustained squeeze, not a single 20 ms spike).

Cameras: the bottle is nearly invisible (alpha ``bottle_alpha``, no specular light) and the table's
colour changes per episode (``rng``, ``table_jitter``), so the faint bottle has no fixed background
to stand out from. After a mass change the model's constant fields (``mj_setConst``: the solver's
per-body weights) are recomputed, and the table outranks the bottle in contact priority, so a
heavy bottle rests exactly where a light one does.

Setting ``pull`` (the paper's): after ``pull_after_s`` of stable lift, a spring of stiffness
``pull_stiffness`` hooked under the bottle pulls it down while its anchor descends at
``pull_rate``, until the bottle is dislodged (it slips ``dislodge_slip`` in the hand or drops below
the lift height) or the spring reaches ``pull_max``; then the spring is released. The hold credit
counts only once the pull is over, so the policy must catch the sliding bottle and hold it again.
The spring is a MuJoCo tendon to a mocap anchor, so it is integrated every physics step.

Physics, and why it differs from the old task: the old side power grasp wrapped the bottle with
links and palm (pads carried about half the force, the thumb none). Here a side pinch: fingers
horizontal, finger row vertical, the thumb swung in front of the palm and opposed to the index
pad; middle, ring and little curled away. The bottle is slim (3.6 cm: what this hand's opposed
pads span with their normals facing each other) and 16 cm tall (room above the pinch for a pull to
slide it). Gravity loads the pads in shear, so the grip needed follows mass / friction, and the
pads' incipient slip tells how close the grip is to letting go. The pinching servos are softer
(``PINCH_KP``: about 20 N of grip per rad), torsional friction is scaled to the pad contact's size
(``SPIN_RADIUS``), the bottle's axial inertia is raised (``_inertia``), its contacts are softer
(``BOTTLE_SOLREF``: with the scene's 4 ms the bottle rattled between the pads, which flickered in
and out of contact) and the model uses the implicit integrator: a slim cylinder pinched on the
table otherwise spun up and diverged.

Expert: from above, the pinch point comes down onto the bottle's axis ``GRASP_Z`` above its base,
open; then the hand closes. The grip is one number, the squeeze ``s`` (rad past the posture that
just touches a bottle of this radius, along each digit's J^T n), read back from the servo targets
commanded now (``sim.data.ctrl``), so the expert stays a state-feedback law; targets that are not
one of its postures (perturbed, or another policy's) the full expert reads from the grip the pads
feel. The lift moves the commanded point on at a speed set by the bottle's height: slow on the
table and for the first ``WEIGH_TOP``, then faster, braking at the top; velocity steps would spike
the grip. Full expert, touch: it closes until the thumb and index pads feel contact
(``sim.pad_forces()``), then lifts, raising ``s`` while the table still bears on the bottle (the
pads slide up it; ``sim.contact_force``) until it comes off. From then on the vertical part of
the pads' forces (world frame) is the weight, the horizontal part the grip, and the grip goes to
``WEIGHT_GRIP`` times the weight; on the slow weighing lift, or with the hand at rest, incipient
slip (``sim.pad_slip()``: share of loaded taxels slipping, higher at a lower margin over
m g / mu) raises it further, up to ``GRIP_CAP`` times the weight. While a pull acts (the task's
``pull_state``, a disturbance no camera shows but the pads feel as a growing load) it holds its
squeeze: the pull grows until the bottle gives, and following it would crush the bottle. A bottle
that slid is lifted back to ``LIFT_TARGET``; one that left the hand and stands on the table is
grasped again. Force-blind expert (``blind = s``): the same controller, closing straight to the
fixed squeeze and lifting once it is commanded. It reads the bottle's free-joint pose, the hand's
pose and velocity, joint positions, and its own servo targets; no touch, contact force or hidden
property.

Known limit: under DAgger-style execution noise (30 % of commands perturbed by 0.01 rad on the
arm, 0.1 rad on the hand) the expert crushes or knocks over the bottle on most seeds: a 0.1 rad
jolt of the soft pinch servos is about 2 N of grip, as wide as a light bottle's window, and 0.01
rad on the arm moves the pinch 5-8 mm around a 3.6 cm bottle. It recovers from a noisy approach.
"""
from __future__ import annotations

from collections import deque

import mujoco
import numpy as np

from retouch_rl.envs import params
from retouch_rl.envs.expert_utils import N_ARM, hand_posture, hand_side, reach, rotate_toward, step_toward
from retouch_rl.envs.params import Param
from retouch_rl.envs.spec_utils import WORLD_CONAFFINITY, WORLD_CONTYPE, set_contact
from retouch_rl.envs.task import BlindSweep, Task, register_task
from retouch_rl.schema import FINGERS

AXIAL_INERTIA_RATIO = 2 / 3
RADIUS, HALF_HEIGHT = 0.018, 0.08  # m: a slim bottle, 16 cm tall (room above the pinch to slip)
X_RANGE, Y_RANGE = (0.48, 0.58), (-0.10, 0.08)
LIFT = 0.15  # m, the rubric's lift of the bottle's base
HOLD_S = 3.0
GRASP_Z = 0.10  # m above the bottle's base: where the thumb-index line meets its axis
LIFT_TARGET = 0.20  # m, the expert lifts the bottle's base this high
SLACK = 0.05  # m: the spring hooks on this slack, so it starts at zero force
TABLE_RGB = (0.62, 0.52, 0.42)  # the scene's table colour, varied per episode by TABLE_JITTER

# Hand postures of the side pinch (measured from the hand's kinematics): TOUCH puts the thumb and
# index pad centres 2 * (RADIUS + PAD_RADIUS) apart with their normals facing each other within
# 7.5 degrees; the bottle's axis then sits at PINCH_LOCAL (hand frame, from the palm site).
_CURLED = dict(middle_mcp=1.6, middle_pip=1.8, ring_mcp=1.6, ring_pip=1.8, little_mcp=1.6, little_pip=1.8)
OPEN = hand_posture(thumb_rot=1.6, thumb_mcp=-0.2, thumb_ip=-0.2, index_mcp=-0.2, index_pip=-0.1, **_CURLED)
TOUCH = hand_posture(thumb_rot=1.6, thumb_mcp=-0.1, thumb_ip=0.06, index_mcp=-0.1, index_pip=0.78, **_CURLED)
# Beyond TOUCH the servo offsets follow J^T n of each digit (mcp : distal = 1 : 0.3 at TOUCH): the
# pads then push along the contact normal and do not drag the bottle round its axis, which would
# load them in shear (slip) before any lift. The thumb's are scaled by its longer lever (1.14) so
# that thumb and index press alike.
SQUEEZE_DIR = hand_posture(thumb_mcp=1.14, thumb_ip=0.31, index_mcp=1.0, index_pip=0.31)
OPEN_S = -0.8  # the squeeze that stands for the open hand (s <= 0 interpolates OPEN -> TOUCH)
_PINCH = np.flatnonzero(SQUEEZE_DIR)  # the pinching joints (thumb and index flexion), hand indices
FIT_TOL = 1e-6  # rad: servo targets this far off every squeeze posture are not the expert's own
GRIP_PER_RAD = 20.3  # N of grip per rad of squeeze past the pinching joints' actual posture
PINCH_LOCAL = np.array([0.0232, 0.031, 0.0945])
# Torsional friction = friction * the pad contact's radius (a few mm): the scene's 1 cm would let a
# pad carry spin moments its taxels cannot, and every taxel would read as slipping.
SPIN_RADIUS = 0.0015  # m
BOTTLE_SOLREF = 0.03
PADS = {f: i for i, f in enumerate(FINGERS)}
PINCH_JOINTS = ("thumb_mcp", "thumb_ip", "index_mcp", "index_pip")
PINCH_KP, PINCH_DAMPING = 0.6, 0.06  # N m/rad, N m s/rad (the hand's default: 3, 0.3)

# Expert: closing and grip rates (squeeze, rad per control step) and thresholds.
CLOSE_FAST, CLOSE_SLOW, SLOW_FROM = 0.05, 0.004, -0.12
RAISE, RAISE_MIN, S_MAX = 0.04, 0.002, 1.0  # squeeze * (1 + RAISE) + RAISE_MIN per step on the table
TOUCH_N = 0.15  # N on a pad's normal: contact
# Off the table the grip goes to WEIGHT_GRIP times the weight the pads feel: above the m g / mu
# needed for mu >= 0.4, below the crush limit (36 N/kg, 3.67 times the weight).
WEIGHT_GRIP, GRIP_GAIN, GRIP_STEP = 2.5, 0.02, 0.012  # -, rad/N, rad per step
# Incipient slip raises the grip further, up to GRIP_CAP times the weight: the thumb's and index's
# share of slipping loaded taxels, on the slow first WEIGH_TOP of lift or with the hand at rest,
# falls as the grip's margin over m g / mu grows (about 0.7 at 1.24 times, 0.56 at 1.35, 0.3 at 2).
SLIP_HI, SLIP_RAISE, GRIP_CAP = 0.6, 0.02, 2.9
WEIGH_TOP, STILL = 0.02, 0.01  # m of lift, m/s of the hand
# The lift: slow for the first WEIGH_TOP (the servo targets step every control step, and the
# pads' weight reading grows with the speed: 4 % high at TABLE_SPEED, 20 % at LIFT_SPEED), then
# accelerating at LIFT_ACCEL, braking at BRAKE_ACCEL.
LIFT_SPEED, TABLE_SPEED, LIFT_ACCEL, BRAKE_ACCEL = 0.06, 0.015, 0.4, 0.1  # m/s, m/s, m/s^2, m/s^2
MAX_LEAD = 0.01  # m: the lift's target leads the pinch point by at most this
STANDING = 0.005  # m: a bottle whose base is below this stands (or lies) on the table
FALLEN_TILT = 0.6  # rad: a bottle standing this far off vertical has fallen over
PINCH_TOL = 0.016  # m: the bottle's axis this close to the pinch point is in the pinch
DESCEND_TOL = 0.01  # m: the pinch point this close to the bottle's axis (horizontally) comes down onto it

def _squeeze_posture(s: float) -> np.ndarray:
    """``(12,)`` hand targets of squeeze ``s``: OPEN at ``OPEN_S``, TOUCH at 0, then deeper."""
    if s <= 0.0:
        return OPEN + (1.0 - s / OPEN_S) * (TOUCH - OPEN)
    return TOUCH + s * SQUEEZE_DIR


def _squeeze_fit(hand: np.ndarray) -> tuple[float, float]:
    """``(s, residual)``: the squeeze whose posture best fits ``hand``'s (12,) pinch joints (least
    squares, on either side of TOUCH), and how far (rad) they are from that posture."""
    x = hand[_PINCH] - TOUCH[_PINCH]
    best = (0.0, float(np.linalg.norm(x)))
    for direction, sign in ((SQUEEZE_DIR[_PINCH], 1.0), ((TOUCH - OPEN)[_PINCH] / -OPEN_S, -1.0)):
        s = sign * max(sign * float(x @ direction / (direction @ direction)), 0.0)
        residual = float(np.linalg.norm(x - s * direction))
        if residual < best[1]:
            best = (s, residual)
    return best


@register_task
class BottleGrasp(Task):
    name = "BottleGrasp"
    instruction = "pick up the bottle and hold it"
    settings = ("standard", "pull")
    timeout_s = 60.0
    params = {
        "standard": {
            "x": Param(X_RANGE, "bottle centre, distance from the robot base, m (barely seen)", minimum=0.3),
            "y": Param(Y_RANGE, "bottle centre, sideways, m (barely seen)"),
            "mass": Param((0.1, 0.5), "the bottle's mass, kg (hidden; log-uniform)", test=(0.08, 0.6),
                          minimum=0.01),
            "friction": Param((0.45, 0.8), "the bottle's friction coefficient (hidden)", test=(0.4, 0.9),
                              minimum=0.05),
            "crush_per_kg": Param(36.0, "crush limit of the grip per kg of bottle, N/kg", minimum=0.0),
            "crush_window_s": Param(0.1, "the grip is averaged over this long before it is compared "
                                    "with the crush limit, s", minimum=0.02),
            "bottle_alpha": Param(0.015, "the bottle's opacity, 0-1", minimum=0.0),
            "table_jitter": Param(0.15, "per-episode change of the table's colour, per RGB channel",
                                  minimum=0.0),
        },
        "pull": {
            "pull_after_s": Param(1.0, "stable lift before the pull starts, s", train=(0.5, 1.5),
                                  test=(0.3, 2.0), minimum=0.0),
            "pull_rate": Param(0.04, "descent speed of the spring's anchor, m/s", train=(0.02, 0.06),
                               test=(0.01, 0.4), minimum=1e-4),
            "pull_stiffness": Param(300.0, "the pulling spring's stiffness, N/m", train=(200.0, 400.0),
                                    test=(100.0, 800.0), minimum=1.0),
            "dislodge_slip": Param(0.01, "slip in the hand that counts as dislodged, m", minimum=0.001),
            "pull_max": Param(40.0, "the spring is released at this force if the bottle holds, N",
                              minimum=0.1),
        },
    }
    disturbed_body = "bottle"
    blind = BlindSweep("squeeze", "rad", (0.03, 0.05, 0.08, 0.12, 0.17, 0.24, 0.33, 0.45, 0.6, 0.8),
                       "squeeze past the touching posture (index mcp; about 20 N of grip per rad)")

    def build(self, spec, cfg):
        glass = spec.add_material(name="bottle_glass", rgba=[0.8, 0.9, 0.95, 0.03], specular=0.0,
                                  shininess=0.0, reflectance=0.0)
        body = spec.worldbody.add_body(name="bottle", pos=[0.55, 0.0, HALF_HEIGHT])
        body.add_freejoint(name="bottle")
        g = body.add_geom(name="bottle", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[RADIUS, HALF_HEIGHT, 0],
                          material=glass.name, rgba=[0.8, 0.9, 0.95, 0.03], mass=0.2)
        set_contact(g, cfg, contype=WORLD_CONTYPE, conaffinity=WORLD_CONAFFINITY | 2 | 4, condim=4)
        g.priority = 1  # the bottle's (hidden) friction decides its contacts, not the pads'
        g.solref = [BOTTLE_SOLREF, 1.0]
        body.add_site(name="bottle_hook", pos=[0, 0, -HALF_HEIGHT], size=[0.002, 0, 0], group=5)
        spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICIT  # see the module docstring
        anchor = spec.worldbody.add_body(name="pull_anchor", mocap=True, pos=[0.55, 0.0, -0.2])
        anchor.add_site(name="pull_anchor", size=[0.002, 0, 0], group=5)
        spring = spec.add_tendon(name="pull_spring", group=5, rgba=[0, 0, 0, 0])
        spring.wrap_site("pull_anchor")
        spring.wrap_site("bottle_hook")

    def bind(self, sim):
        m = sim.model
        self.body = sim.body_id("bottle")
        self.geom = sim.geom_id("bottle")
        self.table = sim.geom_id("table")
        # The table outranks the bottle: their contact keeps the scene's stiff solver settings, so a
        # heavier bottle does not sink visibly deeper into the table than a light one.
        m.geom_priority[self.table] = m.geom_priority[self.geom] + 1
        self.mocap = int(m.body_mocapid[sim.body_id("pull_anchor")])
        self.spring = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_TENDON, "pull_spring")
        self.hook = sim.site_id("bottle_hook")
        self.qadr = int(m.jnt_qposadr[sim.joint_id("bottle")])
        self._scratch = mujoco.MjData(m)  # mj_setConst's workspace
        hand_bodies = [b for b in sim._robot_bodies() if b >= m.body("hand").id]
        self.hand_geom = np.isin(m.geom_bodyid, hand_bodies)
        self.pad_geom = np.zeros(m.ngeom, dtype=bool)
        self.pad_geom[[sim.geom_id(f"{f}_pad") for f in FINGERS]] = True
        self.pad_sites = [sim.site_id(f"{f}_pad_frame") for f in ("thumb", "index")]  # pad_forces' frames
        # Softer flexion servos on the pinching digits: the grip is then a gentle spring (about
        # 20 N of grip per rad of squeeze instead of 110), fine enough for a window of a few N.
        for j in PINCH_JOINTS:
            a = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, j)
            m.actuator_gainprm[a, 0], m.actuator_biasprm[a, 1] = PINCH_KP, -PINCH_KP
            m.dof_damping[m.jnt_dofadr[sim.joint_id(j)]] = PINCH_DAMPING

    def reset(self, sim, rng):
        super().reset(sim, rng)
        m, d, p = sim.model, sim.data, self.p
        x, y = params.draw(rng, p.x), params.draw(rng, p.y)
        d.qpos[self.qadr: self.qadr + 7] = [x, y, HALF_HEIGHT, 1, 0, 0, 0]
        m.geom_rgba[self.table, :3] = np.clip(np.asarray(TABLE_RGB) + rng.uniform(-1, 1, 3) * p.table_jitter, 0, 1)
        m.geom_rgba[self.geom, 3] = m.mat_rgba[m.geom_matid[self.geom], 3] = p.bottle_alpha
        lo, hi = (p.mass, p.mass) if np.ndim(p.mass) == 0 else p.mass
        mass = float(np.exp(self.hidden_rng.uniform(np.log(lo), np.log(hi))))
        friction = params.draw(self.hidden_rng, p.friction)
        self.set_hidden(mass=mass, friction=friction, crush_force=p.crush_per_kg * mass)
        m.body_mass[self.body] = mass
        m.body_inertia[self.body] = _inertia(mass)
        # The solver scales each contact's softness by the bodies' inverse weights, computed when
        # the model was built: recompute them for this mass, or the contacts behave as if the
        # bottle had its nominal mass (a heavy one would sink deeper into the table).
        mujoco.mj_setConst(m, self._scratch)
        m.geom_friction[self.geom, :2] = friction, friction * SPIN_RADIUS
        self.crush_force = p.crush_per_kg * mass
        self.grip_history: deque[float] = deque(maxlen=max(1, int(round(p.crush_window_s / sim.cfg.control_dt))))
        self.lifted_since: float | None = None  # sim time the current lift began
        self.held_since: float | None = None  # sim time the current creditable hold began
        self.pull_state = "off" if self.physical_setting == "pull" else "none"  # off -> on -> done
        self.pull_ref: np.ndarray | None = None  # bottle position in the hand frame when the pull began
        self.pull_peak, self.dislodged = 0.0, False
        if self.pull_state == "off":
            self.pull_k, self.pull_rate = params.draw(rng, p.pull_stiffness), params.draw(rng, p.pull_rate)
            self.pull_after = params.draw(rng, p.pull_after_s)  # a range, as the Param declares, is drawn too
        m.tendon_stiffness[self.spring] = 0.0
        m.tendon_damping[self.spring] = 0.0
        d.mocap_pos[self.mocap] = [x, y, -0.2]
        self.phase = "fly"  # the expert's last phase, for tests and videos

    # ---- state ---------------------------------------------------------------------------------
    def base_height(self, sim) -> float:
        """Height of the bottle's base above the table (m), tilt ignored."""
        return float(sim.data.xpos[self.body][2] - HALF_HEIGHT)

    def in_hand(self, sim) -> np.ndarray:
        """Bottle centre in the hand frame."""
        d = sim.data
        r = d.xmat[sim.ik.hand_body].reshape(3, 3)
        return r.T @ (d.xpos[self.body] - d.xpos[sim.ik.hand_body])

    def touching(self, sim) -> bool:
        """Any hand geom touches the bottle (contact list: the rubric's view)."""
        d = sim.data
        n = d.ncon
        g1, g2 = d.contact.geom1[:n], d.contact.geom2[:n]
        other = np.where(g1 == self.geom, g2, np.where(g2 == self.geom, g1, -1))
        other = other[other >= 0]
        return bool(self.hand_geom[other].any())

    def tilt(self, sim) -> float:
        return float(np.arccos(np.clip(sim.data.xmat[self.body][8], -1, 1)))

    def grip(self, sim) -> float:
        """Total normal force between the hand and the bottle, N."""
        return sim.contact_force(self.hand_geom, [self.geom])

    def pull_force(self, sim) -> float:
        """The spring's tension, N (0 while slack or released), from the hook's and the anchor's
        current positions (the tendon's own length is one physics step old)."""
        m, d = sim.model, sim.data
        length = np.linalg.norm(d.site_xpos[self.hook] - d.mocap_pos[self.mocap])
        return float(m.tendon_stiffness[self.spring] * max(length - m.tendon_lengthspring[self.spring, 1], 0.0))

    # ---- disturbance ---------------------------------------------------------------------------
    def before_step(self, sim):
        if self.pull_state == "none":
            return
        m, d, p = sim.model, sim.data, self.p
        if self.pull_state == "off" and self.lifted_since is not None and sim.time - self.lifted_since >= self.pull_after:
            # Hook the spring on, slack: the anchor starts right below the bottle's hook.
            self.pull_state, self.pull_ref = "on", self.in_hand(sim)
            d.mocap_pos[self.mocap] = d.site_xpos[self.hook] - [0.0, 0.0, SLACK]
            m.tendon_lengthspring[self.spring] = [0.0, SLACK]
            m.tendon_stiffness[self.spring] = self.pull_k
            m.tendon_damping[self.spring] = 0.02 * self.pull_k
        if self.pull_state == "on":
            force = self.pull_force(sim)
            self.pull_peak = max(self.pull_peak, force)
            slip = float(np.linalg.norm(self.in_hand(sim) - self.pull_ref))
            if slip >= p.dislodge_slip or self.base_height(sim) < LIFT or force >= p.pull_max:
                self.pull_state = "done"
                self.dislodged = force < p.pull_max
                m.tendon_stiffness[self.spring] = m.tendon_damping[self.spring] = 0.0
            else:
                d.mocap_pos[self.mocap, 2] -= self.pull_rate * sim.cfg.control_dt

    def pulling(self) -> bool:
        return self.pull_state == "on"

    def calm(self, sim):
        """No pull from now on: the spring is unhooked and never hooks on again."""
        self.pull_state = "none"
        sim.model.tendon_stiffness[self.spring] = sim.model.tendon_damping[self.spring] = 0.0

    # ---- rubric --------------------------------------------------------------------------------
    def evaluate(self, sim):
        t = sim.time
        self.grip_history.append(self.grip(sim))
        grip = float(np.mean(self.grip_history))
        lifted = self.base_height(sim) >= LIFT and self.touching(sim)
        self.lifted_since = (self.lifted_since if self.lifted_since is not None else t) if lifted else None
        creditable = lifted and self.pull_state in ("none", "done")
        self.held_since = (self.held_since if self.held_since is not None else t) if creditable else None
        held = self.held_since is not None and t - self.held_since >= HOLD_S - 1e-9
        credit = 0.5 * (lifted or self.status.rubric.get("lifted", False)) + 0.5 * held
        failure = None
        if grip > self.crush_force:
            failure = f"crushed the bottle: a grip of {grip:.1f} N over its {self.crush_force:.1f} N limit"
        elif self.tilt(sim) > FALLEN_TILT and self.base_height(sim) < STANDING:
            failure = "the bottle fell over"  # this hand cannot stand it up again
        return self.award(credit, success=held and failure is None, failure=failure, lifted=lifted, held=held)

    # ---- expert --------------------------------------------------------------------------------
    def expert(self, sim, blind=None):
        d = sim.data
        rot_goal = hand_side()
        hand_now = d.xmat[sim.ik.hand_body].reshape(3, 3)
        rot = rotate_toward(hand_now, rot_goal, 0.08)
        bottle = d.xpos[self.body].copy()
        base = self.base_height(sim)
        top = bottle[2] + HALF_HEIGHT
        pinch = self.pinch(sim)
        grasp = np.array([bottle[0], bottle[1], bottle[2] - HALF_HEIGHT + GRASP_Z])

        def go(target, s):
            return reach(sim, sim.palm_site, target - rot @ PINCH_LOCAL, _squeeze_posture(s), rot)

        s_now = self._squeeze_now(sim, blind)
        commanded = self._commanded_pinch(sim)
        # The bottle's axis at the pinch point's height, from the pinch point, in the hand frame: a
        # bottle swinging in the pinch stays in it.
        axis = d.xmat[self.body].reshape(3, 3)[:, 2]
        along = float(np.clip((pinch - bottle) @ axis, -HALF_HEIGHT, HALF_HEIGHT))
        rel = hand_now.T @ (bottle + along * axis - pinch)
        in_pinch = np.hypot(rel[0], rel[2]) < PINCH_TOL and abs((pinch - bottle) @ axis) < HALF_HEIGHT
        if in_pinch and s_now > OPEN_S / 2:
            gripped, s = self._grip(sim, s_now, base, blind)
            if gripped:
                self.phase = "lift"
                return go(self._lift_target(sim, commanded, pinch, base), s)
            # Closing: to the grasp height until the pads are near; once they may touch, the arm
            # keeps its targets (or, well below the grasp height, comes up): it never drags the pads
            # down the bottle.
            self.phase = "close"
            hold = step_toward(pinch, grasp, 0.003) if s_now < 0.0 or pinch[2] < grasp[2] - 0.003 else commanded
            return go(hold, s)
        aligned = np.abs(hand_now - rot_goal).max() < 0.1
        lateral = np.linalg.norm((pinch - grasp)[:2])
        if aligned and lateral < DESCEND_TOL and pinch[2] < top + 0.1 and base < STANDING:
            if np.linalg.norm(pinch - grasp) < 0.005:
                self.phase = "close"
                return go(step_toward(pinch, grasp, 0.003), max(s_now, OPEN_S / 2 + 0.01))
            self.phase = "descend"
            return go(step_toward(pinch, grasp, 0.008), OPEN_S)  # straight down onto the bottle, open
        cruise = top + 0.09  # the finger row hangs 7 cm below the pinch point: clear the bottle
        if pinch[2] < top + 0.08 and lateral > 0.015:
            self.phase = "rise"
            return go(step_toward(pinch, np.array([pinch[0], pinch[1], cruise]), 0.012), OPEN_S)
        self.phase = "fly"
        return go(step_toward(pinch, np.array([grasp[0], grasp[1], cruise]), 0.012), OPEN_S)

    def _squeeze_now(self, sim, blind: float | None) -> float:
        """The squeeze the hand is commanded now, read back from its servo targets. Targets that are
        not one of the expert's postures (perturbed, or another policy's) are read, by the full
        expert, from the grip the pads feel: the servos are springs, the grip is GRIP_PER_RAD times
        the squeeze past the joints' actual posture."""
        hand = sim.data.ctrl[N_ARM:sim.qpos_adr.size]
        s, residual = _squeeze_fit(hand)
        if blind is not None or residual <= FIT_TOL:
            return s
        pads = sim.pad_forces()[[PADS["thumb"], PADS["index"]]]
        if pads[:, 2].min() < TOUCH_N:
            return s
        world = np.einsum("kij,kj->ki", sim.data.site_xmat[self.pad_sites].reshape(-1, 3, 3), pads)
        grip = float(np.linalg.norm(world[:, :2], axis=1).sum())
        return _squeeze_fit(sim.data.qpos[sim.qpos_adr[N_ARM:]])[0] + grip / GRIP_PER_RAD

    def pinch(self, sim) -> np.ndarray:
        """The pinch point (where the bottle's axis sits in a grasp), world frame."""
        d = sim.data
        return d.site_xpos[sim.palm_site] + d.xmat[sim.ik.hand_body].reshape(3, 3) @ PINCH_LOCAL

    def _commanded_pinch(self, sim) -> np.ndarray:
        """Where the arm's servo targets put the pinch point (the arm lags them), world frame."""
        ik = sim.ik
        ik.data.qpos[ik.qpos_adr] = sim.data.ctrl[: ik.qpos_adr.size]
        mujoco.mj_kinematics(sim.model, ik.data)
        return ik.data.site_xpos[sim.palm_site] + ik.data.xmat[ik.hand_body].reshape(3, 3) @ PINCH_LOCAL

    def _lift_target(self, sim, commanded: np.ndarray, pinch: np.ndarray, base: float) -> np.ndarray:
        """The pinch point's next target on the way to ``LIFT_TARGET``: the commanded point moves on
        at a speed set by the bottle's height, so the lift starts and stops gently (a jolt spikes
        the grip): slow while the bottle still stands on the table, accelerating at ``LIFT_ACCEL``,
        braking for the commanded point's arrival."""
        to_go = LIFT_TARGET - base - (commanded[2] - pinch[2])
        v = np.sign(to_go) * min(LIFT_SPEED, np.sqrt(2 * BRAKE_ACCEL * abs(to_go)))
        v = min(v, TABLE_SPEED + np.sqrt(2 * LIFT_ACCEL * max(base - WEIGH_TOP, 0.0)))
        z = np.clip(commanded[2] + v * sim.cfg.control_dt, pinch[2] - MAX_LEAD, pinch[2] + MAX_LEAD)
        return np.array([pinch[0], pinch[1], z])

    def _grip(self, sim, s_now: float, base: float, blind: float | None) -> tuple[bool, float]:
        """``(gripped, squeeze to command)`` while the bottle is in the pinch."""
        if blind is not None:
            s = min(blind, s_now + (CLOSE_FAST if s_now < blind + SLOW_FROM else CLOSE_SLOW))
            return s >= blind - 1e-9, s  # closed once the commanded squeeze is reached
        pads = sim.pad_forces()[[PADS["thumb"], PADS["index"]]]  # (2, 3), pad frames
        normal = pads[:, 2]
        standing = sim.contact_force([self.geom], [self.table]) > 0.0  # the table still bears on it
        if standing and normal.min() < TOUCH_N:  # not yet touching on both sides
            return False, s_now + (CLOSE_FAST if s_now < SLOW_FROM else CLOSE_SLOW)
        if standing:  # the hand lifts, the bottle stays: the pads slide up it, more grip
            return True, min(s_now * (1.0 + RAISE) + RAISE_MIN, S_MAX)
        # Off the table the pads carry the bottle: the vertical part of their forces (world frame)
        # is its weight, the horizontal part the grip. The grip goes to WEIGHT_GRIP times the weight.
        world = np.einsum("kij,kj->ki", sim.data.site_xmat[self.pad_sites].reshape(-1, 3, 3), pads)
        weight = abs(float(world[:, 2].sum()))
        grip = float(np.linalg.norm(world[:, :2], axis=1).sum())
        if self.pull_state == "on":  # a pull grows until the bottle gives: resisting it would crush
            return True, s_now
        vel = np.zeros(6)
        mujoco.mj_objectVelocity(sim.model, sim.data, mujoco.mjtObj.mjOBJ_BODY, sim.ik.hand_body, vel, 0)
        target = WEIGHT_GRIP * weight
        # Incipient slip (a low margin over m g / mu) raises the grip, up to GRIP_CAP times the
        # weight; the slip share says so only on the slow weighing lift or with the hand at rest.
        if float(sim.pad_slip()[:2].mean()) > SLIP_HI and (base < WEIGH_TOP or np.linalg.norm(vel[3:]) < STILL):
            target = max(target, min(grip * (1.0 + SLIP_RAISE), GRIP_CAP * weight))
        step = np.clip(GRIP_GAIN * (target - grip), -GRIP_STEP, GRIP_STEP)
        return True, float(np.clip(s_now + step, 0.0, S_MAX))


def _inertia(mass: float) -> np.ndarray:
    """Diagonal inertia (kg m^2) of the bottle: a solid cylinder's transverse moment, and the axial
    moment raised to ``AXIAL_INERTIA_RATIO`` of it (a slim cylinder's own axial moment, 9x smaller,
    let a pinch on the table spin it up and diverge; the grasp depends on mass, shape, friction)."""
    transverse = mass * (3 * RADIUS**2 + (2 * HALF_HEIGHT) ** 2) / 12
    return np.array([transverse, transverse, AXIAL_INERTIA_RATIO * transverse])
