"""Cob Grasp: pinch a small corn cob standing in a holder on a pedestal, lift it and hold it
without slip [SPEC 7].

Rubric (the paper's): 0.4 once the cob is lifted (its base >= ``LIFT`` above the pedestal, the
hand touching it); +0.3 once it is lifted in a stable pinch (thumb pad and an index or middle pad
on it, upright within ``MAX_TILT``); +0.3 once that pinch has held for ``HOLD_S`` with the cob
moving less than ``SLIP`` in the hand (success). Added for touch [SPEC 10]: a pad pressing the
cob harder than its crush limit for ``crush_time`` crushes it: failure, credit 0.

Hidden per episode (``hidden_rng``; no camera shows them): the cob's maturity sets its mass, its
kernels' friction and their firmness. A young cob is light, tacky and tender, a mature one heavy,
glossy and firm (``mass``, ``friction`` and ``crush_force`` span their ranges together, friction
downward); mass and friction also vary on their own by ``spread``. Physics argues for the
coupling: with a crush limit independent of the load, the strongest safe squeeze would hold
every cob, so no window would exist per episode. Here the pinch that holds the cob,
``F_hold`` ~ (1.5 to 2) * m g / (2 mu) for this pinch, and the crush limit ~ 3 m g / (2 mu) move
together over a 15x range (0.1-2 N to 0.4-5.5 N): the window is [F_hold, crush_force], and a
fixed squeeze that holds a heavy, slick cob crushes a tender one. Below F_hold the pads slide up
the cob, which stays in its holder (or slips out of the hold).

Physics of the task's model (``build``), each for touch:

| change | why |
|---|---|
| thumb and index servos soft (``PINCH_KP`` 0.3 N m/rad, low damping and armature) | newton-scale pinch forces with fine resolution (a 0.1 rad target error is ~0.5 N at a pad); a gentle touch (low reflected inertia) |
| the cob's contacts take its own friction (geom priority) | the hidden friction acts between pad and cob (MuJoCo takes the larger of two frictions otherwise) |
| torsional friction at the pad's patch scale (1 mm), no rolling friction (condim 4) | the solver's spin moment must fit the 2-3 mm contact patch the taxel mechanics resolve, or every taxel reads slip at rest |
| the holder (pedestal and collar) decides its contacts with the cob: its own friction, nearly hard (``HOLDER_SOLIMP``) | a cob of any hidden mass or friction rests the same, and one of any mass takes a first touch the same, to a few nanometres (contact softness follows the cob's compile-time weight, which stays nominal); the first touch's slide of the pad still feels the friction (micrometres: at most one grey level in a few pixels) |
| a flat foot (box) under the cob | a cylinder's rim on a flat chattered (micro-rocking that grew differently for different masses, seen by the cameras); a box stands still on four corners |
| the collar's play 3 mm, its walls smooth | the cob's foot must not jam in it while the pinch takes the weight |
| ``implicit`` integrator, raised axial inertia | a thin spinning cob diverges otherwise (25 of 60 drop tests under ``implicitfast``) |

Expert: a precision pinch from above, thumb pad against index pad (middle, ring and little
curled: the middle pad can only reach the cob's side at 90 degrees, which would add shear). The
contact posture ``CONTACT`` puts both pad centres on one line through the cob's axis with each
contact at its pad's taxel centre; the hand is pitched so that line is level (derived in
``bind``). Each step, from the state:

- far: over the cob, hand open; then straight down until the pinch centre is at the cob's upper
  part; close, each finger's targets leading it by less as its pad nears the cob, until the
  pads touch (a touch of a few mN, which barely moves the cob);
- pinched: the thumb and index servos press the pads together with a commanded force (Jacobian
  transpose at the contact points), hold them in place across the pinch line and keep the tips
  from rolling; lift slowly until the cob is off its holder, then faster, to ``LIFT_TARGET``,
  and hold there;
- a cob held askew is set back in its holder and pinched again; one knocked over is left alone.

The force decision is the only difference between the two experts:

- full: the felt pinch force (``sim.contact_force`` of the thumb and index pads on the cob),
  scaled by ``exp(GRIP_GAIN * (slip - SLIP_SET))`` with ``slip`` the pads' incipient-slip share
  (``sim.pad_slip``): it tightens while the contact rims slip (the weight coming on during the
  lift) and eases while they stick, so it holds with the margin of ``SLIP_SET`` over the
  friction limit (about 1.8 m g / (2 mu)); contact is felt (``sim.pad_forces``);
- force-blind (``blind=v``): the pinch force is fixed at ``v`` N from the first touch, which it
  sees as the pads' geometric gap to the cob reaching zero. It reads the rigid poses of the cob
  (position, axis) and of the robot's bodies and pads, ``sim.proprio`` and the joint Jacobians,
  and nothing else: no contact list, force, slip or hidden property.

Setting ``position``: the pedestal stands in a ring around the training region (positions never
seen in training).

Known limit: under DAgger-style execution noise (30 % of commands perturbed by 0.01 rad on the
arm, 0.1 rad on the hand) the expert crushes or loses the cob on most seeds: the noise jolts
the pinch by ~0.5 N and the hand by 5-15 mm, as much as the narrow windows of the light cobs,
and the slip it causes makes the full expert tighten.
"""
from __future__ import annotations

import mujoco
import numpy as np

from retouch_rl.envs import params
from retouch_rl.envs.expert_utils import hand_down, hand_posture, reach, step_toward
from retouch_rl.envs.params import Param
from retouch_rl.envs.robot import HAND_JOINTS, JOINTS
from retouch_rl.envs.spec_utils import WORLD_CONAFFINITY, WORLD_CONTYPE, set_contact
from retouch_rl.envs.task import BlindSweep, Task, register_task

COB_RADIUS, COB_HALF = 0.012, 0.04  # m: a small cob, 8 cm tall
PEDESTAL_HALF = (0.03, 0.03, 0.06)
COLLAR = (0.015, 0.003, 0.006)  # inner half-width, wall half-thickness, half-height (m)
COLLAR_FRICTION = 0.1
HOLDER_SOLIMP = (0.9999, 0.9999, 0.001, 0.5, 2.0)  # pedestal and collar: nearly hard contacts
FOOT_HALF, FOOT_PROUD = (0.008, 0.008, 0.002), 0.0003  # m: the cob's foot (see ``build``)
NOMINAL_MASS = 0.08  # kg, the built model's; each episode sets its own
# A solid cylinder this thin has an axial inertia 8x below its transverse one; spinning (e.g.
# knocked off its pedestal) at the 2 ms step its explicit gyroscopic term then diverges in free
# flight (seen at ~40 rad/s). The axial inertia is raised to 2/3 of the transverse one, which
# keeps it stable beyond 200 rad/s and changes nothing a grasp depends on (mass, shape, friction).
AXIAL_INERTIA_RATIO = 2 / 3
TORSION_FRICTION = 0.001  # m: about the radius of a pad's contact patch
LIFT = 0.05  # m, the rubric's lift of the cob's base above the pedestal
MAX_TILT = 0.35  # rad
HOLD_S, SLIP = 3.0, 0.01  # s, m

# The pinch (hand frame): thumb pad against index pad; at ``CONTACT`` their centres lie on one
# line through the axis of a cob between them, each contact at its pad's taxel centre (solved
# from the hand's kinematics); the middle, ring and little fingers curled out of the way.
PINCH_JOINTS = ("thumb_rot", "thumb_mcp", "thumb_ip", "index_abd", "index_mcp", "index_pip")
CURLED = dict(middle_mcp=1.6, middle_pip=1.8, ring_mcp=1.6, ring_pip=1.8, little_mcp=1.6, little_pip=1.8)
CONTACT = hand_posture(thumb_rot=1.59, thumb_mcp=-0.1, thumb_ip=0.2, index_mcp=0.07, index_pip=0.81, **CURLED)
OPEN = hand_posture(thumb_rot=1.59, thumb_mcp=-0.2, thumb_ip=-0.2, index_mcp=-0.2, index_pip=0.3, **CURLED)
CLOSED = CONTACT + 0.1 * (CONTACT - OPEN)  # where closing aims: a little past the contact
PINCH_DEPTH = 0.022  # m, the pinch centre sits this far below the cob's top
PINCH_KP, PINCH_DAMPING, PINCH_ARMATURE = 0.3, 0.03, 0.0005  # N m/rad, N m s/rad, kg m^2
PAD_STIFFNESS, CENTRE_STIFFNESS = 300.0, 100.0  # N/m: pads across the pinch line; the pinch along it
PAD_TURN_STIFFNESS = 0.02  # N m/rad
PAD_RADIUS = 0.0095  # m, as built by ``tactile.add_tactile_pad``

# Expert.
CLOSE_LEAD = 30.0  # rad/m: closing targets lead a finger by this times its pad's gap ...
CLOSE_LEAD_RANGE = (0.001, 0.15)  # ... within these bounds (rad)
CLOSE_GAP = 0.001  # m: a touch is felt within this gap of the cob
FELT_FORCE = 0.003  # N on each pad: touched
HOLD_GAP = 0.0001  # m (see ``touched``)
TOUCH_FORCE = 0.1  # N: the least pinch the full expert commands
SLIP_SET, GRIP_GAIN = 0.35, 0.5  # the incipient-slip share held; per-step log gain of the grip
LIFT_TARGET = 0.10  # m, the expert lifts the cob's base this high
LIFT_START, LIFT_OFF = 0.0005, 0.002  # m per step until the base is LIFT_OFF up ...
LIFT_STEP = 0.0015  # ... then this


def _pitch(beta: float) -> np.ndarray:
    """Rotation by ``beta`` (rad) about y."""
    c, s = np.cos(beta), np.sin(beta)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


@register_task
class CobGrasp(Task):
    name = "CobGrasp"
    instruction = "pick up the corn cob"
    settings = ("standard", "position")
    timeout_s = 60.0
    # Ranges are (low, high); ``mass``, ``friction`` and ``crush_force`` run from a young to a
    # mature cob (friction from high to low), the same maturity for all three (module docstring).
    params = {
        "standard": {
            "height": Param((0.02, 0.10), "pedestal top above the table (m)", minimum=0.0),
            "x": Param((0.48, 0.58), "pedestal x, the training region (m)"),
            "y": Param((-0.08, 0.08), "pedestal y, the training region (m)"),
            "mass": Param((0.03, 0.15), "cob mass (kg), hidden", minimum=0.005),
            "friction": Param((0.4, 1.2), "cob-pad sliding friction, hidden (mature to young)", minimum=0.05),
            "crush_force": Param((0.37, 5.5), "pad force that crushes the cob (N), hidden", minimum=0.01),
            "spread": Param(0.1, "mass and friction vary on their own by this (log, +-), hidden", minimum=0.0),
            "crush_time": Param(0.1, "an overload crushes the cob when it lasts this long (s)", minimum=0.0),
        },
        "position": {
            "ring_x": Param((0.42, 0.64), "pedestal x: the ring's outer bounds (m)"),
            "ring_y": Param((-0.15, 0.15), "pedestal y: the ring's outer bounds (m)"),
            "margin": Param(0.01, "the ring keeps this far outside the training region (m)", minimum=0.0),
        },
    }
    disturbed_body = "cob"
    blind = BlindSweep("pinch_force", "N", (0.15, 0.25, 0.4, 0.6, 0.9, 1.3, 1.8, 2.5, 3.5, 5.0),
                       "the pinch force, fixed from the first touch (the full expert commands 0.1-5 N)")

    def build(self, spec, cfg):
        # Soft pinch servos (module docstring): newton-scale pinch forces with fine resolution.
        for name in PINCH_JOINTS:
            spec.actuator(name).set_to_position(kp=PINCH_KP)
            spec.joint(name).damping = [PINCH_DAMPING, 0.0, 0.0]
            spec.joint(name).armature = PINCH_ARMATURE
        ped = spec.worldbody.add_body(name="pedestal", pos=[0.53, 0.0, 0.06 - PEDESTAL_HALF[2]])
        g = ped.add_geom(name="pedestal", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(PEDESTAL_HALF),
                         rgba=[0.35, 0.45, 0.35, 1])
        set_contact(g, cfg, contype=WORLD_CONTYPE, conaffinity=WORLD_CONAFFINITY | 2 | 4, condim=3)
        # The holder decides its contacts with the cob (priority): its own friction, and nearly
        # hard (``HOLDER_SOLIMP``), so cobs of other hidden mass or friction rest alike, to the
        # nanometre (the cameras see no difference; module docstring).
        g.priority, g.solimp = 2, list(HOLDER_SOLIMP)
        w, t, hc = COLLAR
        top = PEDESTAL_HALF[2] + hc
        for k, (x, y, hx, hy) in enumerate([(w + t, 0, t, w + 2 * t), (-w - t, 0, t, w + 2 * t),
                                            (0, w + t, w, t), (0, -w - t, w, t)]):
            wall = ped.add_geom(name=f"collar_{k}", type=mujoco.mjtGeom.mjGEOM_BOX, size=[hx, hy, hc],
                                pos=[x, y, top], rgba=[0.3, 0.4, 0.3, 1])
            set_contact(wall, cfg, contype=WORLD_CONTYPE, conaffinity=WORLD_CONAFFINITY | 2 | 4, condim=3)
            # A smooth holder: the cob's foot must not jam in it when the pinch leans on the cob.
            wall.priority, wall.friction, wall.solimp = 2, [COLLAR_FRICTION, 0.0, 0.0], list(HOLDER_SOLIMP)
        spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICIT
        cob = spec.worldbody.add_body(name="cob", pos=[0.53, 0.0, 0.06 + COB_HALF])
        cob.add_freejoint(name="cob")
        cob.explicitinertial = True
        cob.mass, cob.inertia = NOMINAL_MASS, list(_inertia(NOMINAL_MASS))
        cob.ipos, cob.iquat = [0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]
        c = cob.add_geom(name="cob", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[COB_RADIUS, COB_HALF, 0],
                         rgba=[0.95, 0.8, 0.25, 1])
        set_contact(c, cfg, contype=WORLD_CONTYPE, conaffinity=WORLD_CONAFFINITY | 2 | 4, condim=4)
        c.solref = [0.008, 1.0]  # a thin, light body: a softer contact keeps the pinch stable
        c.priority = 1  # its contacts take its friction (set per episode), not the larger of two
        c.friction = [cfg.friction[0], TORSION_FRICTION, 0.0]
        # A flat foot under the cob's base, just proud of it: a box stands on the pedestal on four
        # steady corner contacts, where the cylinder's rim chattered (micro-rocking that grew
        # differently for different hidden masses and so showed to the cameras).
        foot = cob.add_geom(name="cob_foot", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(FOOT_HALF),
                            pos=[0, 0, -COB_HALF + FOOT_HALF[2] - FOOT_PROUD], rgba=[0.9, 0.7, 0.15, 1], mass=0.0)
        set_contact(foot, cfg, contype=WORLD_CONTYPE, conaffinity=WORLD_CONAFFINITY | 2 | 4, condim=3)
        for k in range(4):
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
        self.pad_body = {f: int(m.geom_bodyid[g]) for f, g in self.pads.items()}
        self.pinch_idx = np.array([HAND_JOINTS.index(j) for j in PINCH_JOINTS])
        self.pinch_dof = np.array([sim.dof_adr[JOINTS.index(j)] for j in PINCH_JOINTS])
        self.finger_idx = {f: np.array([HAND_JOINTS.index(j) for j in PINCH_JOINTS if j.startswith(f)])
                           for f in ("thumb", "index")}
        self._jac, self._jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        self.pad_local, self.pad_turn = _pad_places(sim, CONTACT, {f: self.pads[f] for f in ("thumb", "index")})
        # The pinch centre (midway between the pads, from the palm site) and the hand pitch that
        # levels the pinch line, so the cob stands upright between the pads.
        self.pinch_local = (self.pad_local["thumb"] + self.pad_local["index"]) / 2 - m.site_pos[sim.palm_site]
        sep = self.pad_local["thumb"] - self.pad_local["index"]
        self.rot = hand_down() @ _pitch(np.arctan2(sep[2], sep[0]))

    def reset(self, sim, rng):
        super().reset(sim, rng)
        m, d = sim.model, sim.data
        p = self.p
        self.height = params.draw(rng, p.height)
        self.xy = _position(rng, self.physical_setting, p)
        m.body_pos[self.pedestal] = [*self.xy, self.height - PEDESTAL_HALF[2]]
        d.qpos[self.qadr: self.qadr + 7] = [*self.xy, self.height + COB_HALF + FOOT_PROUD, 1, 0, 0, 0]
        # Hidden: the cob's maturity sets its mass, its friction and the pinch that crushes it;
        # mass and friction also vary on their own by up to ``spread`` (log) about that trend.
        h = self.hidden_rng
        maturity = h.uniform()
        jitter = h.uniform(-p.spread, p.spread, size=2)
        mass = _span(p.mass, maturity) * np.exp(jitter[0])
        mu = _span(p.friction, 1.0 - maturity) * np.exp(jitter[1])
        crush = _span(p.crush_force, maturity)
        m.body_mass[self.body] = mass
        m.body_inertia[self.body] = _inertia(mass)
        m.geom_friction[self.geom, 0] = mu
        self.set_hidden(mass=mass, friction=mu, crush_force=crush)
        self.crush = crush
        self.crush_steps = 0
        self.held_since: float | None = None
        self.hold_ref: np.ndarray | None = None

    # ---- state ---------------------------------------------------------------------------------
    def base_lift(self, sim) -> float:
        """Height (m) of the cob's foot above the pedestal top, tilt ignored."""
        return float(sim.data.xpos[self.body][2] - COB_HALF - FOOT_PROUD - self.height)

    def tilt(self, sim) -> float:
        """Angle (rad) of the cob's axis from the vertical."""
        return float(np.arccos(np.clip(sim.data.xmat[self.body][8], -1, 1)))

    def in_hand(self, sim) -> np.ndarray:
        """(3,) the cob's position in the hand frame (m)."""
        d = sim.data
        hand = sim.ik.hand_body
        return d.xmat[hand].reshape(3, 3).T @ (d.xpos[self.body] - d.xpos[hand])

    def touching(self, sim) -> set[int]:
        """Geoms of the hand that touch the cob (the rubric's contact list)."""
        d = sim.data
        n = d.ncon
        g1, g2 = d.contact.geom1[:n], d.contact.geom2[:n]
        other = np.where(g1 == self.geom, g2, np.where(g2 == self.geom, g1, -1))
        return set(other[(other >= 0)][self.hand_geom[other[other >= 0]]].tolist())

    def pinched(self, sim, touching: set[int] | None = None) -> bool:
        """Thumb pad and index or middle pad on the cob."""
        t = self.touching(sim) if touching is None else touching
        return self.pads["thumb"] in t and (self.pads["index"] in t or self.pads["middle"] in t)

    def pinch_force(self, sim) -> float:
        """The hardest press of a pinching pad on the cob (N): what crushes it."""
        return max(sim.contact_force(g, self.geom) for g in self.pads.values())

    # ---- rubric --------------------------------------------------------------------------------
    def evaluate(self, sim):
        self.crush_steps = self.crush_steps + 1 if self.pinch_force(sim) > self.crush else 0
        if self.crush_steps * sim.cfg.control_dt > self.p.crush_time - 1e-9:
            return self.award(0.0, failure="the cob was crushed", keep_best=False,
                              lifted=False, stable_grasp=False, held=False)
        touch = self.touching(sim)
        lifted = self.base_lift(sim) >= LIFT and len(touch) > 0
        stable = lifted and self.pinched(sim, touch) and self.tilt(sim) <= MAX_TILT
        if stable and self.held_since is not None and np.linalg.norm(self.in_hand(sim) - self.hold_ref) > SLIP:
            stable_hold = False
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
    def pad_gaps(self, sim) -> dict[str, float]:
        """Gap (m) between the thumb's and the index's pad and the cob's side, from their poses;
        inf where a pad is past the cob's ends."""
        d = sim.data
        cob, axis = d.xpos[self.body], d.xmat[self.body].reshape(3, 3)[:, 2]
        gaps = {}
        for f in ("thumb", "index"):
            v = d.geom_xpos[self.pads[f]] - cob
            along = v @ axis
            side = np.linalg.norm(v - along * axis) - COB_RADIUS - PAD_RADIUS
            gaps[f] = np.inf if abs(along) > COB_HALF - 0.004 else side
        return gaps

    def pad_gap(self, sim) -> float:
        """The larger of the two pads' gaps (m)."""
        return max(self.pad_gaps(sim).values())

    def close(self, sim) -> np.ndarray:
        """(12,) hand targets closing each pad toward the cob, slower as its own gap shrinks: a
        touch that barely moves the cob, so its mass and friction do not show."""
        q = sim.proprio[6:].astype(np.float64)
        hand = CLOSED.copy()
        for f, gap in self.pad_gaps(sim).items():
            idx = self.finger_idx[f]
            hand[idx] = step_toward(q[idx], CLOSED[idx], np.clip(CLOSE_LEAD * gap, *CLOSE_LEAD_RANGE))
        return hand

    def press(self, sim, force: float) -> np.ndarray:
        """(12,) hand targets whose servo torques press the thumb and index pads toward each
        other with ``force`` N, and hold them stiffly (``PAD_STIFFNESS``) at their contact-posture
        places across that line and, in common, along it (Jacobian transpose)."""
        m, d = sim.model, sim.data
        hand_rot = d.xmat[sim.ik.hand_body].reshape(3, 3)
        c = {f: d.geom_xpos[self.pads[f]] for f in ("thumb", "index")}
        want = {f: d.xpos[sim.ik.hand_body] + hand_rot @ self.pad_local[f] for f in c}
        n = (c["index"] - c["thumb"]) / max(np.linalg.norm(c["index"] - c["thumb"]), 1e-9)
        # Centring the pinch on its place: at most half the squeeze, or a pad would let go.
        centre = np.clip(CENTRE_STIFFNESS * n @ ((want["thumb"] + want["index"]) - (c["thumb"] + c["index"])) / 2,
                         -force / 2, force / 2)
        tau = np.zeros(m.nv)
        for f, sign in (("thumb", 1.0), ("index", -1.0)):
            e = want[f] - c[f]
            push = sign * force * n + PAD_STIFFNESS * (e - (e @ n) * n) + centre * n
            # At the contact point: the friction there has a lever about the pad centre.
            mujoco.mj_jac(m, d, self._jac, self._jacr, c[f] + sign * PAD_RADIUS * n, self.pad_body[f])
            # The nearly straight thumb can turn its tip about the pad centre without moving it:
            # a turning stiffness keeps the pads from rolling off their taxel centres.
            turn = _rotation_error(hand_rot @ self.pad_turn[f] @ d.xmat[self.pad_body[f]].reshape(3, 3).T)
            tau += self._jac.T @ push + self._jacr.T @ (PAD_TURN_STIFFNESS * turn)
        hand = CONTACT.copy()
        q = sim.proprio[6:].astype(np.float64)
        hand[self.pinch_idx] = q[self.pinch_idx] + tau[self.pinch_dof] / PINCH_KP
        return hand

    def touched(self, sim, blind, gap: float) -> bool:
        """The thumb and index pads are on the cob: seen from the poses (blind), or felt (full):
        both pads, or one while the other is within ``HOLD_GAP`` (a pinch that just let a pad
        bounce off stays a pinch)."""
        if blind is not None:
            return gap < HOLD_GAP
        felt = sim.pad_forces()[:2, 2] > FELT_FORCE
        return gap < CLOSE_GAP and bool(felt.all() or (felt.any() and gap < HOLD_GAP))

    def grip_force(self, sim, blind) -> float:
        """The pinch force (N) to command: ``blind``, or (full) the felt pinch force (the thumb's
        and index's mean) scaled up while the pads slip more than ``SLIP_SET`` and down while they
        slip less."""
        if blind is not None:
            return blind
        felt = np.mean([sim.contact_force(self.pads[f], self.geom) for f in ("thumb", "index")])
        slip = sim.pad_slip()[:2].mean()
        return max(max(felt, TOUCH_FORCE) * np.exp(GRIP_GAIN * (slip - SLIP_SET)), TOUCH_FORCE)

    def expert(self, sim, blind=None):
        d = sim.data
        rot = self.rot
        cob = d.xpos[self.body].copy()
        axis = d.xmat[self.body].reshape(3, 3)[:, 2]
        top = cob + COB_HALF * axis
        grasp = cob + (COB_HALF - PINCH_DEPTH) * axis
        palm = d.site_xpos[sim.palm_site]
        pinch = palm + d.xmat[sim.ik.hand_body].reshape(3, 3) @ self.pinch_local

        def go(target, hand):
            return reach(sim, sim.palm_site, target - rot @ self.pinch_local, hand, rot)

        tilt = self.tilt(sim)
        if tilt > 0.6:
            return go(step_toward(pinch, np.array([pinch[0], pinch[1], top[2] + 0.12]), 0.01), OPEN)
        lateral = np.linalg.norm((pinch - grasp)[:2])
        gap = self.pad_gap(sim)
        if self.touched(sim, blind, gap) and lateral < 0.01:
            hand = self.press(sim, self.grip_force(sim, blind))
            if tilt > MAX_TILT:
                if self.base_lift(sim) > 0.004:
                    return go(step_toward(pinch, pinch - [0, 0, self.base_lift(sim)], 0.004), hand)
                return go(pinch, OPEN)
            # Up until the base is LIFT_TARGET above the pedestal, the pinch centred on the cob.
            goal = np.array([grasp[0], grasp[1], pinch[2] + LIFT_TARGET - self.base_lift(sim)])
            # Slowly until the cob is off its holder (the pads take its weight), then faster.
            step = LIFT_STEP if self.base_lift(sim) > LIFT_OFF else LIFT_START
            return go(step_toward(pinch, goal, step), hand)
        near = np.linalg.norm(pinch - grasp)
        if near < 0.006 and gap < np.inf:
            return go(step_toward(pinch, grasp, 0.006), self.close(sim))
        hand_open = np.abs(sim.proprio[6:] - OPEN).max() < 0.3
        cruise = top[2] + 0.05
        if hand_open and lateral < 0.006 and pinch[2] < cruise + 0.01:
            return go(step_toward(pinch, grasp, 0.006), OPEN)
        if pinch[2] < top[2] + 0.03 and lateral > 0.015:
            return go(step_toward(pinch, np.array([pinch[0], pinch[1], cruise]), 0.012), OPEN)
        return go(step_toward(pinch, np.array([grasp[0], grasp[1], cruise]), 0.012), OPEN)


def _pad_places(sim, hand: np.ndarray, pads: dict) -> tuple[dict, dict]:
    """Pad centres and pad-body rotations (hand frame) with the hand at posture ``hand``."""
    m = sim.model
    d = mujoco.MjData(m)
    d.qpos[sim.qpos_adr[6:]] = hand
    mujoco.mj_kinematics(m, d)
    b = sim.ik.hand_body
    rot = d.xmat[b].reshape(3, 3)
    places = {f: rot.T @ (d.geom_xpos[g] - d.xpos[b]) for f, g in pads.items()}
    turns = {f: rot.T @ d.xmat[m.geom_bodyid[g]].reshape(3, 3) for f, g in pads.items()}
    return places, turns


def _rotation_error(r: np.ndarray) -> np.ndarray:
    """Axis * angle (rad) of the rotation matrix ``r``."""
    quat, vel = np.zeros(4), np.zeros(3)
    mujoco.mju_mat2Quat(quat, r.reshape(9))
    mujoco.mju_quat2Vel(vel, quat, 1.0)
    return vel


def _span(value, u: float) -> float:
    """The point ``u`` in [0, 1] of a ``(low, high)`` range, geometrically (a number: itself)."""
    lo, hi = _bounds(value)
    return lo * (hi / lo) ** u


def _inertia(mass: float) -> np.ndarray:
    """Diagonal inertia (kg m^2) of the cob: a solid cylinder's transverse moment, and the axial
    moment raised to ``AXIAL_INERTIA_RATIO`` of it (see above)."""
    transverse = mass * (3 * COB_RADIUS**2 + (2 * COB_HALF) ** 2) / 12
    return np.array([transverse, transverse, AXIAL_INERTIA_RATIO * transverse])


def _position(rng: np.random.Generator, setting: str, p) -> np.ndarray:
    """The pedestal's (x, y): in the training region, or (``position``) in the ring around it."""
    if setting != "position":
        return np.array([params.draw(rng, p.x), params.draw(rng, p.y)])
    while True:
        q = np.array([params.draw(rng, p.ring_x), params.draw(rng, p.ring_y)])
        inside = [lo - p.margin <= v <= hi + p.margin for v, (lo, hi) in zip(q, (_bounds(p.x), _bounds(p.y)))]
        if not all(inside):
            return q


def _bounds(value) -> tuple[float, float]:
    """``(low, high)`` of a parameter value: a range, or a number (low = high)."""
    return (float(value[0]), float(value[1])) if isinstance(value, (tuple, list)) else (float(value),) * 2
