"""Cabinet Retrieval: open a stuck drawer, find the beaker in it by touch, place it on the mat [SPEC 7].

Rubric: 0.5 once the drawer is open (>= 2/3 of its travel); +0.5 once the beaker stands upright on
the table within the mat, released by the hand (the episode then ends). Timeout 120 s. A beaker
that tilts past ``spill_tilt`` has spilled and ends the episode in failure; if the drawer's own
motion spilled it (before the hand ever touched it), the opening stage is lost too (credit 0).

Touch decides the outcome twice:

| stage | hidden (per episode, ``hidden_rng``) | what goes wrong without touch |
|---|---|---|
| open the drawer | the force its catch lets go at (8-30 N) and its sliding friction once free (2-5 N) | a pull below the breakaway never opens it; one above it keeps driving the freed drawer, which slams into its end stop and spills the beaker |
| find the beaker | where the beaker stands along the drawer (8-14 cm behind its front) | the drawer is lined with black felt and the beaker is black: no camera shows it, open or shut |

The window: the full expert ramps its pull (15 N/s) until the fingertip pads feel the drawer give
(they feel much less than the arm pulls with), then pulls what the pads feel, plus or minus a
little to steer the drawer's speed (0.12 m/s, slowing to the stop); the drawer's friction, which no
camera shows, drops out of that pull. A fixed pull, the force-blind expert's, either stays below a
stuck drawer's breakaway (no opening, timeout) or keeps driving the freed drawer, which reaches its
stop faster than a nearly full beaker stands (about 0.4 m/s for this one). The beaker is found by
sweeping the index and middle pads along the drawer at rim height until they touch it.

Physics choices (the paper's real setup matched in spirit rather than copied):
- The stuck drawer is a catch: a joint equality constraint holds it shut until the force it bears
  exceeds the breakaway force (``before_step``), and catches it again when it is pushed shut. A
  held drawer moves alike whatever its hidden forces (its runner friction is zero while held), so
  the first touch shows nothing of them; MuJoCo's friction loss used as stiction let the hook's
  first touch creep the drawer by an amount that depended on it (a camera saw 0.05 mm).
- The arm servos are compliant in this task (15 % of the robot's stiffness, 10 % of its damping,
  a cobot's joint torque limits): a pull is then a force the arm commands through its own
  deflection, and a drawer that breaks free is not held back by a rigid position loop. With the
  robot's stiff servos the arm overpowered any friction blindly.
- The drawer is a solid 1.5 kg drawer 20 cm long with 9 cm walls; the beaker a small (50 mL) one,
  4 cm wide and 8 cm tall, filled to near its rim (it spills at 0.25 rad of tilt). It is small
  enough for a fingertip pinch, the thumb opposed to the index and middle fingers, so that the
  pads and the thumb pad carry it. The handle is a thin (12 mm) bar, hooked by the curled fingers
  clear of the palm, so that the pull loads the fingertip pads alone.

Randomized per episode, visible (``rng``): the cabinet's position (the mat lies beside it).
Hidden (``hidden_rng``): breakaway force, sliding friction, the beaker's place along the drawer
and across it, its mass.

Expert (closed loop: the phase is read from the state each step):
1. Drawer not open: a hook grip on the handle bar (fingers along +x, palm toward +y), then the
   pull of ``_pull_lead`` on the compliant arm until the drawer is nearly fully out.
2. Drawer open: let go, back away, turn fingers down with the palm toward +y and the thumb opposed
   (7 cm behind the index and middle pads, 4.5 cm higher: above the rim), sweep the index and
   middle pads along the drawer's centre line at rim height until they touch the beaker; back off,
   go down in front of it, come forward onto it, close the thumb behind it: a pinch between the
   thumb pad and the index and middle pads.
3. Pinched: lift it over the drawer wall, carry it over the mat, set it down, let go, rise. A
   beaker standing outside the drawer (dropped, or set down off the mat) shows, and is picked up
   again at its pose.
Its memory (reset per episode; a fresh state, e.g. a DAgger query, rebuilds it from what the state
shows and the pads feel): its last pull and the pull the pads felt over the last few steps (one
jolt of the arm is not a give); where the pads felt the beaker, which is invisible (forgotten when
a pad meets its rim on the way down, or the thumb closes on nothing); where it holds while the
thumb closes; whether the beaker is in the pinch.

What the full expert reads: the robot's joint angles and speeds (and, only to start a pull from a
fresh state, its arm servos' setpoints: the arm's deflection); the poses of the drawer (its
opening and speed), the cabinet and the mat; the beaker's pose only where it shows (outside the
drawer or above its walls); the pads' forces (``pad_forces``).
What the force-blind expert reads (``blind`` = its pull force, N): the same, without the pads. It
ramps its pull to the fixed force while the drawer has not moved and holds it after; it takes the
beaker at the middle of its depth range (the prior mean), as neither a camera nor touch tells it
more; it counts a pinch as made once its thumb has swung in, closed onto something and stopped
(and, where the beaker shows, once the beaker sits between the pads).
"""
from __future__ import annotations

import mujoco
import numpy as np

from retouch_rl.envs import params
from retouch_rl.envs.expert_utils import (
    N_ARM,
    OPEN,
    hand_down,
    hand_posture,
    hand_side,
    reach,
    rotate_toward,
    step_toward,
)
from retouch_rl.envs.params import Param
from retouch_rl.envs.robot import ARM_JOINTS
from retouch_rl.envs.spec_utils import WORLD_CONAFFINITY, WORLD_CONTYPE, set_contact
from retouch_rl.envs.tactile import PAD_RADIUS, pad_name
from retouch_rl.envs.task import BlindSweep, Task, register_task
from retouch_rl.schema import FINGERS


def _rot_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


# ---- scene (m, kg) -----------------------------------------------------------------------------
# Cabinet, in its frame: the front face is the plane y = 0, the inside is y > 0.
INNER_HALF_X, DEPTH, INNER_H, WALL = 0.075, 0.22, 0.18, 0.01
# Drawer, in its frame: the front panel's inner face is y = 0, the box runs to y = LENGTH.
PANEL, LENGTH, DRAWER_HALF_X, DRAWER_WALL_H, FLOOR_Z, SIDE_T = 0.01, 0.20, 0.065, 0.09, 0.008, 0.003
DRAWER_MASS = 1.0  # in its floor: a solid drawer, about 1.5 kg in all
TRAVEL = 0.22  # full opening
OPENED = 2.0 / 3.0  # fraction of the travel that counts as open
CATCH_AT = 0.0005  # pushed back this near shut, the catch holds the drawer again
HANDLE_R, HANDLE_HALF, HANDLE_Z, STANDOFF = 0.006, 0.06, 0.10, 0.045  # vertical bar, its posts' length
BEAKER_R, BEAKER_HALF = 0.02, 0.04
CABINET_XY = ((0.53, 0.57), (0.06, 0.10))
MAT_XY, MAT_R = (0.17, -0.12), 0.05  # the mat's centre from the cabinet's origin; its radius
WOOD, FRONT_WOOD, METAL = (0.55, 0.42, 0.3, 1.0), (0.62, 0.5, 0.36, 1.0), (0.75, 0.75, 0.78, 1.0)
FELT = (0.0, 0.0, 0.0, 1.0)

# ---- arm servos in this task -------------------------------------------------------------------
ARM_TORQUE = (150.0, 150.0, 150.0, 28.0, 28.0, 28.0)  # N m, a 5 kg-payload cobot's joint limits
ARM_KP_SCALE, ARM_DAMPING_SCALE = 0.15, 0.1  # of the robot's default servo gains and joint damping
# Along the pull (y) at the handle, measured on this model: arm and hooked fingers in series.
PULL_STIFFNESS, ARM_DAMPING_Y = 700.0, 23.0  # N/m, N s/m

# ---- expert: the drawer ------------------------------------------------------------------------
# Where the handle bar sits in the hand frame (x palmar, z along the fingers) in the hook grip.
HOOK = np.array([0.028, 0.0, 0.105])
GRASP_LOCAL = np.array([0.042, 0.0, 0.09])  # the grasp site in the hand frame
# Each finger curled until its pad meets the bar's far side (fitted on the hand's kinematics),
# a little more so that the servos hold the pads on the bar.
HOOK_CLOSE = hand_posture(index_mcp=1.5, index_pip=1.8, middle_mcp=1.52, middle_pip=1.8,
                          ring_mcp=1.5, ring_pip=1.8, little_mcp=1.48, little_pip=1.5)
APPROACH_Y = -0.07  # the hand comes to the handle from this far in front of it
RAMP = 0.3  # N per control step (15 N/s) while the drawer sticks
TAKE_UP = 3.0  # N: below this the arm is only taking up the hook's slack
GIVE = 0.7  # the drawer gave way when the pads feel less than this share of the arm's pull
SLIDE_SPEED = 0.12  # m/s, the full expert's drawer speed, slowing over the last 6 cm
SPEED_STEP = 0.08  # m/s: the speed error the pull steers by is clipped to this (gentle changes)
MAX_RISE = 2.0  # N per step: the sliding pull rises no faster (a jolt felt must not yank)
MOVING = 0.02  # m/s: the drawer moves
STUCK = 0.002  # m: opened less than this, the drawer has not broken free
FELT_MEMORY = 0.5  # the felt pull is smoothed over a few steps (one jolted step is not a give)
OPEN_GOAL = TRAVEL - 0.008  # the expert pulls the drawer this far
REACH_IN = TRAVEL - 0.03  # open this far, the whole drawer is out of the carcass

# ---- expert: the beaker ------------------------------------------------------------------------
_CURL = dict(ring_mcp=1.6, ring_pip=1.8, little_mcp=1.6, little_pip=1.8)
# Fingers down, index and middle straight, thumb opposed 7 cm behind them and 4.5 cm higher, swung
# to its limit so that it faces the midpoint of the index and middle pads (within 4 mm).
PROBE = hand_posture(thumb_rot=1.7, thumb_mcp=-0.2, index_mcp=-0.2, middle_mcp=-0.2, **_CURL)
PINCH = hand_posture(thumb_rot=1.7, thumb_mcp=0.6, index_mcp=-0.2, middle_mcp=-0.2, **_CURL)
THUMB_ROT, THUMB_MCP = N_ARM, N_ARM + 1  # indices of thumb_rot and thumb_mcp in the (18,) joints
THUMB_IN = 0.05  # rad: the thumb has closed this far onto the beaker (it meets it at about 0.1)
PROBE_PITCH = 0.25  # rad: fingertips tilted toward +y, so that the pads lead and face the beaker
PROBE_ROT = _rot_x(PROBE_PITCH) @ hand_down(-np.pi / 2)  # palm toward +y, index side toward +x
RIM_DIP = 0.004  # the probing pads sweep this far below the rim: they meet its front edge
SWEEP_START, SWEEP_END, SWEEP_STEP = 0.04, 0.02, 0.0012  # from the front / back wall; m per step
PINCH_Z = 0.025  # the probing pads pinch this high above the beaker's base (the thumb 1 cm below its rim)
Z_TOL = 0.008  # m: down at the pinch height, within the arm's jitter
BACK_OFF, FORWARD = 0.006, 0.004  # back off the felt rim, then come forward past it onto the side
TOUCH, HOLD = 0.2, 0.5  # N on a pad: a touch; a pinch when the thumb and a probing pad both feel it
RELEASED = 0.05  # N on the thumb pad: below it, a held beaker has left the pinch
CLEAR_Z = INNER_H + 0.03  # the probing pads this high pass over the drawer front
CARRY_Z = FLOOR_Z + DRAWER_WALL_H + 0.03  # the carried beaker's base clears the drawer wall


@register_task
class CabinetRetrieval(Task):
    name = "CabinetRetrieval"
    instruction = "open the drawer, take out the beaker and put it on the mat"
    settings = ("standard",)
    timeout_s = 120.0
    params = {
        "standard": {
            "stiction": Param((8.0, 30.0), "breakaway force: the pull at which the stuck drawer's catch "
                              "lets go, hidden (N)", minimum=0.0),
            "sliding": Param((2.0, 5.0), "the drawer's sliding friction once free, hidden (N)", minimum=0.0),
            "beaker_depth": Param((0.08, 0.14), "the beaker's centre behind the drawer front, hidden (m); "
                                  "the pinch fits 0.08-0.14 (the palm clears the front, the thumb the "
                                  "back wall)", minimum=0.08),
            "beaker_x": Param((-0.005, 0.005), "the beaker's centre beside the drawer's centre line, "
                              "hidden (m)"),
            "beaker_mass": Param((0.05, 0.15), "the beaker's mass with its contents, hidden (kg)", minimum=0.01),
            "spill_tilt": Param(0.25, "tilt at which the (nearly full) beaker spills (rad)", minimum=0.05),
        },
    }
    blind = BlindSweep("pull_force", "N", (6.0, 9.0, 12.0, 15.0, 18.0, 22.0, 26.0, 30.0, 35.0),
                       "the fixed force the arm pulls the handle with (ramped up while the drawer sticks)")

    # ---- model ---------------------------------------------------------------------------------
    def build(self, spec, cfg):
        # The implicit integrator keeps the Coriolis terms' derivatives, which implicitfast drops:
        # a knocked-over beaker rolling and spinning can diverge under implicitfast.
        spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICIT
        for k, name in enumerate(ARM_JOINTS):
            act = spec.actuator(name)
            act.set_to_position(kp=float(act.gainprm[0]) * ARM_KP_SCALE)
            act.forcerange = [-ARM_TORQUE[k], ARM_TORQUE[k]]
            joint = spec.joint(name)
            joint.damping = [float(joint.damping[0]) * ARM_DAMPING_SCALE, 0.0, 0.0]
        # Black felt without highlights renders pure black: a black beaker on it shows to no camera.
        spec.add_material(name="felt", rgba=list(FELT), specular=0.0, shininess=0.0, reflectance=0.0)
        cab = spec.worldbody.add_body(name="cabinet", pos=[0.55, 0.08, 0.0])
        x_out = INNER_HALF_X + WALL
        for name, half, pos in (
            ("left", (WALL / 2, DEPTH / 2, INNER_H / 2), (-INNER_HALF_X - WALL / 2, DEPTH / 2, INNER_H / 2)),
            ("right", (WALL / 2, DEPTH / 2, INNER_H / 2), (INNER_HALF_X + WALL / 2, DEPTH / 2, INNER_H / 2)),
            ("back", (x_out, WALL / 2, INNER_H / 2), (0, DEPTH + WALL / 2, INNER_H / 2)),
            ("top", (x_out, (DEPTH + WALL) / 2, 0.0075), (0, (DEPTH + WALL) / 2, INNER_H + 0.0075)),
        ):
            _box(cab, cfg, f"cabinet_{name}", half, pos, WOOD)
        self._build_drawer(cab.add_body(name="drawer"), cfg)
        spec.add_exclude(bodyname1="cabinet", bodyname2="drawer")  # the drawer runs inside its carcass
        # The catch: holds the shut drawer at 0 (the same whatever its breakaway force) until the
        # force it bears exceeds that force (``before_step``).
        catch = spec.add_equality(name="drawer_catch", type=mujoco.mjtEq.mjEQ_JOINT, name1="drawer")
        catch.solref = [2 * cfg.timestep, 1.0]
        beaker = spec.worldbody.add_body(name="beaker", pos=[0.55, 0.18, FLOOR_Z + BEAKER_HALF])
        beaker.add_freejoint(name="beaker")
        g = beaker.add_geom(name="beaker", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[BEAKER_R, BEAKER_HALF, 0],
                            rgba=list(FELT), material="felt", mass=0.1)
        set_contact(g, cfg, contype=WORLD_CONTYPE, conaffinity=WORLD_CONAFFINITY | 2 | 4, condim=4)
        mat = spec.worldbody.add_body(name="mat", pos=[0.7, 0.0, 0.0])
        mat.add_geom(name="mat", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[MAT_R, 0.0005, 0], pos=[0, 0, 0.0005],
                     rgba=[0.2, 0.6, 0.3, 1], contype=0, conaffinity=0, mass=0.0)

    def _build_drawer(self, drawer, cfg):
        drawer.add_joint(name="drawer", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, -1, 0], range=[0, TRAVEL])
        panel_h = INNER_H - 0.004
        _box(drawer, cfg, "drawer_front", (INNER_HALF_X - 0.002, PANEL / 2, panel_h / 2),
             (0, -PANEL / 2, 0.002 + panel_h / 2), FRONT_WOOD, mass=0.3)
        drawer.add_geom(name="drawer_liner", type=mujoco.mjtGeom.mjGEOM_BOX,  # felt on the panel's inside
                        size=[DRAWER_HALF_X, 0.0005, DRAWER_WALL_H / 2], pos=[0, 0.0005, FLOOR_Z + DRAWER_WALL_H / 2],
                        rgba=list(FELT), material="felt", contype=0, conaffinity=0, mass=0.0)
        _box(drawer, cfg, "drawer_floor", (DRAWER_HALF_X, LENGTH / 2, (FLOOR_Z - 0.002) / 2),
             (0, LENGTH / 2, 0.002 + (FLOOR_Z - 0.002) / 2), FELT, mass=DRAWER_MASS, material="felt")
        wall_z = FLOOR_Z + DRAWER_WALL_H / 2
        for s in (-1, 1):
            _box(drawer, cfg, f"drawer_side_{'lr'[s > 0]}", (SIDE_T, LENGTH / 2, DRAWER_WALL_H / 2),
                 (s * DRAWER_HALF_X, LENGTH / 2, wall_z), FELT, mass=0.03, material="felt")
        _box(drawer, cfg, "drawer_back", (DRAWER_HALF_X, SIDE_T, DRAWER_WALL_H / 2), (0, LENGTH, wall_z), FELT,
             mass=0.03, material="felt")
        handle_y = -PANEL - STANDOFF
        h = drawer.add_geom(name="drawer_handle", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                            size=[HANDLE_R, HANDLE_HALF, 0], pos=[0, handle_y, HANDLE_Z], rgba=list(METAL), mass=0.05)
        set_contact(h, cfg, contype=WORLD_CONTYPE, conaffinity=WORLD_CONAFFINITY | 2 | 4, condim=4)
        for s in (-1, 1):
            _box(drawer, cfg, f"drawer_post_{'bt'[s > 0]}", (0.006, STANDOFF / 2, 0.006),
                 (0, -PANEL - STANDOFF / 2, HANDLE_Z + s * (HANDLE_HALF - 0.006)), METAL, mass=0.01)
        drawer.add_site(name="drawer_handle", pos=[0, handle_y, HANDLE_Z], size=[0.003, 0, 0], group=5)

    def bind(self, sim):
        m = sim.model
        self.cabinet = sim.body_id("cabinet")
        self.drawer = sim.body_id("drawer")
        joint = sim.joint_id("drawer")
        self.dq_adr = int(m.jnt_qposadr[joint])
        self.dof = int(m.jnt_dofadr[joint])
        self.catch = int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_EQUALITY, "drawer_catch"))
        self.handle_site = sim.site_id("drawer_handle")
        self.handle_geom = sim.geom_id("drawer_handle")
        self.beaker = sim.body_id("beaker")
        self.beaker_geom = sim.geom_id("beaker")
        self.qadr = int(m.jnt_qposadr[sim.joint_id("beaker")])
        self.mat = sim.body_id("mat")
        self.table = sim.geom_id("table")
        self.inertia_per_kg = m.body_inertia[self.beaker] / m.body_mass[self.beaker]
        hand_bodies = [b for b in sim._robot_bodies() if b >= m.body("hand").id]
        self.hand_geom = np.isin(m.geom_bodyid, hand_bodies)  # (ngeom,) the hand's geoms
        self.pad_geom = np.array([sim.geom_id(pad_name(f)) for f in FINGERS])
        self.pad_site = np.array([sim.site_id(f"{pad_name(f)}_frame") for f in FINGERS])
        self._jac = np.zeros((3, m.nv))
        self.probe_local = self._probe_local(sim)

    def _probe_local(self, sim) -> np.ndarray:
        """The probing point (midway between the index and middle pads, in the ``PROBE`` posture)
        in the hand frame, from the palm site (m)."""
        m = sim.model
        d = mujoco.MjData(m)
        d.qpos[sim.qpos_adr[N_ARM:]] = PROBE
        mujoco.mj_kinematics(m, d)
        hand = sim.ik.hand_body
        probe = d.geom_xpos[self.pad_geom[1:3]].mean(0)
        return d.xmat[hand].reshape(3, 3).T @ (probe - d.site_xpos[sim.palm_site])

    def reset(self, sim, rng):
        super().reset(sim, rng)
        m, d, p, h = sim.model, sim.data, self.p, self.hidden_rng
        cx, cy = rng.uniform(*CABINET_XY[0]), rng.uniform(*CABINET_XY[1])
        m.body_pos[self.cabinet] = [cx, cy, 0.0]
        m.body_pos[self.mat] = [cx + MAT_XY[0], cy + MAT_XY[1], 0.0]
        d.qpos[self.dq_adr] = 0.0
        self.stiction = params.draw(h, p.stiction)
        self.sliding = params.draw(h, p.sliding)
        bx, depth = params.draw(h, p.beaker_x), params.draw(h, p.beaker_depth)
        d.qpos[self.qadr: self.qadr + 7] = [cx + bx, cy + depth, FLOOR_Z + BEAKER_HALF, 1, 0, 0, 0]
        mass = params.draw(h, p.beaker_mass)
        m.body_mass[self.beaker] = mass
        m.body_inertia[self.beaker] = self.inertia_per_kg * mass
        self.set_hidden(stiction=self.stiction, sliding=self.sliding, beaker_x=bx, beaker_depth=depth,
                        beaker_mass=mass)
        self.touched = False  # the hand has touched the beaker this episode (the rubric's spill rule)
        # The expert's memory: its last pull (N), the pull the pads felt (N, smoothed over a few
        # steps), where the pads felt the beaker (drawer frame y, m). None: not known (a fresh
        # state, e.g. a DAgger query: it is rebuilt from what the state shows and the pads feel).
        self._pull: float | None = None
        self._felt: float | None = None
        self._felt_at: float | None = None
        self._close_at: np.ndarray | None = None  # where the probing pads hold while the thumb closes
        self._holding = False  # the beaker is in the pinch
        self._catch(sim, True)

    def before_step(self, sim):
        """The catch lets go once it bears more than the breakaway force, and catches again when
        the drawer is pushed shut."""
        d = sim.data
        if d.eq_active[self.catch]:
            if self.catch_force(sim) > self.stiction:
                self._catch(sim, False)
        elif self.opening(sim) < CATCH_AT and d.qvel[self.dof] <= 0.0:
            self._catch(sim, True)

    def _catch(self, sim, hold: bool) -> None:
        """Engage or release the catch. Held, the runner's friction plays no part (it is set to
        zero, so that a held drawer moves alike whatever its hidden friction)."""
        sim.data.eq_active[self.catch] = int(hold)
        sim.model.dof_frictionloss[self.dof] = 0.0 if hold else self.sliding

    def catch_force(self, sim) -> float:
        """The force the catch holds the drawer shut with (N; 0 once it has let go)."""
        d = sim.data
        n = d.nefc
        rows = (d.efc_type[:n] == mujoco.mjtConstraint.mjCNSTR_EQUALITY) & (d.efc_id[:n] == self.catch)
        return float(np.abs(d.efc_force[:n][rows]).sum())

    # ---- state ---------------------------------------------------------------------------------
    def opening(self, sim) -> float:
        """Drawer opening, m (0 shut, ``TRAVEL`` fully out)."""
        return float(sim.data.qpos[self.dq_adr])

    def front(self, sim) -> np.ndarray:
        """The drawer's front inner face at its centre, at floor level (world, m)."""
        return sim.data.xpos[self.drawer] + [0.0, 0.0, FLOOR_Z]

    def base_height(self, sim) -> float:
        return float(sim.data.xpos[self.beaker][2] - BEAKER_HALF)

    def tilt(self, sim) -> float:
        return float(np.arccos(np.clip(sim.data.xmat[self.beaker][8], -1, 1)))

    def _touching(self, sim, geom: int) -> tuple[int, bool]:
        """(distinct hand bodies touching ``geom``, whether the table touches it): the rubric's."""
        d, m = sim.data, sim.model
        n = d.ncon
        g1, g2 = d.contact.geom1[:n], d.contact.geom2[:n]
        other = np.where(g1 == geom, g2, np.where(g2 == geom, g1, -1))
        other = other[other >= 0]
        hand = other[self.hand_geom[other]]
        return len(set(m.geom_bodyid[hand].tolist())), bool((other == self.table).any())

    def on_mat(self, sim) -> bool:
        """Upright on the table, within the mat, not touched by the hand."""
        hand, table = self._touching(sim, self.beaker_geom)
        dist = np.linalg.norm(sim.data.xpos[self.beaker][:2] - sim.data.xpos[self.mat][:2])
        return bool(table and hand == 0 and self.tilt(sim) < 0.2 and dist < MAT_R and self.base_height(sim) < 0.005)

    def beaker_shows(self, sim) -> bool:
        """Out of the black drawer (above its walls or off its footprint) the beaker shows."""
        rel = sim.data.xpos[self.beaker] - self.front(sim)
        inside = abs(rel[0]) < DRAWER_HALF_X + BEAKER_R and -0.01 < rel[1] < LENGTH + 0.01
        return bool(not inside or self.base_height(sim) > FLOOR_Z + DRAWER_WALL_H)

    # ---- rubric --------------------------------------------------------------------------------
    def evaluate(self, sim):
        self.touched = self.touched or self._touching(sim, self.beaker_geom)[0] > 0
        opened = self.opening(sim) >= OPENED * TRAVEL
        if self.tilt(sim) > self.p.spill_tilt:
            if not self.touched:
                return self.award(0.0, failure="the drawer lurched and spilled the beaker", keep_best=False,
                                  opened=False, placed=False)
            return self.award(0.0, failure="the beaker spilled", opened=opened, placed=False)
        placed = self.on_mat(sim)
        return self.award(0.5 * opened + 0.5 * placed, success=placed, opened=opened, placed=placed)

    # ---- touch ---------------------------------------------------------------------------------
    def pull_felt(self, sim) -> float:
        """The handle's pull on the fingertip pads along the drawer's opening direction (N)."""
        rot = sim.data.site_xmat[self.pad_site].reshape(-1, 3, 3)
        world = np.einsum("pij,pj->pi", rot, sim.pad_forces())  # (5, 3) force on each pad
        return float(world[:, 1].sum())

    def arm_lead(self, sim) -> float:
        """How far the arm servos' setpoints lead the grasp site along the pull (-y), m: the arm's
        own deflection, which times its stiffness is the force it pulls with."""
        m, d = sim.model, sim.data
        mujoco.mj_jacSite(m, d, self._jac, None, sim.grasp_site)
        dq = d.ctrl[:N_ARM] - d.qpos[sim.qpos_adr[:N_ARM]]
        return float(-(self._jac[:, sim.dof_adr[:N_ARM]] @ dq)[1])

    def probe_point(self, sim) -> np.ndarray:
        """The probing point (world, m): the palm plus the fixed offset of the index and middle pads."""
        d = sim.data
        return d.site_xpos[sim.palm_site] + d.xmat[sim.ik.hand_body].reshape(3, 3) @ self.probe_local

    def probe_touch(self, sim, blind) -> bool:
        """The index or middle pad feels something; blind: the probe reached the middle of the
        beaker's depth range (where it stands on average)."""
        if blind is None:
            return bool(np.linalg.norm(sim.pad_forces()[1:3], axis=1).max() > TOUCH)
        nominal = self.front(sim)[1] + float(np.mean(self.p.beaker_depth)) - BEAKER_R - PAD_RADIUS
        return bool(self.probe_point(sim)[1] >= nominal - 0.002)

    def pinched(self, sim, blind) -> bool:
        """Thumb and a probing pad both press on something; blind: the thumb has come in and stopped
        (on something) and, where the beaker shows, the beaker sits between the pads."""
        if blind is None:
            f = np.linalg.norm(sim.pad_forces(), axis=1)
            return bool(f[0] > HOLD and f[1:3].max() > HOLD)
        q = sim.proprio
        opposed = q[THUMB_ROT] > PROBE[THUMB_ROT - N_ARM] - 0.2
        closed = opposed and q[THUMB_MCP] > THUMB_IN and abs(sim.qvel[THUMB_MCP]) < 0.1
        if not self.beaker_shows(sim):
            return bool(closed)
        between = 0.5 * (sim.data.geom_xpos[self.pad_geom[0]] + self.probe_point(sim))
        return bool(closed and np.linalg.norm(sim.data.xpos[self.beaker] - between) < 0.03)

    def thumb_free(self, sim, blind) -> bool:
        """The thumb closed all the way without meeting anything (blind: it cannot tell)."""
        closed = sim.proprio[THUMB_MCP] > PINCH[THUMB_MCP - N_ARM] - 0.03
        return bool(closed and blind is None and np.linalg.norm(sim.pad_forces()[0]) < HOLD)

    # ---- expert --------------------------------------------------------------------------------
    def holding(self, sim, blind) -> bool:
        """The beaker is in the pinch: it was pinched, and since then the thumb has stayed closed
        and (full expert) kept feeling it. A grip that is still building does not count as lost."""
        if self.pinched(sim, blind):
            self._holding = True
        elif self._holding:
            closed = sim.proprio[THUMB_MCP] > THUMB_IN
            felt = blind is not None or np.linalg.norm(sim.pad_forces()[0]) > RELEASED
            self._holding = bool(closed and felt)
        return self._holding

    def expert(self, sim, blind=None):
        if self.holding(sim, blind) and self.probe_point(sim)[2] > self.front(sim)[2] + 0.01:
            return self._carry(sim)
        if self.beaker_shows(sim) and self.tilt(sim) < 0.2:
            return self._beaker_outside(sim, blind)
        if self.opening(sim) < (OPEN_GOAL if self.handle_held(sim) else REACH_IN):
            return self._open_drawer(sim, blind)
        return self._take_beaker(sim, blind)

    # -- the drawer
    def _in_hand(self, sim, pos) -> np.ndarray:
        d = sim.data
        return d.xmat[sim.ik.hand_body].reshape(3, 3).T @ (pos - d.xpos[sim.ik.hand_body])

    def handle_held(self, sim) -> bool:
        """The fingers are curled round the bar, which sits in the hook (poses only)."""
        rel = self._in_hand(sim, sim.data.site_xpos[self.handle_site]) - HOOK
        closed = sim.proprio[N_ARM + 4:].mean() > 0.7
        return bool(closed and -0.015 < rel[0] < 0.025 and abs(rel[1]) < 0.04 and abs(rel[2]) < 0.03)

    def _open_drawer(self, sim, blind):
        d = sim.data
        g = d.site_xpos[sim.grasp_site].copy()
        rot = rotate_toward(d.xmat[sim.ik.hand_body].reshape(3, 3), hand_side(), 0.08)
        if self.handle_held(sim):
            return reach(sim, sim.grasp_site, g + [0.0, -self._pull_lead(sim, blind), 0.0], HOOK_CLOSE, rot)
        self._pull = self._felt = None
        grasp = d.site_xpos[self.handle_site] + hand_side() @ (GRASP_LOCAL - HOOK)
        pre = grasp + [0.0, APPROACH_Y, 0.0]
        return self._side_approach(sim, g, grasp, pre, pre + [0.0, 0.0, 0.04], rot)

    def _pull_lead(self, sim, blind) -> float:
        """The arm's lead (m) for this step's pull. While the drawer sticks the pull ramps up from
        the last one; blind, up to its fixed force, held once the drawer moves. Else, once the pads
        feel much less than the arm pulls with (the drawer gave way) or the drawer slides: pull what
        the pads feel, plus or minus a little to steer its speed."""
        speed = max(float(sim.data.qvel[self.dof]), 0.0)
        left = TRAVEL - self.opening(sim)
        target = float(np.clip(2.0 * (left - 0.005), 0.0, SLIDE_SPEED))  # slowing over the last 6 cm
        # The setpoint moves with the drawer: it cancels the arm's damping and keeps the lead. A hook
        # cannot brake (the bar would cross to the palm and stop dead): a drawer running too fast
        # is slowed by its own friction, the pull easing off.
        follow = speed * (ARM_DAMPING_Y / PULL_STIFFNESS + sim.cfg.control_dt)
        stuck = self.opening(sim) < STUCK  # it has not moved yet (what a camera sees)
        if self._pull is None:  # a fresh state (or a DAgger query): start from the arm's deflection
            self._pull = PULL_STIFFNESS * max(self.arm_lead(sim), 0.0)
        if blind is not None:
            self._pull = min(self._pull + RAMP, blind) if stuck else blind
            return self._pull / PULL_STIFFNESS + follow
        felt = self.pull_felt(sim)
        self._felt = felt if self._felt is None else FELT_MEMORY * self._felt + (1.0 - FELT_MEMORY) * felt
        # A give: the pads feel much less than the arm pulls with, while the drawer moves (a jolt
        # of the arm alone does not move it), or for a few steps running.
        dropped = felt < GIVE * self._pull and speed > MOVING
        gave = self._pull > TAKE_UP and (dropped or self._felt < GIVE * self._pull)
        if gave:
            self._felt = min(self._felt, felt)
        if stuck and not gave:
            force = self._pull + RAMP
        else:
            # Pulling what the pads feel leaves the hand to accelerate by ``steer`` alone: the
            # drawer's friction, which no camera shows, drops out.
            steer = ARM_DAMPING_Y * np.clip(target - speed, -SPEED_STEP, SPEED_STEP)
            force = self._felt + steer
            if not gave:
                force = min(force, self._pull + MAX_RISE)
        self._pull = max(force, 0.0)
        return self._pull / PULL_STIFFNESS + follow

    def _side_approach(self, sim, g, grasp, pre, above, rot):
        """Open hand to ``above``, down to ``pre``, in onto ``grasp``; then close the hook."""
        site = sim.grasp_site
        aligned = np.abs(sim.data.xmat[sim.ik.hand_body].reshape(3, 3) - hand_side()).max() < 0.15
        if np.linalg.norm(g - grasp) < 0.008:
            return reach(sim, site, grasp, HOOK_CLOSE, rot)
        if self._over_cabinet(sim, g):  # e.g. a DAgger state: rise clear of the carcass, then leave it
            goal = np.array([g[0], g[1], CLEAR_Z + 0.07]) if g[2] < CLEAR_Z + 0.06 else \
                np.array([above[0], above[1], CLEAR_Z + 0.07])
            return reach(sim, site, step_toward(g, goal, 0.012), OPEN, rot)
        fingers_open = np.abs(sim.proprio[N_ARM:] - OPEN).max() < 0.3
        # Generous corridors: the compliant arm lags its setpoint, and a phase must not flicker.
        if aligned and fingers_open and _near_segment(g, pre, grasp, 0.02):
            return reach(sim, site, step_toward(g, grasp, 0.004), OPEN, rot)
        if aligned and fingers_open and _near_segment(g, above, pre, 0.025):
            return reach(sim, site, step_toward(g, pre, 0.008), OPEN, rot)
        if not fingers_open:  # let go first, where the hand is
            return reach(sim, site, g, OPEN, rot)
        low = g[2] < above[2] - 0.02 and np.linalg.norm((g - above)[:2]) > 0.02
        goal = np.array([g[0], g[1], above[2]]) if low else above
        return reach(sim, site, step_toward(g, goal, 0.012), OPEN, rot)

    def _over_cabinet(self, sim, g) -> bool:
        """The hand is above the carcass, low enough that moving could hit its top."""
        c = sim.data.xpos[self.cabinet]
        x_overlap = g[0] - 0.12 < c[0] + INNER_HALF_X + WALL and g[0] + 0.1 > c[0] - INNER_HALF_X - WALL
        return bool(x_overlap and g[1] > c[1] - 0.03 and g[2] > INNER_H - 0.05)

    # -- the beaker
    def _reach_probe(self, sim, target, hand, max_step):
        """Move the probing point toward ``target`` by at most ``max_step``, turning to ``PROBE_ROT``."""
        d = sim.data
        rot = rotate_toward(d.xmat[sim.ik.hand_body].reshape(3, 3), PROBE_ROT, 0.1)
        probe = self.probe_point(sim)
        palm_goal = d.site_xpos[sim.palm_site] + step_toward(probe, target, max_step) - probe
        return reach(sim, sim.palm_site, palm_goal, hand, rot)

    def _aligned(self, sim) -> bool:
        return bool(np.abs(sim.data.xmat[sim.ik.hand_body].reshape(3, 3) - PROBE_ROT).max() < 0.2)

    def _take_beaker(self, sim, blind):
        """Sweep the probing pads along the drawer at rim height until they touch the beaker;
        back off, go down in front of it, come forward onto its side, pinch it."""
        front = self.front(sim)
        probe = self.probe_point(sim)
        rim = front[2] + 2 * BEAKER_HALF
        sweep_z = rim - RIM_DIP
        start = np.array([front[0], front[1] + SWEEP_START, sweep_z])
        end_y = front[1] + LENGTH - SWEEP_END
        inside = self._aligned(sim) and abs(probe[0] - front[0]) < 0.03 and \
            front[1] + 0.02 < probe[1] < end_y + 0.02 and probe[2] < rim + 0.02
        if not inside:
            self._felt_at = None if probe[2] > CLEAR_Z - 0.02 else self._felt_at
            return self._to_point(sim, start)
        if self._felt_at is None:
            if self.probe_touch(sim, blind):
                self._felt_at = probe[1] - front[1]
            elif probe[1] >= end_y:  # swept the whole drawer without a touch: over again
                return self._reach_probe(sim, np.array([probe[0], probe[1], CLEAR_Z]), PROBE, 0.01)
            elif probe[2] < sweep_z - 0.006:
                return self._reach_probe(sim, np.array([probe[0], probe[1], sweep_z]), PROBE, 0.006)
            else:  # along the centre line, at the sweep height
                ahead = np.array([front[0], min(probe[1] + SWEEP_STEP, end_y), sweep_z])
                return self._reach_probe(sim, ahead, PROBE, 0.004)
        return self._pinch_at(sim, blind, front[0], front[1] + self._felt_at, front[2], sweep_z)

    def _pinch_at(self, sim, blind, x, near_y, floor_z, up_z):
        """Pinch a beaker whose near side the probing pads met at ``near_y`` (standing on
        ``floor_z``): back off, go down in front of it, come forward onto it, then hold that place
        while the thumb closes. If the thumb closes on nothing, forget the beaker, rise to ``up_z``."""
        probe = self.probe_point(sim)
        grasp_z = floor_z + PINCH_Z
        if self._close_at is not None:
            if self.thumb_free(sim, blind):
                self._close_at = self._felt_at = None
                return self._reach_probe(sim, np.array([probe[0], probe[1], up_z]), PROBE, 0.006)
            return self._reach_probe(sim, self._close_at, PINCH, 0.003)
        if probe[2] > grasp_z + Z_TOL:
            if probe[1] > near_y - BACK_OFF + 0.003:
                return self._reach_probe(sim, np.array([x, near_y - BACK_OFF, probe[2]]), PROBE, 0.003)
            if blind is None and np.linalg.norm(sim.pad_forces()[:3], axis=1).max() > TOUCH:
                # Going down in front of the beaker, nothing should touch: a pad on its rim means
                # it is not where it was felt. Forget it; sweep again from the sweep height.
                self._felt_at = None
                return self._reach_probe(sim, np.array([probe[0], probe[1] - 0.01, up_z]), PROBE, 0.006)
            return self._reach_probe(sim, np.array([x, near_y - BACK_OFF, grasp_z]), PROBE, 0.005)
        felt = blind is None and self.probe_touch(sim, None)
        if felt or probe[1] >= near_y + FORWARD - 0.003:  # (the compliant arm settles short)
            self._close_at = np.array([x, probe[1], grasp_z])
            return self._reach_probe(sim, self._close_at, PINCH, 0.003)
        return self._reach_probe(sim, np.array([x, near_y + FORWARD, grasp_z]), PROBE, 0.002)

    def _to_point(self, sim, target):
        """From wherever the hand is, to the probing point ``target``: let go of the handle and
        back away from it, rise clear of the drawer front, turn fingers down over ``target``,
        go down onto it."""
        d = sim.data
        if self._near_handle(sim):
            g = d.site_xpos[sim.grasp_site]
            rot = d.xmat[sim.ik.hand_body].reshape(3, 3)
            if np.abs(sim.proprio[N_ARM:] - OPEN).max() > 0.3:
                return reach(sim, sim.grasp_site, g, OPEN, rot)
            return reach(sim, sim.grasp_site, step_toward(g, g + [0.0, -0.1, 0.03], 0.01), OPEN, rot)
        probe = self.probe_point(sim)
        over = np.linalg.norm(probe[:2] - target[:2]) < 0.015
        if over and self._aligned(sim):
            return self._reach_probe(sim, target, PROBE, 0.008)
        if probe[2] < CLEAR_Z - 0.01 and not over:
            return self._reach_probe(sim, np.array([probe[0], probe[1], CLEAR_Z]), PROBE, 0.01)
        return self._reach_probe(sim, np.array([target[0], target[1], CLEAR_Z]), PROBE, 0.012)

    def _near_handle(self, sim) -> bool:
        """The hand is still at the handle (turning there, its fingers could catch the bar)."""
        g = sim.data.site_xpos[sim.grasp_site]
        return bool(np.linalg.norm(g - sim.data.site_xpos[self.handle_site]) < 0.07)

    def _beaker_outside(self, sim, blind):
        """A beaker that shows and stands: on the mat, let go and rise; elsewhere, pick it up."""
        d = sim.data
        beaker = d.xpos[self.beaker]
        probe = self.probe_point(sim)
        base = beaker[2] - BEAKER_HALF
        if np.linalg.norm(beaker[:2] - d.xpos[self.mat][:2]) < MAT_R and base < 0.005:
            return self._reach_probe(sim, np.array([probe[0], probe[1] - 0.01, CARRY_Z + 0.05]), PROBE, 0.006)
        near_y = beaker[1] - BEAKER_R - PAD_RADIUS
        if np.linalg.norm(probe[:2] - [beaker[0], near_y]) > 0.02 and probe[2] > base + PINCH_Z + 0.004:
            return self._to_point(sim, np.array([beaker[0], near_y - BACK_OFF, base + 2 * BEAKER_HALF + 0.01]))
        return self._pinch_at(sim, blind, beaker[0], near_y, base, base + 2 * BEAKER_HALF + 0.01)

    def _carry(self, sim):
        """Lift the pinched beaker over the drawer wall, carry it over the mat, set it down, let go."""
        self._close_at = self._felt_at = None
        d = sim.data
        probe = self.probe_point(sim)
        mat = d.xpos[self.mat]
        # The beaker's base: where it shows, as seen; in the drawer, from the pinch.
        base = self.base_height(sim) if self.beaker_shows(sim) else probe[2] - PINCH_Z
        lateral = np.linalg.norm(mat[:2] - probe[:2])
        if lateral < 0.006:
            if base < 0.002 or probe[2] < PINCH_Z - 0.01:  # standing on the mat: let go
                self._holding = False
                return self._reach_probe(sim, probe, PROBE, 0.0)
            return self._reach_probe(sim, np.array([*mat[:2], PINCH_Z - 0.003]), PINCH, 0.004)
        if base < CARRY_Z - 0.01 and lateral > 0.02:
            return self._reach_probe(sim, np.array([probe[0], probe[1], CARRY_Z + PINCH_Z]), PINCH, 0.005)
        return self._reach_probe(sim, np.array([*mat[:2], CARRY_Z + PINCH_Z]), PINCH, 0.006)


def _box(body, cfg, name, half, pos, rgba, mass=None, material=None):
    kw = {} if mass is None else {"mass": mass}
    if material is not None:
        kw["material"] = material
    g = body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_BOX, size=list(half), pos=list(pos),
                      rgba=list(rgba), **kw)
    set_contact(g, cfg, contype=WORLD_CONTYPE, conaffinity=WORLD_CONAFFINITY | 2 | 4, condim=3)
    return g


def _near_segment(p: np.ndarray, a: np.ndarray, b: np.ndarray, tol: float) -> bool:
    """Whether point ``p`` lies within ``tol`` of the segment ``a``-``b``."""
    ab = b - a
    t = np.clip((p - a) @ ab / max(ab @ ab, 1e-12), 0.0, 1.0)
    return float(np.linalg.norm(p - (a + t * ab))) < tol
