"""The robot, built in code with ``mujoco.MjSpec``: a UR-like 6-joint arm and a 12-joint hand.

Hand frame (the ``hand`` body, after ``wrist_3``): ``z`` points along the fingers, ``x`` out of
the palm (the palmar normal), ``y`` across the palm toward the index finger. Flexion joints turn
about their link's ``+y`` and curl a finger toward the palmar side. The thumb's first joint swings
it from beside the palm (0) to in front of it, opposing the fingers (about 1.6 rad).

The 18 joints, in proprio / action order [SPEC 1]: 6 arm joints, then thumb 3, index 3,
middle 2, ring 2, little 2. Every joint has a position servo; the action is the vector of
absolute joint targets. Arm servos are stiff (kp 2000 / 500 N m/rad) with gravity compensation;
hand servos are soft (kp 3 N m/rad, torque limited to 1.2 N m) so grasps stay gentle.
"""
from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from retouch_rl.envs.config import SimConfig
from retouch_rl.envs.spec_utils import (
    ARM_CONAFFINITY,
    ARM_CONTYPE,
    FINGER_CONAFFINITY,
    FINGER_CONTYPE,
    frame_quat,
    look_at_quat,
    set_contact,
)
from retouch_rl.envs.tactile import PAD_RADIUS, add_tactile_pad

ARM_JOINTS = ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")
HAND_JOINTS = (
    "thumb_rot", "thumb_mcp", "thumb_ip",
    "index_abd", "index_mcp", "index_pip",
    "middle_mcp", "middle_pip",
    "ring_mcp", "ring_pip",
    "little_mcp", "little_pip",
)
JOINTS = ARM_JOINTS + HAND_JOINTS

# Joint ranges (rad), in JOINTS order.
JOINT_RANGES = np.array(
    [
        (-3.1, 3.1), (-2.2, 2.2), (-2.7, 2.7), (-3.1, 3.1), (-2.0, 2.0), (-3.1, 3.1),
        (0.0, 1.7), (-0.2, 1.4), (-0.2, 1.6),
        (-0.3, 0.3), (-0.2, 1.6), (-0.1, 1.8),
        (-0.2, 1.6), (-0.1, 1.8),
        (-0.2, 1.6), (-0.1, 1.8),
        (-0.2, 1.6), (-0.1, 1.8),
    ]
)

# Home posture: hand above the table in front of the robot, fingers down, hand open.
HOME = np.array([0.0, 0.173, 1.369, 1.6, 0.0, 0.0] + [0.0] * 12)  # palm centre at (0.45, 0, 0.35)

# Arm servo gains, joint damping (N m s/rad), armature and torque limits, per arm joint.
ARM_KP = (2000.0, 2000.0, 2000.0, 500.0, 500.0, 500.0)
ARM_DAMPING = (120.0, 120.0, 60.0, 15.0, 15.0, 10.0)
ARM_ARMATURE = (0.2, 0.2, 0.1, 0.02, 0.02, 0.02)
ARM_FORCE = (400.0, 400.0, 250.0, 80.0, 80.0, 60.0)
HAND_KP, HAND_FORCE, HAND_DAMPING, HAND_ARMATURE = 3.0, 1.2, 0.3, 0.002

# Arm geometry (m): base height, upper arm, forearm, wrist links.
BASE_H, UPPER, FORE, WRIST1, WRIST2 = 0.08, 0.42, 0.39, 0.08, 0.06

# Hand geometry (m). Fingers sit on the palm's distal edge at PALM_TOP, index at +y.
PALM_HALF = (0.012, 0.042, 0.045)
PALM_CENTER_Z = 0.075
PALM_TOP = PALM_CENTER_Z + PALM_HALF[2]
HEEL_HALF = (0.011, 0.04, 0.0135)
FINGER_Y = {"index": 0.0315, "middle": 0.0105, "ring": -0.0105, "little": -0.0315}
PROXIMAL = {"thumb": 0.050, "index": 0.045, "middle": 0.048, "ring": 0.045, "little": 0.038}
DISTAL = 0.020  # distal phalanx length before the pad
LINK_RADIUS = 0.008
PAD_TILT = 0.45  # rad: the pad's normal leans from palmar toward the tip
THUMB_PIVOT = (PALM_HALF[0], 0.032, 0.09)
THUMB_OFFSET = 0.045  # distance from the thumb pivot to the thumb's first flexion joint

ROBOT_RGBA = (0.55, 0.58, 0.62, 1.0)
HAND_RGBA = (0.25, 0.27, 0.30, 1.0)


@dataclass(frozen=True)
class RobotNames:
    """Names of the model elements the env and the experts look up."""

    joints: tuple[str, ...] = JOINTS
    hand_body: str = "hand"
    palm_site: str = "palm_center"
    grasp_site: str = "grasp_center"
    wrist_camera: str = "wrist"


def _hinge(body, name: str, axis, rng, damping: float, armature: float):
    j = body.add_joint(name=name, type=mujoco.mjtJoint.mjJNT_HINGE, axis=list(axis), range=list(rng))
    j.damping = [damping, 0.0, 0.0] if np.ndim(j.damping) else damping
    j.armature = armature
    return j


def _arm_geom(body, cfg, **kw):
    g = body.add_geom(rgba=list(ROBOT_RGBA), **kw)
    set_contact(g, cfg, contype=ARM_CONTYPE, conaffinity=ARM_CONAFFINITY, condim=3)
    return g


def _finger_geom(body, cfg, **kw):
    g = body.add_geom(rgba=list(HAND_RGBA), **kw)
    set_contact(g, cfg, contype=FINGER_CONTYPE, conaffinity=FINGER_CONAFFINITY, condim=4)
    return g


def _add_finger(spec, parent, finger: str, joints: tuple[str, ...], cfg) -> None:
    """A two-link finger on ``parent``: [abduction], proximal flexion, distal flexion and pad."""
    rng = dict(zip(JOINTS, JOINT_RANGES))
    prox = parent.add_body(name=f"{finger}_proximal")
    prox.gravcomp = 1.0
    for name in joints[:-1]:
        axis = (1, 0, 0) if name.endswith("abd") else (0, 1, 0)
        _hinge(prox, name, axis, rng[name], HAND_DAMPING, HAND_ARMATURE)
    length = PROXIMAL[finger]
    _finger_geom(prox, cfg, type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[LINK_RADIUS, 0, 0],
                 fromto=[0, 0, 0.004, 0, 0, length - 0.004], mass=0.02)
    dist = prox.add_body(name=f"{finger}_distal", pos=[0, 0, length])
    dist.gravcomp = 1.0
    _hinge(dist, joints[-1], (0, 1, 0), rng[joints[-1]], HAND_DAMPING, HAND_ARMATURE)
    _finger_geom(dist, cfg, type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[LINK_RADIUS * 0.9, 0, 0],
                 fromto=[-0.001, 0, 0.004, -0.001, 0, DISTAL - 0.004], mass=0.01)
    # Pad frame: -z is the outward normal, leaning from palmar (+x) toward the tip (+z).
    normal = np.array([np.cos(PAD_TILT), 0.0, np.sin(PAD_TILT)])
    distal_dir = np.array([-np.sin(PAD_TILT), 0.0, np.cos(PAD_TILT)])
    center = np.array([PAD_RADIUS - LINK_RADIUS * 0.9 - 0.0005, 0.0, DISTAL])
    add_tactile_pad(spec, dist, finger, center, frame_quat(x_axis=-distal_dir, z_axis=-normal), cfg)
    dist.add_site(name=f"{finger}_tip", pos=list(center + normal * PAD_RADIUS), size=[0.002, 0, 0], group=5)


def _add_arm(spec: mujoco.MjSpec, cfg: SimConfig):
    """The 6-joint arm on the table at the world origin; returns the last (wrist_3) body."""
    rng = dict(zip(JOINTS, JOINT_RANGES))
    world = spec.worldbody
    base = world.add_body(name="arm_base")
    _arm_geom(base, cfg, type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.07, BASE_H / 2, 0], pos=[0, 0, BASE_H / 2])
    chain = [
        # name, parent offset, joint axis, geom fromto (local), radius, mass
        ("shoulder", (0, 0, BASE_H), (0, 0, 1), (0, 0, 0, 0, 0, 0.06), 0.06, 3.0),
        ("upper_arm", (0, 0, 0.06), (0, 1, 0), (0, 0, 0, 0, 0, UPPER), 0.05, 4.0),
        ("forearm", (0, 0, UPPER), (0, 1, 0), (0, 0, 0, 0, 0, FORE), 0.04, 2.5),
        ("wrist_link_1", (0, 0, FORE), (0, 1, 0), (0, 0, 0, 0, 0, WRIST1), 0.035, 0.8),
        ("wrist_link_2", (0, 0, WRIST1), (1, 0, 0), (0, 0, 0, 0, 0, WRIST2), 0.035, 0.6),
        ("hand", (0, 0, WRIST2), (0, 0, 1), (0, 0, -0.01, 0, 0, 0.01), 0.03, 0.4),
    ]
    parent = base
    for k, (name, pos, axis, fromto, radius, mass) in enumerate(chain):
        body = parent.add_body(name=name, pos=list(pos))
        body.gravcomp = 1.0
        jname = ARM_JOINTS[k]
        _hinge(body, jname, axis, rng[jname], ARM_DAMPING[k], ARM_ARMATURE[k])
        _arm_geom(body, cfg, type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[radius, 0, 0], fromto=list(fromto), mass=mass)
        parent = body
    return parent


def _add_hand(spec: mujoco.MjSpec, hand, cfg: SimConfig) -> None:
    _arm_geom(hand, cfg, name="palm", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(PALM_HALF),
              pos=[0, 0, PALM_CENTER_Z], mass=0.4)
    hand.geoms[-1].rgba = list(HAND_RGBA)
    hand.add_site(name="palm_center", pos=[PALM_HALF[0], 0, PALM_CENTER_Z], size=[0.003, 0, 0], group=5)
    # The heel of the palm: a pad near the wrist, standing out on the palmar side, so a power grasp
    # cradles an object between palm, heel and the curled fingers (which push it wrist-ward).
    _arm_geom(hand, cfg, name="palm_heel", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(HEEL_HALF),
              pos=[PALM_HALF[0] + HEEL_HALF[0], 0, PALM_CENTER_Z - PALM_HALF[2] + HEEL_HALF[2]], mass=0.05)
    hand.geoms[-1].rgba = list(HAND_RGBA)
    # Where a power grasp holds a 3 cm-radius object: in front of the palm, between heel and fingers.
    hand.add_site(name="grasp_center", pos=[PALM_HALF[0] + 0.03, 0, PALM_TOP - 0.03], size=[0.003, 0, 0], group=5)
    for finger, y in FINGER_Y.items():
        mount = hand.add_body(name=f"{finger}_mount", pos=[0, y, PALM_TOP])
        joints = tuple(j for j in HAND_JOINTS if j.startswith(finger))
        _add_finger(spec, mount, finger, joints, cfg)
    pivot = hand.add_body(name="thumb_pivot", pos=list(THUMB_PIVOT))
    pivot.gravcomp = 1.0
    _hinge(pivot, "thumb_rot", (0, 0, -1), JOINT_RANGES[JOINTS.index("thumb_rot")], HAND_DAMPING, HAND_ARMATURE)
    _finger_geom(pivot, cfg, type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[LINK_RADIUS * 0.9, 0, 0],
                 fromto=[0, 0.006, 0, 0, THUMB_OFFSET - 0.01, 0], mass=0.02)
    pivot.geoms[-1].contype = 0  # the thumb's root link lies against the palm: no collisions
    pivot.geoms[-1].conaffinity = 0
    # At thumb_rot = 0 the thumb points along the fingers with its pad toward the palm's centre
    # line (-y); swung in front of the palm, the pad faces the palm and the fingers.
    mount = pivot.add_body(name="thumb_mount", pos=[0, THUMB_OFFSET, 0],
                           quat=list(frame_quat(x_axis=(0, -1, 0), z_axis=(0, 0, 1))))
    _add_finger(spec, mount, "thumb", ("thumb_mcp", "thumb_ip"), cfg)
    # Wrist camera: out on the palmar side near the wrist, looking along the fingers past the palm.
    cam_pos = [0.09, 0.0, 0.0]
    cam = hand.add_camera(name="wrist", pos=cam_pos, fovy=80.0)
    cam.quat = list(look_at_quat(cam_pos, [0.06, 0, 0.3], up=(1.0, 0.0, 0.0)))


def _add_actuators(spec: mujoco.MjSpec) -> None:
    for k, name in enumerate(JOINTS):
        act = spec.add_actuator(name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        arm = k < len(ARM_JOINTS)
        act.set_to_position(kp=ARM_KP[k] if arm else HAND_KP)
        act.ctrlrange = list(JOINT_RANGES[k])
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        force = ARM_FORCE[k] if arm else HAND_FORCE
        act.forcerange = [-force, force]
        act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE


def add_robot(spec: mujoco.MjSpec, cfg: SimConfig) -> RobotNames:
    """Add the arm, hand, pads, wrist camera and 18 servos to ``spec``."""
    hand = _add_arm(spec, cfg)
    _add_hand(spec, hand, cfg)
    _add_actuators(spec)
    return RobotNames()


def set_physics_options(spec: mujoco.MjSpec, cfg: SimConfig) -> None:
    """Solver settings for stable grasps (see ``SimConfig``)."""
    spec.compiler.degree = False
    opt = spec.option
    opt.timestep = cfg.timestep
    opt.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    opt.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    opt.impratio = cfg.impratio
    opt.noslip_iterations = cfg.noslip_iterations
    opt.iterations = cfg.iterations
    opt.solver = mujoco.mjtSolver.mjSOL_NEWTON


def add_cameras(spec: mujoco.MjSpec, target=(0.55, 0.0, 0.08)) -> None:
    """The two fixed external views: front (facing the robot) and side."""
    world = spec.worldbody
    for name, pos in (("front", (1.35, 0.0, 0.62)), ("side", (0.6, -0.95, 0.5))):
        world.add_camera(name=name, pos=list(pos), quat=list(look_at_quat(pos, target)), fovy=50.0)

