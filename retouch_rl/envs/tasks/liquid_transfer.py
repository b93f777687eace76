"""Liquid Transfer: take a dropper, aspirate from the source vial, dispense into the beaker [SPEC 7].

Rubric (the paper's): 0.3 once the dropper is grasped (thumb and index pads on its bulb, lifted off
its holder); +0.3 once it has aspirated (it holds >= ``dose`` with its bulb released); +0.4 once the
beaker has received >= ``dose`` from an aspirated dropper (the episode then ends). Timeout 120 s.
Failures end the episode: liquid drawn past the tube into the bulb (the credit falls back to the
grasp's 0.3), liquid spilled outside the vessels (> ``spill_limit``), or the dropper emptied into
the beaker with less than a dose (a spoiled dose).

Liquid is state, not fluid [SPEC 10], moved by the bulb's travel as in a real dropper. The bulb is
two cheeks on sprung slides between the thumb and index pads. When their inward travel grows, the
bulb pushes out first what the tube holds (then air): into the beaker over it, back into the source
over it, elsewhere onto the table. When it shrinks with the tip under the source's surface, it
draws liquid in, ``ml_per_m`` per metre of travel (elsewhere air). A fill is therefore set by how
far the bulb was squeezed when the tip went under: squeeze in air, dip, release. More than
``capacity`` floods the bulb; less than ``dose`` is no fill. Pumping does not help: squeezing again
under the surface pushes the drawn liquid out first.

Hidden property (per episode, ``hidden_rng``): the cheeks' stiffness past their give, log-uniform
300-3000 N/m. Every bulb gives at ``bulb_give`` (3 N, its springs' preload): a hold below that
neither moves the cheeks nor shows how stiff they are. Past it each cheek travels (F - give) / k,
and a 0.5-0.65 ml fill needs 1.67-2.17 mm of it: for one fixed squeeze, a window of bulbs within a
factor 1.3 in stiffness. A squeeze meant for a stiffer bulb floods a softer one; one meant for a
softer bulb draws a stiffer one short, and dispensing that spoils the dose.

Why these details (physics over the paper's sketch):
- aspiration on release (the old model filled while squeezing): a real bulb draws on release, and
  then the fill follows how far it was squeezed, which is what touch must judge;
- a pinch of the bulb between the thumb and index pads (the old side power grasp loaded the palm
  and links; the pads carried half the force and the thumb none). The pinch's servos are soft
  (``PINCH_KP``): the grip is a gentle spring whose force follows the posture, and execution noise
  jolts it by about a newton, not five. The faces lean by ``TAPER`` (a pear-shaped bulb), so a
  light pinch that slips catches again lower;
- one give for every bulb and the stiffness alone hidden: a preload that grew with the stiffness
  would press the cheeks on their stops with different forces at rest, which the first touch feels
  and the vision probe sees (a finger deflected by 1e-4 rad in the wrist view);
- damped cheeks (the tip's narrow bore throttles the flow): ``damping_air`` while the bulb moves
  air, four times more while liquid flows, so a jolt of the fingers moves the cheeks little;
- the dropper's mass and friction vary (``rng``) but are not hidden properties: no decision depends
  on them (the hold is far from slip), and the vision probe contrasts the one that matters.

Setting ``lighting`` (the paper's dynamic lighting): the lamps and the headlight swing in
brightness, colour and direction (per lamp ``light_freq``, random phases). A shadow-casting
spotlight shines through a slatted shade, above every camera's view, that sweeps and turns
(``shade_speed``, ``shade_turn``): moving stripes of light and the hand's and vessels' shadows
(shadow map ``shadow_size``). Rendering three 96 px views on a CPU (llvmpipe) then costs about
four times the standard setting: the shadow-casting light is two more passes over the scene.

Full expert. It reads touch (the thumb and index pads' normal forces), proprioception (the pads'
positions), the poses of the dropper and vessels, the liquid level and the volume the dropper holds.
- Grasp: the open pinch comes down round the bulb and closes gently; the hold is ``HOLD_N`` on the
  pads. The tip is carried clear of the rims.
- Probe (once, the dropper empty, in air over the source): a staircase of squeezes, each stair's
  force and aperture taken as medians (execution noise jolts single steps). Aperture over force is
  two pieces, the contacts' own compliance below the give and the cheeks' travel past it; the fit
  tells the travel at any force and aperture.
- Fill: squeeze to the fit's force for ``FILL`` ml, then move the force until the travel the fit
  reads (from the felt force and the aperture) holds there; dip; release at ``RELEASE_RATE`` and
  wait under the surface until the fit reads the bulb sprung back. A fill that drew too little
  corrects the fit and fills again.
- Dispense: over the beaker, squeeze past a fill's force until the dropper is empty.

Force-blind expert (``blind = g``: the grip posture of every squeeze, in nominal newtons, servo
offset / kp). The same controller without touch: it reads the poses, its own servo targets and the
pads' positions (the aperture); not the pads' forces, the contacts, the stiffness, the cheeks'
travel or the volume. It holds at the posture of ``HOLD_N``, squeezes to ``g`` and waits
``PRIME_STEPS`` before it dips, releases at the same rate until its aperture is back, trusts the
fill, dispenses for ``DISPENSE_STEPS`` and, not knowing how that went, fills again.
"""
from __future__ import annotations

from collections import deque

import mujoco
import numpy as np

from retouch_rl.envs import params
from retouch_rl.envs.expert_utils import N_ARM, hand_posture, reach, rotate_toward, step_toward
from retouch_rl.envs.params import Param
from retouch_rl.envs.robot import HAND_JOINTS, HOME
from retouch_rl.envs.spec_utils import WORLD_CONAFFINITY, WORLD_CONTYPE, axis_angle_quat, set_contact
from retouch_rl.envs.tactile import PAD_RADIUS
from retouch_rl.envs.task import BlindSweep, Task, register_task

# Dropper (m), body origin at the bulb's centre. The bulb's two cheeks (slabs on sprung slides)
# are what the thumb and index squeeze; cap, collar and tube are rigid.
CHEEK_HALF = (0.002, 0.012, 0.016)  # half thickness (along the squeeze), width, height
BULB_HALF_W = 0.008  # the cheeks' outer faces lie this far either side of the axis, at rest
TAPER = 0.15  # rad: the faces lean outward toward the bottom (a pear-shaped bulb)
CAP = (0.007, 0.003)  # radius, half height of the rigid top
COLLAR = (0.007, 0.003)  # the neck under the bulb; it rests on the holder
TUBE_R, TUBE_LEN = 0.004, 0.09
BULB_TO_COLLAR = CHEEK_HALF[2] + 2 * COLLAR[1]
TIP_BELOW = BULB_TO_COLLAR + TUBE_LEN
STROKE = 0.006  # m each cheek can be pressed in
CHEEK_MASS, CHEEK_ARMATURE = 0.002, 0.2
HOLLOW_INERTIA = 2.0
HOLDER_HALF, WELL_HALF, HOLDER_TOP = 0.015, 0.0065, 0.095
SOURCE_R, SOURCE_H = 0.035, 0.06
BEAKER_R, BEAKER_H = 0.04, 0.07
WALL, BASE = 0.004, 0.004
LIQUID_HALF = 0.025  # the source's liquid column (a fixed cylinder sunk to show the level)
HOLDER_XY = ((0.50, 0.56), (-0.17, -0.13))
SOURCE_XY = ((0.52, 0.58), (-0.02, 0.02))
BEAKER_XY = ((0.52, 0.58), (0.13, 0.17))
ABOVE_TARGET = 0.05
LIFTED = 0.02
RELEASED = 0.0005  # m of travel below which the bulb counts as released

# The pinch: thumb swung in front of the palm, opposed to the index; the other fingers curled.
# The grip g: -1 is OPEN_P, 0 the posture whose pads just touch the bulb (bind), g > 0 that posture
# plus g times the servo offset that presses each pad along the pinch with about g newtons.
PINCH_JOINTS = ("thumb_mcp", "thumb_ip", "index_mcp", "index_pip")
PINCH_KP, PINCH_DAMPING = 0.8, 0.08
_CURLED = dict(middle_mcp=1.6, middle_pip=1.8, ring_mcp=1.6, ring_pip=1.8, little_mcp=1.6, little_pip=1.8)
OPEN_P = hand_posture(thumb_rot=1.53, thumb_mcp=-0.15, index_mcp=-0.2, index_pip=0.2, **_CURLED)
CLOSED_P = hand_posture(thumb_rot=1.53, thumb_mcp=0.35, index_mcp=0.5, index_pip=0.8, **_CURLED)
GRIP_DIR = CLOSED_P - OPEN_P
G_MAX = 12.0  # N, the largest grip commanded
FOREIGN = 1.0  # N: servo targets this far from the expert's grip for 3 steps were set by someone else

# Expert
HOLD_N = 2.0  # N, the holding squeeze (below the bulb's give)
FORCE_GAIN, G_RATE = 0.4, 0.4  # grip change per N of force error, largest change, per step
CLOSE_RATE, TOUCH_RATE = 0.1, 0.02  # grip per step closing onto the bulb (open -> touch is 1); near touch
RELEASE_RATE = 2.0  # N/s the squeeze is lowered by when releasing under the surface
FILL = 0.54  # ml the full expert aims to draw (between the dose and the tube's capacity)
DISPENSE_OVER = 1.25  # the dispensing squeeze, relative to the aspirating one
REFILL_SHARE = 0.5  # share of a short fill's misread travel corrected (one fill under noise is one sample)
WINDOW = 9  # steps of (force, aperture) whose medians the expert decides on (noise jolts single steps)
PRIME_STEPS = 60  # blind: steps it holds its squeeze in air before it dips (it cannot feel it settle)
TRAVEL_GAIN = 0.03  # full: share of the travel error (as force, by the probe's stiffness) corrected per step
TRAVEL_TOL, TRAVEL_HOLD = 0.00012, 25  # full: the travel is within TRAVEL_TOL (m) of a fill's for these steps
PRIME_MAX = 300  # steps after which the prime dips whatever it felt
RELEASE_TIMEOUT = 500  # steps after which a release counts as done whatever it felt
SPRUNG = 0.0003  # m: travel (full) or aperture deficit (blind) below which the bulb has sprung back
DISPENSE_STEPS = 200  # steps the blind expert squeezes over the beaker before it trusts it emptied
ASTRAY = 0.03  # m: a tip this far off the vessel's axis abandons the cycle in progress
# Probe (full expert): a staircase of squeezes in air over the source, the dropper empty.
PROBE_START, PROBE_STEP = 1.5, 0.35  # N: the first stair (still a safe hold), the rise per stair
PROBE_STAIR, PROBE_AVERAGE = 25, 12  # steps a stair is held; its last steps' medians
PROBE_MIN_POINTS = 6  # stairs before the two pieces are fitted
PROBE_TRAVEL = 0.005  # m of both cheeks' travel at which the staircase ends (past a fill's)
PROBE_MAX = 10.0  # N: the staircase stops here whatever it felt
CONTACT_POWER = 1 / 3  # below the give the aperture falls with the cube root of the force (fitted)
PREDIP, DIP = 0.015, 0.018  # m: the tip waits this far above the surface, then dips this far below
CRUISE = 0.06
COLUMN = 0.012  # m: a tip this close to a vessel's axis (laterally) is over it
PINCH_BELOW = 0.004  # m: the pads press the cheeks this far below the bulb centre (clear of the cap)
HOVER_LOW, HOVER_HIGH = (0.35, -0.3), (0.75, 0.3)

# Setting `lighting`: lamps that swing in colour, brightness and direction; shadows; a slatted shade
# (a venetian blind) under a spotlight, sliding and turning, throws moving stripes over the scene.
LAMPS = ("top", "lamp_left", "lamp_right")  # "top" is the scene's own light
SHADE_Z, SHADE_SWEEP = 0.85, 0.15  # m: the shade's height (above every camera's view), its travel
SLATS, SLAT_PITCH, SLAT_HALF = 9, 0.05, (0.012, 0.3, 0.002)  # the shade's slats (m)
SPOT_POS, SPOT_CUTOFF = (0.55, 0.0, 1.5), 40.0  # the patterned spotlight, its cone (degrees)


@register_task
class LiquidTransfer(Task):
    name = "LiquidTransfer"
    instruction = "use the dropper to transfer liquid into the beaker"
    settings = ("standard", "lighting")
    timeout_s = 120.0
    params = {
        "standard": {
            "bulb_stiffness": Param((300.0, 3000.0), "stiffness of each bulb cheek past its give, N/m (hidden, "
                                    "log-uniform)", minimum=10.0),
            "bulb_give": Param(3.0, "squeeze at which the bulb's cheeks start to give (their spring's preload), N",
                               minimum=0.1),
            "damping_air": Param(300.0, "damping of a cheek while the bulb moves air, N s/m", minimum=0.0),
            "damping_liquid": Param(1200.0, "damping of a cheek while liquid flows through the tip, N s/m",
                                    minimum=0.0),
            "ml_per_m": Param(150.0, "volume displaced per m of the two cheeks' travel, ml/m", minimum=1.0),
            "dose": Param(0.5, "volume to aspirate and to dispense, ml", minimum=0.01),
            "capacity": Param(0.65, "volume the glass tube holds; more floods the bulb, ml", minimum=0.02),
            "spill_limit": Param(0.2, "liquid lost outside the vessels that fails the episode, ml", minimum=0.0),
            "mass": Param((0.015, 0.03), "dropper mass, kg", minimum=0.002),
            "friction": Param((0.8, 1.2), "the bulb's friction coefficient", minimum=0.05),
            "level": Param((0.03, 0.045), "source liquid surface above the table, m (seen)", minimum=0.025),
        },
        "lighting": {
            "light_freq": Param((0.1, 0.5), "frequency of each lamp's swing in brightness, colour and direction, "
                                "Hz (drawn per lamp and episode)", train=(0.1, 0.5), test=(0.05, 1.0), minimum=0.0),
            "light_sway": Param(0.6, "amplitude of the lamps' swing in direction (offset of the unit direction)",
                                minimum=0.0),
            "shade_speed": Param((0.02, 0.06), "top speed of the slatted shade's sweep, m/s (per episode)",
                                 train=(0.02, 0.06), test=(0.01, 0.12), minimum=0.0),
            "shade_turn": Param((-0.3, 0.3), "the shade's turn rate, rad/s (per episode)", train=(-0.3, 0.3),
                                test=(-0.6, 0.6)),
            "shadow_size": Param(512.0, "shadow map size, texels per side (fixed when the model is built)",
                                 minimum=64.0),
        },
    }
    blind = BlindSweep("squeeze", "N", (3.5, 4.0, 4.5, 5.0, 5.5, 6.0, 6.5, 7.0, 8.0, 9.0, 10.0, 11.0),
                       "grip posture past touching the bulb while squeezing, in nominal newtons (servo offset / kp)")

    # ---- model ---------------------------------------------------------------------------------
    def build(self, spec, cfg):
        spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICIT
        world = spec.worldbody
        rubber = [0.75, 0.2, 0.15, 1]
        drop = world.add_body(name="dropper", pos=[0.53, -0.15, HOLDER_TOP + BULB_TO_COLLAR])
        drop.add_freejoint(name="dropper")
        for name, (r, half), z, rgba in (("cap", CAP, CHEEK_HALF[2] + CAP[1], rubber),
                                          ("collar", COLLAR, -CHEEK_HALF[2] - COLLAR[1], [0.8, 0.9, 0.95, 0.5])):
            g = drop.add_geom(name=f"dropper_{name}", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[r, half, 0],
                              pos=[0, 0, z], rgba=rgba, mass=0.004)
            set_contact(g, cfg, contype=WORLD_CONTYPE, conaffinity=WORLD_CONAFFINITY | 2 | 4, condim=4)
        tube = drop.add_geom(name="dropper_tube", type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                             size=[TUBE_R, TUBE_LEN / 2 - TUBE_R, 0], pos=[0, 0, -BULB_TO_COLLAR - TUBE_LEN / 2],
                             rgba=[0.8, 0.9, 0.95, 0.4], mass=0.006)
        set_contact(tube, cfg, contype=WORLD_CONTYPE, conaffinity=WORLD_CONAFFINITY | 2 | 4, condim=4)
        drop.add_site(name="dropper_tip", pos=[0, 0, -TIP_BELOW], size=[0.002, 0, 0], group=5)
        for side, sign in (("pos", 1.0), ("neg", -1.0)):
            cheek = drop.add_body(name=f"cheek_{side}", pos=[sign * (BULB_HALF_W - CHEEK_HALF[0]), 0, 0])
            j = cheek.add_joint(name=f"cheek_{side}", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[-sign, 0, 0],
                                range=[0.0, STROKE])
            j.armature = CHEEK_ARMATURE
            j.solref_limit = [0.004, 1.0]
            j.solimp_limit = [0.998, 0.999, 0.001, 0.5, 2]
            g = cheek.add_geom(name=f"cheek_{side}", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(CHEEK_HALF),
                               quat=list(axis_angle_quat([0, 1, 0], sign * TAPER)), rgba=rubber, mass=CHEEK_MASS)
            set_contact(g, cfg, contype=0, conaffinity=2 | 4, condim=4)  # the hand only
        self._add_holder(world, cfg)
        _add_vessel(world, cfg, "source", SOURCE_R, SOURCE_H, [0.8, 0.85, 0.9, 0.35])
        _add_vessel(world, cfg, "beaker", BEAKER_R, BEAKER_H, [0.75, 0.88, 0.95, 0.2])
        liquid = world.add_body(name="source_liquid", pos=[0.55, 0.0, 0.0])
        liquid.add_geom(name="source_liquid", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                        size=[SOURCE_R - 0.002, LIQUID_HALF, 0], rgba=[0.2, 0.45, 0.9, 0.35],
                        contype=0, conaffinity=0, mass=0.0)
        for name, pos, direction in (("lamp_left", [0.3, 0.6, 1.0], [0.3, -0.6, -1.0]),
                                     ("lamp_right", [0.9, -0.6, 1.0], [-0.4, 0.6, -1.0])):
            world.add_light(name=name, pos=pos, dir=direction, castshadow=False, diffuse=[0.3, 0.3, 0.3])
        if self.setting == "lighting":
            self._add_shade(spec)

    def _add_shade(self, spec) -> None:
        """A shadow-casting spotlight shining through a slatted shade: moving stripes of light and
        the hand's and vessels' shadows. One light casts: on a CPU renderer each shadow-casting
        light is another pass over the scene."""
        spec.visual.quality.shadowsize = int(self.p.shadow_size)
        world = spec.worldbody
        world.add_light(name="pattern_lamp", pos=list(SPOT_POS), dir=[0, 0, -1], castshadow=True,
                        cutoff=SPOT_CUTOFF, exponent=2.0, diffuse=[0.5, 0.5, 0.5])
        shade = world.add_body(name="shade", mocap=True, pos=[SPOT_POS[0], SPOT_POS[1], SHADE_Z])
        for k in range(SLATS):
            shade.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=list(SLAT_HALF),
                           pos=[(k - SLATS // 2) * SLAT_PITCH, 0, 0], rgba=[0.15, 0.15, 0.15, 1],
                           contype=0, conaffinity=0, mass=0.0)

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
        self.qadr = int(m.jnt_qposadr[sim.joint_id("dropper")])
        self.tip = sim.site_id("dropper_tip")
        self.cheek_joints = [sim.joint_id(f"cheek_{s}") for s in ("pos", "neg")]
        self.cheek_qadr = m.jnt_qposadr[self.cheek_joints].copy()
        self.cheek_dof = m.jnt_dofadr[self.cheek_joints].copy()
        self.cheek_geoms = np.array([sim.geom_id(f"cheek_{s}") for s in ("pos", "neg")])
        drop_bodies = [self.body] + [sim.body_id(f"cheek_{s}") for s in ("pos", "neg")]
        self.drop_geom = np.isin(m.geom_bodyid, drop_bodies)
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
        self.thumb_pad, self.index_pad = sim.geom_id("thumb_pad"), sim.geom_id("index_pad")
        for j in PINCH_JOINTS:
            a = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, j)
            m.actuator_gainprm[a, 0], m.actuator_biasprm[a, 1] = PINCH_KP, -PINCH_KP
            m.dof_damping[m.jnt_dofadr[sim.joint_id(j)]] = PINCH_DAMPING
        self.touch, self.squeeze_dir, self.line, self.pinch_local = _pinch_geometry(sim, 2 * BULB_HALF_W)
        self.lamps = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_LIGHT, n) for n in LAMPS]
        self.light_nominal = (m.light_diffuse[self.lamps].copy(), m.light_dir[self.lamps].copy(),
                              m.vis.headlight.diffuse.copy(), m.vis.headlight.ambient.copy())
        self.shade = int(m.body_mocapid[sim.body_id("shade")]) if self.setting == "lighting" else -1

    def reset(self, sim, rng):
        super().reset(sim, rng)
        m, d, p = sim.model, sim.data, self.p
        hx, hy = rng.uniform(*HOLDER_XY[0]), rng.uniform(*HOLDER_XY[1])
        m.body_pos[self.holder] = [hx, hy, 0.0]
        self.rest_z = HOLDER_TOP + BULB_TO_COLLAR
        d.qpos[self.qadr: self.qadr + 7] = [hx, hy, self.rest_z, 1, 0, 0, 0]
        sx, sy = rng.uniform(*SOURCE_XY[0]), rng.uniform(*SOURCE_XY[1])
        m.body_pos[self.source] = [sx, sy, 0.0]
        self.level = params.draw(rng, p.level)
        m.body_pos[self.liquid] = [sx, sy, self.level - LIQUID_HALF]
        m.body_pos[self.beaker] = [rng.uniform(*BEAKER_XY[0]), rng.uniform(*BEAKER_XY[1]), 0.0]
        lo, hi = p.bulb_stiffness if isinstance(p.bulb_stiffness, tuple) else (p.bulb_stiffness,) * 2
        k = float(np.exp(self.hidden_rng.uniform(np.log(lo), np.log(hi))))
        self.set_hidden(bulb_stiffness=k)
        mass, mu = params.draw(rng, p.mass), params.draw(rng, p.friction)
        m.body_mass[self.body] = mass
        m.body_inertia[self.body] = self.inertia_per_kg * mass
        m.geom_friction[self.cheek_geoms, 0] = mu
        m.jnt_stiffness[self.cheek_joints] = k
        m.qpos_spring[self.cheek_qadr] = -p.bulb_give / k  # the spring presses the cheek on its stop
        m.dof_damping[self.cheek_dof] = p.damping_air
        self._reset_lights(sim, rng)
        self.volume = 0.0  # ml in the dropper
        self.dispensed = 0.0  # ml in the beaker
        self.spilled = 0.0  # ml lost elsewhere
        self._travel = 0.0
        # The expert's memory (it is queried every step, DAgger included).
        self._g: float | None = None  # the grip it commanded last
        self._foreign = 0
        self._holding, self._misses = False, 0
        self._window: deque[tuple[float, float]] = deque(maxlen=WINDOW)  # recent (force, aperture)
        self._probe: list[np.ndarray] = []  # median (force, aperture) of each stair so far
        self._stair: list[tuple[float, float]] = []  # (force, aperture) of the stair in progress
        self._probe_step_at = -1
        self._fit: np.ndarray | None = None  # the probe's fit of aperture over force (_two_pieces)
        self._cycle: str | None = None  # prime -> dip -> release at the source; dispense at the beaker
        self._cycle_steps = 0
        self._on_travel = 0  # full: steps the prime's travel has stayed on a fill's
        self._release_to = 0.0  # the release's falling squeeze target, N
        self._squeezed_at = 0.0  # the aspirating squeeze of the fill in progress, N
        self._rest = 0.0  # blind: the pinch's aperture at the hold before it squeezed
        self._filled = False  # blind: it has squeezed and released under the surface
        self.phase = "start"

    # ---- state ---------------------------------------------------------------------------------
    def tip_pos(self, sim) -> np.ndarray:
        return sim.data.site_xpos[self.tip].copy()

    def travel(self, sim) -> float:
        """Inward travel of the two cheeks together, m: how far the bulb is squeezed in."""
        return float(np.maximum(sim.data.qpos[self.cheek_qadr], 0.0).sum())

    def submerged(self, sim) -> bool:
        """The tip is inside the source vial, below the liquid surface."""
        tip, c = self.tip_pos(sim), sim.data.xpos[self.source]
        return bool(np.linalg.norm(tip[:2] - c[:2]) < SOURCE_R and tip[2] < self.level)

    def over_source(self, sim) -> bool:
        """The tip is inside the source vial or just above its opening (drops fall back in)."""
        tip, c = self.tip_pos(sim), sim.data.xpos[self.source]
        return bool(np.linalg.norm(tip[:2] - c[:2]) < SOURCE_R - 0.005 and tip[2] < SOURCE_H + ABOVE_TARGET)

    def over_beaker(self, sim) -> bool:
        """The tip is inside the beaker or just above its opening."""
        tip, c = self.tip_pos(sim), sim.data.xpos[self.beaker]
        return bool(np.linalg.norm(tip[:2] - c[:2]) < BEAKER_R - 0.005 and tip[2] < BEAKER_H + ABOVE_TARGET)

    def tilt(self, sim) -> float:
        return float(np.arccos(np.clip(sim.data.xmat[self.body][8], -1, 1)))

    def pinched(self, sim) -> bool:
        """Thumb and index pads both on the bulb (the rubric's view, from the contact list)."""
        d = sim.data
        n = d.ncon
        g1, g2 = d.contact.geom1[:n], d.contact.geom2[:n]
        on = np.isin(g1, self.cheek_geoms) | np.isin(g2, self.cheek_geoms)
        touching = set(g1[on].tolist()) | set(g2[on].tolist())
        return self.thumb_pad in touching and self.index_pad in touching

    def grasped(self, sim) -> bool:
        return bool(sim.data.xpos[self.body][2] >= self.rest_z + LIFTED and self.pinched(sim))

    # ---- liquid, once per control step ---------------------------------------------------------
    def before_step(self, sim):
        if self.setting == "lighting":
            self._animate_lights(sim)
        wet = self.volume > 0.0 or self.submerged(sim)
        sim.model.dof_damping[self.cheek_dof] = self.p.damping_liquid if wet else self.p.damping_air

    def _flow(self, sim) -> None:
        """Move liquid by the bulb's travel since the last call: a squeeze pushes out what the tube
        holds (then air), a release under the surface draws liquid in (elsewhere: air)."""
        travel = self.travel(sim)
        change, self._travel = travel - self._travel, travel
        dv = self.p.ml_per_m * abs(change)
        if change > 0:
            out = min(self.volume, dv)
            self.volume -= out
            if self.over_beaker(sim):
                self.dispensed += out
            elif not self.over_source(sim):
                self.spilled += out
        elif self.submerged(sim):
            self.volume += dv

    # ---- lights (setting `lighting`) -----------------------------------------------------------
    def _reset_lights(self, sim, rng) -> None:
        """Nominal lights; in `lighting`, this episode's swings (what the cameras see: ``rng``)."""
        m = sim.model
        diffuse, direction, head_d, head_a = self.light_nominal
        m.light_diffuse[self.lamps] = diffuse
        m.light_dir[self.lamps] = direction
        m.vis.headlight.diffuse[:] = head_d
        m.vis.headlight.ambient[:] = head_a
        if self.setting != "lighting":
            return
        p = self.p
        n = len(LAMPS) + 1  # and the headlight
        self.light_freq = np.array([params.draw(rng, p.light_freq) for _ in range(n)])
        self.light_phase = rng.uniform(0, 2 * np.pi, size=n)
        self.light_tint = rng.uniform(0.5, 1.0, size=(n, 3))
        self.shade_speed, self.shade_turn = params.draw(rng, p.shade_speed), params.draw(rng, p.shade_turn)
        self.shade_phase, self.shade_yaw = rng.uniform(0, 2 * np.pi, size=2)
        self._animate_lights(sim)

    def _animate_lights(self, sim) -> None:
        m, d, t = sim.model, sim.data, sim.time
        s = 0.5 + 0.5 * np.sin(2 * np.pi * self.light_freq * t + self.light_phase)  # (4,) in [0, 1]
        diffuse, direction, head_d, head_a = self.light_nominal
        gain = (0.3 + 1.7 * s)[:, None] * self.light_tint  # (4, 3): dim to bright, tinted
        m.light_diffuse[self.lamps] = np.clip(diffuse * gain[:-1], 0, 1)
        swing = self.p.light_sway * np.sin(2 * np.pi * self.light_freq[:-1] * 0.7 * t + self.light_phase[::-1][:-1])
        sway = direction.copy()
        sway[:, 0] += swing
        sway[:, 1] -= swing
        m.light_dir[self.lamps] = sway / np.linalg.norm(sway, axis=1, keepdims=True)
        m.vis.headlight.diffuse[:] = np.clip(head_d * gain[-1], 0, 1)
        m.vis.headlight.ambient[:] = np.clip(head_a * (0.4 + 0.9 * s[-1]), 0, 1)
        # The shade sweeps to and fro (top speed shade_speed) and turns: the stripes it throws move.
        omega = self.shade_speed / SHADE_SWEEP
        d.mocap_pos[self.shade] = [SPOT_POS[0] + SHADE_SWEEP * np.sin(omega * t + self.shade_phase), SPOT_POS[1],
                                   SHADE_Z]
        yaw = self.shade_yaw + self.shade_turn * t
        d.mocap_quat[self.shade] = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]

    # ---- rubric --------------------------------------------------------------------------------
    def evaluate(self, sim):
        p = self.p
        self._flow(sim)
        r = self.status.rubric
        grasped = self.grasped(sim)
        holding = self.volume >= p.dose and self.travel(sim) < RELEASED
        aspirated = holding or r.get("aspirated", False)
        dispensed = aspirated and self.dispensed >= p.dose
        got_grasp = grasped or r.get("grasped", False)
        if self.volume > p.capacity + 1e-9:
            return self.award(0.3 * got_grasp, failure=f"liquid was drawn past the tube into the bulb "
                              f"({self.volume:.2f} ml > {p.capacity:g} ml)", keep_best=False,
                              grasped=got_grasp, aspirated=False, dispensed=False)
        failure = None
        if self.spilled > p.spill_limit:
            failure = f"{self.spilled:.2f} ml of liquid spilled outside the vessels"
        elif 0.0 < self.dispensed < p.dose and self.volume <= 0.0:
            failure = f"the dropper emptied a short dose into the beaker ({self.dispensed:.2f} ml < {p.dose:g} ml)"
        credit = 0.3 * got_grasp + 0.3 * aspirated + 0.4 * dispensed
        return self.award(credit, success=dispensed, failure=failure, grasped=grasped, aspirated=aspirated,
                          dispensed=dispensed)

    # ---- expert: signals -----------------------------------------------------------------------
    def squeeze_force(self, sim) -> float:
        """The pinch's squeeze, N: the mean normal force of the thumb and index pads (touch)."""
        return float(sim.pad_forces()[:2, 2].mean())

    def aperture(self, sim) -> float:
        """How far apart the thumb and index pad centres stand across the bulb, m: each pad's
        distance from the bulb's mid-plane along the normal of the face it presses (the faces lean
        by TAPER). Proprioception and the bulb's pose; where on a face a pad sits does not count."""
        d = sim.data
        rot, centre = d.xmat[self.body].reshape(3, 3), d.xpos[self.body]
        total = 0.0
        for pad in (self.thumb_pad, self.index_pad):
            p = rot.T @ (d.geom_xpos[pad] - centre)
            side = 1.0 if p[0] >= 0 else -1.0
            total += p @ np.array([side * np.cos(TAPER), 0.0, -np.sin(TAPER)])
        return float(total)

    def grip(self, sim) -> float:
        """The grip g the hand is commanded now (read back from the servo targets)."""
        cmd = sim.data.ctrl[N_ARM:len(sim.qpos_adr)] - self.touch
        press = cmd @ self.squeeze_dir / (self.squeeze_dir @ self.squeeze_dir)
        if press > 0:
            return float(press)
        shut = self.touch - OPEN_P
        return float(cmd @ shut / (shut @ shut))

    def grip_posture(self, g: float) -> np.ndarray:
        g = float(np.clip(g, -1.0, G_MAX))
        return self.touch + (g * (self.touch - OPEN_P) if g < 0 else g * self.squeeze_dir)

    def pinch_point(self, sim) -> np.ndarray:
        d = sim.data
        return d.site_xpos[sim.palm_site] + d.xmat[sim.ik.hand_body].reshape(3, 3) @ self.pinch_local

    # ---- expert --------------------------------------------------------------------------------
    def expert(self, sim, blind=None):
        d = sim.data
        hand_now = d.xmat[sim.ik.hand_body].reshape(3, 3)
        pinch = self.pinch_point(sim)
        bulb = d.xpos[self.body] + d.xmat[self.body].reshape(3, 3) @ [0.0, 0.0, -PINCH_BELOW]
        g = self._grip_state(sim)
        force = self.squeeze_force(sim) if blind is None else 0.0
        holding = self._held(np.linalg.norm(hand_now.T @ (bulb - pinch)), g, force, blind)
        # The pinch line lies horizontal, along the bulb's squeeze axis; once held, along the line
        # as it is (turning toward the held bulb's axis would chase it round).
        axis = (hand_now @ self.line if holding else d.xmat[self.body].reshape(3, 3)[:, 0]).copy()
        axis[2] = 0.0
        axis = axis / max(np.linalg.norm(axis), 1e-9) * (1.0 if axis[0] >= 0 or holding else -1.0)
        rot = rotate_toward(hand_now, _pinch_rotation(self.line, axis), 0.08)
        self._window.append((force, self.aperture(sim)))

        def go(target, grip):  # the pinch point to ``target``, the hand to grip ``grip``
            self._g = float(np.clip(grip, -1.0, G_MAX))
            return reach(sim, sim.palm_site, target - rot @ self.pinch_local, self.grip_posture(grip), rot)

        if self.tilt(sim) > 0.6:  # knocked over: stand clear
            self.phase, self._cycle = "clear", None
            clear = np.array([*np.clip(bulb[:2] - [0.0, 0.12], HOVER_LOW, HOVER_HIGH), 0.3])
            return go(step_toward(pinch, clear, 0.01), -1.0)
        if not holding:
            self.phase, self._cycle = "grasp", None
            return self._grasp(go, pinch, bulb, g)
        return self._transfer(sim, go, pinch, g, force, blind)

    def _held(self, off: float, g: float, force: float, blind) -> bool:
        """The bulb sits in the closed pinch (``off``: its distance from the pinch point, m) and,
        for the full expert, the pads feel it; a held bulb may stray further and miss a few steps'
        touch (execution noise) before it counts as lost."""
        self._misses = 0 if blind is not None or force > 0.3 else self._misses + 1
        held = self._holding
        self._holding = g > 0.5 and off < (0.02 if held else 0.008) and self._misses < (5 if held else 1)
        return self._holding

    def _transfer(self, sim, go, pinch, g, force, blind):
        """With the dropper held: go on with the cycle in progress (prime -> dip -> release at the
        source, dispense at the beaker), else carry it where its state calls for."""
        d = sim.data
        tip = self.tip_pos(sim)
        source, beaker = d.xpos[self.source], d.xpos[self.beaker]
        predip_z, dip_z = self.level + PREDIP, self.level - DIP

        def steer(center, z, grip, rate=0.006):  # the tip toward (vessel axis, z)
            return go(pinch + step_toward(tip, np.array([center[0], center[1], z]), rate) - tip, grip)

        if self._cycle in ("prime", "dip", "release") and np.linalg.norm((tip - source)[:2]) > ASTRAY:
            self._cycle = None
        if self._cycle == "dispense" and np.linalg.norm((tip - beaker)[:2]) > ASTRAY:
            self._cycle = None
        if self._cycle is None and blind is None and self.submerged(sim) and force > HOLD_N + 1.5:
            self._begin("release")  # found squeezed under the surface: let go there
            self._release_to = force
        self._cycle_steps += 1
        if self._cycle == "release":
            self.phase = "release"  # aspirate: the bulb springs back under the surface
            return steer(source, dip_z, self._release(sim, g, blind))
        if self._cycle == "dip":
            self.phase = "dip"
            if self.submerged(sim) and tip[2] < self.level - 0.5 * DIP:
                self._begin("release")
                self._release_to = self._squeezed_at
            grip = self._squeeze(sim, g, blind) if blind is not None else self._regulate(sim, g, self._squeezed_at)
            return steer(source, dip_z, grip, 0.004)
        if self._cycle == "prime":
            self.phase = "prime"
            grip = self._prime(sim, g, blind)
            if self._primed(blind, g):
                self._begin("dip")
            return steer(source, predip_z, grip)
        if self._cycle == "dispense":
            self.phase = "dispense"
            grip = self._squeeze(sim, g, blind)
            done = self.volume <= 0.0 if blind is None else self._cycle_steps >= DISPENSE_STEPS
            if done:
                self._cycle, self._filled = None, False  # the blind expert cannot tell; it fills again
            return steer(beaker, BEAKER_H - 0.012, grip)
        loaded = self.volume >= self.p.dose if blind is None else self._filled
        if loaded:
            if np.linalg.norm((tip - beaker)[:2]) < COLUMN and tip[2] < BEAKER_H:
                self._begin("dispense")
            self.phase = "to_beaker"
            return go(pinch + self._carry(tip, beaker, BEAKER_H - 0.012) - tip, self._hold(sim, g, blind))
        at_source = np.linalg.norm((tip - source)[:2]) < COLUMN and abs(tip[2] - predip_z) < 0.01
        if at_source and blind is None and self._fit is None:
            self.phase = "probe"
            return steer(source, predip_z, self._probe_step(sim, g))
        if at_source:
            self._begin("prime")
            self._rest = self._median(1)
        self.phase = "to_source"
        return go(pinch + self._carry(tip, source, predip_z) - tip, self._hold(sim, g, blind))

    # ---- expert: grip --------------------------------------------------------------------------
    def _grip_state(self, sim) -> float:
        """The grip the expert commanded last; the servo targets' grip if they are far from it
        (someone else drove the hand). Execution noise on the targets is not fed back."""
        actual = self.grip(sim)
        self._foreign = self._foreign + 1 if self._g is not None and abs(actual - self._g) > FOREIGN else 0
        if self._g is None or self._foreign >= 3:
            self._g = actual
        return self._g

    def _begin(self, cycle: str) -> None:
        self._cycle, self._cycle_steps, self._on_travel = cycle, 0, 0

    def _median(self, k: int) -> float:
        return float(np.median([s[k] for s in self._window]))

    def _regulate(self, sim, g, force):
        return g + float(np.clip(FORCE_GAIN * (force - self.squeeze_force(sim)), -G_RATE, G_RATE))

    def _hold(self, sim, g, blind):
        """Hold the dropper below the bulb's give."""
        if blind is not None:
            return float(step_toward(np.array([g]), np.array([HOLD_N]), G_RATE)[0])
        return self._regulate(sim, g, HOLD_N)

    def _target_force(self) -> float:
        """The aspirating squeeze: the force at which the probe's fit has both cheeks travel the
        FILL's worth (bisection; the travel grows with force past the give)."""
        want, lo, hi = FILL / self.p.ml_per_m, PROBE_START, PROBE_MAX
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if _travel(self._fit, mid) < want else (lo, mid)
        return 0.5 * (lo + hi)

    def _squeeze(self, sim, g, blind):
        """The dispensing squeeze, and the blind expert's every squeeze. Blind: its fixed grip.
        Full: DISPENSE_OVER times a fill's squeeze by the probe's fit (more empties the tube, no
        harm once over the beaker)."""
        if blind is not None:
            return float(step_toward(np.array([g]), np.array([blind]), G_RATE)[0])
        target = PROBE_MAX if self._fit is None else min(DISPENSE_OVER * self._target_force(), PROBE_MAX)
        return self._regulate(sim, g, target)

    def _prime(self, sim, g, blind) -> float:
        """Squeeze in air before the dip. Blind: to its fixed grip. Full: the squeeze a fill needs by
        the probe's fit, then corrected from the travel the fit reads now (median force and
        aperture), so the cheeks stand a FILL's worth in whatever the fit's stiffness got wrong."""
        if blind is not None:
            return self._squeeze(sim, g, blind)
        if self._cycle_steps == 1:
            self._squeezed_at = self._target_force()
        want = FILL / self.p.ml_per_m
        error = want - self._fit_travel()
        self._on_travel = self._on_travel + 1 if abs(error) < TRAVEL_TOL else 0
        _, c1, _, d1 = self._fit  # the fit's travel per newton at this squeeze (both cheeks, m/N)
        per_n = max(c1 * CONTACT_POWER * max(self._squeezed_at, 1.0) ** (CONTACT_POWER - 1) - d1, 1e-5)
        self._squeezed_at = float(np.clip(self._squeezed_at + TRAVEL_GAIN * error / per_n, PROBE_START, PROBE_MAX))
        return self._regulate(sim, g, self._squeezed_at)

    def _primed(self, blind, g) -> bool:
        """Blind: its grip reached and held PRIME_STEPS. Full: the travel held on a fill's."""
        if blind is not None:
            return abs(g - blind) < 1e-6 and self._cycle_steps >= PRIME_STEPS
        return self._on_travel >= TRAVEL_HOLD or self._cycle_steps >= PRIME_MAX

    def _release(self, sim, g, blind) -> float:
        """Lower the squeeze to the hold at RELEASE_RATE; once there and the bulb has sprung back
        (full: the probe's fit tells no travel at the felt force and aperture; blind: the aperture
        is back where it was before the squeeze), the fill is done."""
        self._release_to = max(HOLD_N, self._release_to - RELEASE_RATE * sim.cfg.control_dt)
        if blind is not None:
            grip = float(step_toward(np.array([g]), np.array([HOLD_N]), RELEASE_RATE * sim.cfg.control_dt)[0])
            back = abs(grip - HOLD_N) < 1e-6 and self._median(1) > self._rest - SPRUNG
        else:
            grip = self._regulate(sim, g, self._release_to)
            back = self._release_to <= HOLD_N and self._fit is not None and self._fit_travel() < SPRUNG
        if back or self._cycle_steps > RELEASE_TIMEOUT:
            self._cycle = None
            self._fill_done(blind)
        return grip

    def _fit_travel(self) -> float:
        """Both cheeks' travel the probe's fit reads from the median force and aperture, m."""
        c0, c1, _, _ = self._fit
        return float(c0 + c1 * max(self._median(0), 0.0) ** CONTACT_POWER - self._median(1))

    def _fill_done(self, blind) -> None:
        """A fill has finished. The blind expert trusts it; the full one sees how much it drew and,
        if too little, moves the fit's contact line by the travel it misread."""
        if blind is not None:
            self._filled = True
            return
        if self._fit is None or self.volume >= self.p.dose:
            return
        misread = FILL / self.p.ml_per_m - self.volume / self.p.ml_per_m  # both cheeks, m
        self._fit = self._fit - np.array([REFILL_SHARE * misread, 0.0, 0.0, 0.0])

    def _probe_step(self, sim, g) -> float:
        """One step of the probe (the dropper empty, in air): a staircase of squeezes, each held
        PROBE_STAIR steps, its force and aperture taken as medians over the last PROBE_AVERAGE
        (execution noise jolts single steps). Aperture over force is two pieces: below the give
        only the contacts yield, past it the bulb's cheeks as well. The staircase stops once the
        bulb has given PROBE_TRAVEL (more than a fill needs)."""
        f, a = self.squeeze_force(sim), self.aperture(sim)
        if self._probe_step_at != sim.steps - 1:
            self._stair = []  # the staircase was interrupted: this stair starts again
        self._probe_step_at = sim.steps
        self._stair.append((f, a))
        target = PROBE_START + PROBE_STEP * len(self._probe)
        if len(self._stair) < PROBE_STAIR:
            return self._regulate(sim, g, target)
        self._probe.append(np.median(self._stair[-PROBE_AVERAGE:], axis=0))
        self._stair = []
        points = np.array(self._probe)
        fit = _two_pieces(points[:, 0], points[:, 1]) if len(points) >= PROBE_MIN_POINTS else None
        gone = fit is not None and _travel(fit, points[-1, 0]) > PROBE_TRAVEL
        if not gone and target + PROBE_STEP <= PROBE_MAX:
            return self._regulate(sim, g, target + PROBE_STEP)
        self._fit = fit
        self._probe = []
        return HOLD_N

    # ---- expert: motion ------------------------------------------------------------------------
    @staticmethod
    def _carry(tip, center, goal_z) -> np.ndarray:
        """Next tip position: rise to the cruise height, travel over ``center``, descend to ``goal_z``."""
        cruise = max(SOURCE_H, BEAKER_H) + CRUISE
        lateral = np.linalg.norm((tip - center)[:2])
        if lateral > 0.015 and tip[2] < cruise - 0.02:
            return step_toward(tip, np.array([tip[0], tip[1], cruise]), 0.008)  # up, clear of the rims
        if lateral > 0.008:
            return step_toward(tip, np.array([center[0], center[1], max(tip[2], cruise - 0.02)]), 0.008)
        return step_toward(tip, np.array([center[0], center[1], goal_z]), 0.005)  # down, centring

    @staticmethod
    def _grasp(go, pinch, bulb, g):
        """From above, the open pinch comes down round the bulb, then closes on it."""
        near = np.linalg.norm(pinch - bulb)
        hand_open = g < -0.7
        if near < 0.004 or (near < 0.012 and not hand_open):
            rate = TOUCH_RATE if g > -0.3 else CLOSE_RATE  # meet the bulb gently
            return go(step_toward(pinch, bulb, 0.004), min(g + rate, HOLD_N))
        above = bulb + [0.0, 0.0, 0.06]
        lateral = np.linalg.norm((pinch - bulb)[:2])
        if hand_open and lateral < 0.004:
            return go(step_toward(pinch, bulb, 0.006), -1.0)  # straight down round the bulb
        if pinch[2] < bulb[2] + 0.04 and lateral > 0.01:
            return go(step_toward(pinch, np.array([pinch[0], pinch[1], above[2]]), 0.012), -1.0)
        return go(step_toward(pinch, above, 0.012), -1.0)


def _two_pieces(force: np.ndarray, aperture: np.ndarray) -> np.ndarray | None:
    """Aperture over force as two pieces meeting at the bulb's give, the split with the least
    squared error: below it ``a = c0 + c1 f^(1/3)`` (the pads' contacts alone, stiffening as they
    press in), past it ``a = d0 + d1 f`` (the cheeks giving as well). Returns ``(c0, c1, d0, d1)``,
    or None when no split makes the second piece fall."""
    best = None
    root = force ** CONTACT_POWER
    for j in range(3, len(force) - 1):
        lo, hi = np.polyfit(root[:j], aperture[:j], 1), np.polyfit(force[j:], aperture[j:], 1)
        err = (((np.polyval(lo, root[:j]) - aperture[:j]) ** 2).sum()
               + ((np.polyval(hi, force[j:]) - aperture[j:]) ** 2).sum())
        if hi[0] < 0 and (best is None or err < best[0]):
            best = (err, np.array([lo[1], lo[0], hi[1], hi[0]]))
    return None if best is None else best[1]


def _travel(fit: np.ndarray, force: float) -> float:
    """Both cheeks' travel (m) at ``force`` by the two-piece fit: aperture lost beyond the contacts'."""
    c0, c1, d0, d1 = fit
    return float(c0 + c1 * force ** CONTACT_POWER - (d0 + d1 * force))


def _pinch_geometry(sim, width: float):
    """The pinch of a bulb ``width`` wide, from the hand's kinematics: ``(touch, squeeze, line,
    midpoint)``. ``touch`` (12,) puts the thumb and index pad centres ``width`` plus two pad radii
    apart; ``squeeze`` (12,) is the servo offset per newton that makes each pad push along the
    thumb-index ``line`` (J^T n / kp: no drag along the faces); ``midpoint`` lies between the pads
    (hand frame, from the palm site)."""
    m = sim.model
    d = mujoco.MjData(m)
    hb = sim.ik.hand_body
    ti, ii = sim.geom_id("thumb_pad"), sim.geom_id("index_pad")

    def pads(c):
        q = HOME.copy()
        q[N_ARM:] = OPEN_P + c * GRIP_DIR
        d.qpos[sim.qpos_adr] = q
        mujoco.mj_forward(m, d)
        r, p0 = d.xmat[hb].reshape(3, 3), d.site_xpos[sim.palm_site]
        return r, r.T @ (d.geom_xpos[ti] - p0), r.T @ (d.geom_xpos[ii] - p0)

    lo, hi = 0.0, 1.0
    for _ in range(40):  # the aperture shrinks as c grows
        c = 0.5 * (lo + hi)
        _, t, i = pads(c)
        lo, hi = (c, hi) if np.linalg.norm(i - t) > width + 2 * PAD_RADIUS else (lo, c)
    r, t, i = pads(c)
    line = (i - t) / np.linalg.norm(i - t)
    squeeze = np.zeros(len(HAND_JOINTS))
    jac = np.zeros((3, m.nv))
    for geom, push, finger in ((ti, line, "thumb"), (ii, -line, "index")):
        mujoco.mj_jacGeom(m, d, jac, None, geom)
        for name in PINCH_JOINTS:
            if name.startswith(finger):
                dof = m.jnt_dofadr[sim.joint_id(name)]
                squeeze[HAND_JOINTS.index(name)] = jac[:, dof] @ (r @ push) / PINCH_KP
    return OPEN_P + c * GRIP_DIR, squeeze, line, 0.5 * (t + i)


def _pinch_rotation(line: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """Hand rotation that lays the thumb-to-index ``line`` (hand frame) along the horizontal
    ``axis`` (world), the fingers pointing as far down as that allows."""
    fingers = np.array([0.0, 0.0, 1.0])
    e2 = fingers - (fingers @ line) * line
    e2 /= np.linalg.norm(e2)
    down = np.array([0.0, 0.0, -1.0])
    f2 = down - (down @ axis) * axis
    f2 /= np.linalg.norm(f2)
    return np.stack([axis, f2, np.cross(axis, f2)], 1) @ np.stack([line, e2, np.cross(line, e2)], 1).T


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
