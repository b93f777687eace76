"""Taxel forces: per-taxel contact mechanics on a real MuJoCo fingertip pad.

A probe box on three slide joints (and, for twists, a hinge about the pad's normal), driven by
force and torque motors, presses, drags and twists against the index pad of the hand held at home.
"""
import mujoco
import numpy as np
import pytest

from retouch_rl.envs.config import SimConfig
from retouch_rl.envs.robot import HOME
from retouch_rl.envs.sensor import SensorConfig
from retouch_rl.envs.sim import TactileHandSim
from retouch_rl.envs.spec_utils import WORLD_CONAFFINITY, WORLD_CONTYPE, mat_to_quat, set_contact
from retouch_rl.envs.tactile import PAD_RADIUS, _pressure_weights
from retouch_rl.envs.task import Task
from retouch_rl.layout import builtin_layout
from retouch_rl.schema import FINGERS

BOX_HALF = 0.008
INDEX = FINGERS.index("index")


class PadProbe(Task):
    """A weightless box facing one fingertip pad, pushed and twisted by motors in the pad frame."""

    name = "ButtonPress"  # any valid name: the probe is used directly, never registered

    def __init__(self, finger: str = "index", twist: bool = False):
        super().__init__()
        self.finger = finger
        self.twist = twist

    def build(self, spec, cfg):
        body = spec.worldbody.add_body(name="probe", pos=[0.6, 0.3, 0.3])
        body.gravcomp = 1.0
        joints = [((1, 0, 0), "px", "SLIDE"), ((0, 1, 0), "py", "SLIDE"), ((0, 0, 1), "pz", "SLIDE")]
        for axis, name, kind in joints + [((0, 0, 1), "twist", "HINGE")] * self.twist:
            j = body.add_joint(name=name, type=getattr(mujoco.mjtJoint, f"mjJNT_{kind}"), axis=list(axis))
            j.damping = [5.0 if kind == "SLIDE" else 0.05, 0, 0]
            spec.add_actuator(name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        geom = body.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[BOX_HALF] * 3, mass=0.05)
        set_contact(geom, cfg, contype=WORLD_CONTYPE, conaffinity=WORLD_CONAFFINITY | 2 | 4)

    def reset(self, sim, rng):
        super().reset(sim, rng)
        mujoco.mj_forward(sim.model, sim.data)
        site = sim.site_id(f"{self.finger}_pad_frame")
        r = sim.data.site_xmat[site].reshape(3, 3)  # columns: pad x, y, z (inward normal)
        body = sim.body_id("probe")
        sim.model.body_pos[body] = sim.data.site_xpos[site] - r[:, 2] * (PAD_RADIUS + BOX_HALF + 0.001)
        sim.model.body_quat[body] = mat_to_quat(r)
        sim.model.actuator_gainprm[18:, 0] = 1.0  # motors: ctrl in N (N m for the twist)
        sim.model.actuator_biasprm[18:] = 0.0

    def evaluate(self, sim):
        return self.award(0.0)

    def expert(self, sim, blind=None):
        return HOME


def _push(sim, load, steps=60):
    """Hold the robot at home and load the probe with ``load`` = (fx, fy, fz[, twist]) in the pad
    frame for ``steps`` control steps; returns the taxel frame of the last step."""
    m, d = sim.model, sim.data
    load = (list(load) + [0.0] * 4)[: m.nu - 18]
    for _ in range(steps):
        d.ctrl[18:] = load
        d.ctrl[:18] = HOME
        for _ in range(sim.cfg.substeps):
            mujoco.mj_step(m, d)
    return sim.reader.read(d).astype(np.float64)


def _solver_pad_force(sim, finger):
    """Sum of ``mj_contactForce`` over the pad's contacts, in the pad frame (computed here, apart
    from the reader)."""
    m, d = sim.model, sim.data
    pad = sim.reader.pads[finger]
    r = d.site_xmat[pad.site].reshape(3, 3)
    total, f6 = np.zeros(3), np.zeros(6)
    for i in range(d.ncon):
        c = d.contact[i]
        if pad.geom not in (c.geom1, c.geom2):
            continue
        mujoco.mj_contactForce(m, d, i, f6)
        on_geom2 = c.frame.reshape(3, 3).T @ f6[:3]
        total += r.T @ (on_geom2 if c.geom2 == pad.geom else -on_geom2)
    return total


@pytest.fixture(scope="module")
def sim():
    return TactileHandSim(PadProbe("index"), cfg=SimConfig(sensor=SensorConfig.ideal()))


@pytest.fixture(scope="module")
def twist_sim():
    return TactileHandSim(PadProbe("index", twist=True), cfg=SimConfig(sensor=SensorConfig.ideal()))


def _contact_axes(sim, finger):
    """(normal into the pad, tangent 1, tangent 2) of the pad's one contact, in the pad frame."""
    d = sim.data
    pad = sim.reader.pads[finger]
    r = d.site_xmat[pad.site].reshape(3, 3)
    (i,) = [i for i in range(d.ncon) if pad.geom in (d.contact[i].geom1, d.contact[i].geom2)]
    axes = d.contact[i].frame.reshape(3, 3) @ r
    sign = 1.0 if d.contact[i].geom2 == pad.geom else -1.0
    return sign * axes[0], axes[1], axes[2]


@pytest.mark.parametrize("load, twist", [((0.0, 0.0, 3.0), False), ((1.2, -0.8, 3.0), False),
                                         ((0.0, 0.0, 3.0, 0.002), True)])
def test_taxel_forces_sum_to_the_solver_contact_force(sim, twist_sim, load, twist):
    sim = twist_sim if twist else sim
    sim.reset(0)
    frame = _push(sim, load)
    solver = _solver_pad_force(sim, INDEX)
    assert np.linalg.norm(frame[INDEX].sum(0) - solver) / np.linalg.norm(solver) < 1e-6
    assert abs(solver[2] - 3.0) < 0.3  # the solver's normal force matches the applied press
    assert np.abs(frame[[i for i in range(5) if i != INDEX]]).max() == 0.0


def test_each_taxels_normal_force_follows_its_own_penetration(sim):
    sim.reset(0)
    frame = _push(sim, (0.5, 0.3, 4.0))
    normal, _, _ = _contact_axes(sim, INDEX)
    depth = sim.reader.depth(sim.data)[INDEX]
    lit = depth > 0
    assert lit.sum() >= 15
    n = frame[INDEX] @ normal
    ratio = n[lit] / depth[lit]
    assert np.allclose(ratio, ratio.mean(), rtol=1e-6)  # n_j = N depth_j / sum(depth)
    assert np.abs(frame[INDEX][~lit]).max() == 0.0  # no penetration, no force


def test_under_a_growing_drag_the_rim_slips_before_the_centre_and_before_the_box_slides(sim):
    """Cattaneo-Mindlin partial slip: the low-pressure rim reaches mu n first."""
    normal_load, mu = 3.0, sim.cfg.friction[0]
    shares, drifts = [], []
    for frac in (0.0, 0.3, 0.6, 0.85):
        sim.reset(0)
        _push(sim, (0, 0, normal_load), steps=30)
        x0 = sim.data.qpos[:3].copy()
        frame = _push(sim, (frac * mu * normal_load, 0, normal_load), steps=15)
        slip = sim.reader.slip[INDEX]
        lit = np.linalg.norm(frame[INDEX], axis=-1) > 0
        shares.append(slip[lit].mean())
        drifts.append(np.abs(sim.data.qpos[:3] - x0)[0])
        if 0 < slip[lit].mean() < 1:
            depth = sim.reader.depth(sim.data)[INDEX]
            assert depth[slip].mean() < depth[lit & ~slip].mean()  # the slipping taxels are the rim
            tangential = np.linalg.norm(frame[INDEX][:, :2], axis=-1)
            assert tangential[lit].std() > 0.1 * tangential[lit].mean()  # the shear varies across the pad
    assert shares[0] == 0.0
    assert all(b >= a for a, b in zip(shares, shares[1:])) and shares[-1] > shares[1]
    assert 0 < shares[2] < 1  # part stick, part slip ...
    assert drifts[2] < 1e-3  # ... while the box has not slid (under 1 mm)
    assert sim.reader.slip_share[INDEX] == pytest.approx(shares[-1])


def test_taxel_vectors_are_not_one_force_times_a_depth_map(sim):
    sim.reset(0)
    frame = _push(sim, (1.0, 0.5, 3.0))
    f = frame[INDEX]
    total = f.sum(0)
    norms = np.linalg.norm(f, axis=-1)
    on = norms > 0
    cos = f[on] @ total / (norms[on] * np.linalg.norm(total))
    assert cos.min() < 0.999


def test_a_twist_turns_the_shear_round_the_contact(twist_sim):
    sim = twist_sim
    sim.reset(0)
    _push(sim, (0, 0, 4.0), steps=30)
    frame = _push(sim, (0, 0, 4.0, 0.003), steps=10)
    normal, t1, t2 = _contact_axes(sim, INDEX)
    pad = sim.reader.pads[INDEX]
    d = sim.data
    (i,) = [i for i in range(d.ncon) if pad.geom in (d.contact[i].geom1, d.contact[i].geom2)]
    r = d.site_xmat[pad.site].reshape(3, 3)
    point = r.T @ (d.contact[i].pos - d.site_xpos[pad.site])
    f = frame[INDEX]
    lit = np.linalg.norm(f, axis=-1) > 0
    rel = pad.taxel_pos - point
    moment = (np.cross(rel[lit], f[lit]) @ normal)
    f6 = np.zeros(6)
    mujoco.mj_contactForce(sim.model, d, i, f6)
    assert abs(f6[3]) > 1e-4  # the solver carries a spin moment
    assert moment.sum() == pytest.approx(abs(f6[3]) * np.sign(moment.sum()), rel=1e-3)
    # Opposite sides of the contact are sheared in opposite directions.
    tang = np.stack([f @ t1, f @ t2], -1)
    side = rel @ t1
    far = lit & (np.abs(side) > 0.5 * np.abs(side[lit]).max())
    pos_side, neg_side = far & (side > 0), far & (side < 0)
    assert tang[pos_side, 1].mean() * tang[neg_side, 1].mean() < 0


def test_friction_shear_opposes_the_pads_sliding(sim):
    sim.reset(0)
    normal = 3.0
    _push(sim, [0.0, 0.0, normal], steps=30)
    # Drag the box toward +y of the pad harder than friction can hold: the pad slides toward -y
    # relative to the box, and the friction on the pad points along +y, bounded by mu * N.
    frame = _push(sim, [0.0, 6.0, normal], steps=15)
    shear = frame[INDEX].sum(0)
    assert shear[1] > 0.5
    mu = sim.cfg.friction[0]
    assert abs(shear[1]) <= mu * shear[2] * 1.05 + 1e-6


def test_taxels_follow_the_layout_order(sim):
    layout = builtin_layout()
    pos = sim.reader.pads[INDEX].taxel_pos  # (120, 3), pad frame
    rows, cols = layout.grid
    grid = pos.reshape(rows, cols, 3)
    along = np.arctan2(grid[..., 0], -grid[..., 2]).mean(1)
    assert np.all(np.diff(along) > 0)  # row 0 at the distal tip (most negative x), toward the base
    across = np.arctan2(grid[..., 1], -grid[..., 2])
    assert np.all(np.diff(across, axis=1) < 0)  # col 0 on the pad's left (+y), seen from outside
    radius = np.linalg.norm(pos, axis=1)
    assert np.allclose(radius, PAD_RADIUS + 0.0005, atol=1e-6)  # skin 0.5 mm proud of the pad


def test_every_finger_has_a_120_taxel_pad(sim):
    frame = sim.reader.read(sim.data)
    assert frame.shape == (5, 120, 3) and frame.dtype == np.float32


def test_several_contacts_on_a_pad_are_spread_around_their_own_points(sim):
    pos = sim.reader.pads[INDEX].taxel_pos
    depth = np.full(120, 1e-4)
    for j in (5, 115):  # a taxel in row 0 and one in row 11
        w = _pressure_weights(depth, pos, pos[j], True, 0.003)
        assert np.isclose(w.sum(), 1.0) and w.argmax() == j
    # No taxel has depth: the Gaussian alone still places the force and conserves it.
    w0 = _pressure_weights(np.zeros(120), pos, pos[5], False, 0.003)
    assert np.isclose(w0.sum(), 1.0) and w0.argmax() == 5
