"""Taxel forces: a known press and a drag on a real MuJoCo fingertip pad."""
import mujoco
import numpy as np
import pytest

from retouch_rl.envs.robot import HOME
from retouch_rl.envs.sim import TactileHandSim
from retouch_rl.envs.spec_utils import WORLD_CONAFFINITY, WORLD_CONTYPE, mat_to_quat, set_contact
from retouch_rl.envs.tactile import PAD_RADIUS
from retouch_rl.envs.task import Task
from retouch_rl.layout import builtin_layout
from retouch_rl.schema import FINGERS

BOX_HALF = 0.008


class PadProbe(Task):
    """A weightless box on three slide joints, driven by force motors, facing one fingertip pad."""

    name = "ButtonPress"  # any valid name: the probe is used directly, never registered

    def __init__(self, finger: str = "index"):
        super().__init__()
        self.finger = finger

    def build(self, spec, cfg):
        body = spec.worldbody.add_body(name="probe", pos=[0.6, 0.3, 0.3])
        body.gravcomp = 1.0
        for axis, name in (((1, 0, 0), "px"), ((0, 1, 0), "py"), ((0, 0, 1), "pz")):
            j = body.add_joint(name=name, type=mujoco.mjtJoint.mjJNT_SLIDE, axis=list(axis))
            j.damping = [5.0, 0, 0]
            spec.add_actuator(name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        geom = body.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[BOX_HALF] * 3, mass=0.05)
        set_contact(geom, cfg, contype=WORLD_CONTYPE, conaffinity=WORLD_CONAFFINITY | 2 | 4)

    def reset(self, sim, rng):
        super().reset(sim, rng)
        mujoco.mj_forward(sim.model, sim.data)
        site = sim.site_id(f"{self.finger}_pad_frame")
        r = sim.data.site_xmat[site].reshape(3, 3)  # columns: pad x, y, z (inward normal)
        center = sim.data.site_xpos[site]
        body = sim.body_id("probe")
        sim.model.body_pos[body] = center - r[:, 2] * (PAD_RADIUS + BOX_HALF + 0.001)
        sim.model.body_quat[body] = mat_to_quat(r)
        sim.model.actuator_gainprm[18:21, 0] = 1.0  # force motors: ctrl in N
        sim.model.actuator_biasprm[18:21] = 0.0

    def evaluate(self, sim):
        return self.award(0.0)

    def expert(self, sim, blind=None):
        return HOME


def _push(sim, force, steps=60):
    """Hold the robot at home and push the probe with ``force`` (pad frame, N)."""
    for _ in range(steps):
        sim.data.ctrl[18:21] = force
        m, d = sim.model, sim.data
        d.ctrl[:18] = HOME
        for _ in range(sim.cfg.substeps):
            mujoco.mj_step(m, d)
    return sim.reader.read(sim.data), sim.reader.pad_contacts(sim.data)


@pytest.fixture(scope="module")
def sim():
    s = TactileHandSim(PadProbe("index"))
    s.model.nu  # compiled
    return s


def test_taxel_forces_sum_to_the_pad_contact_force(sim):
    sim.reset(0)
    frame, contacts = _push(sim, [0.0, 0.0, 3.0])
    finger = FINGERS.index("index")
    pad_force = sum(f for k, f, _ in contacts if k == finger)
    total = frame[finger].astype(np.float64).sum(0)
    # float32 output: relative error of the sum well under 1e-6 of the float64 solver force
    assert np.linalg.norm(total - pad_force) / np.linalg.norm(pad_force) < 1e-6
    assert abs(pad_force[2] - 3.0) < 0.1  # the solver's normal force matches the applied press
    assert np.abs(frame[[i for i in range(5) if i != finger]]).max() == 0.0


def test_a_flat_press_lights_many_taxels_with_positive_normal_force(sim):
    sim.reset(0)
    frame, _ = _push(sim, [0.0, 0.0, 4.0])
    fz = frame[FINGERS.index("index"), :, 2]
    assert (fz > 1e-4).sum() >= 20
    assert fz.min() >= -1e-6


def test_friction_shear_opposes_the_pads_sliding(sim):
    sim.reset(0)
    normal = 3.0
    _push(sim, [0.0, 0.0, normal], steps=30)
    # Drag the box toward +y of the pad harder than friction can hold: the pad slides toward -y
    # relative to the box, and the friction on the pad points along +y, bounded by mu * N.
    frame, _ = _push(sim, [0.0, 6.0, normal], steps=15)
    shear = frame[FINGERS.index("index")].sum(0)
    assert shear[1] > 0.5
    mu = sim.cfg.friction[0]
    assert abs(shear[1]) <= mu * shear[2] * 1.05 + 1e-6


def test_taxels_follow_the_layout_order(sim):
    layout = builtin_layout()
    pos = sim.reader.pads[FINGERS.index("index")].taxel_pos  # (120, 3), pad frame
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


def test_several_contacts_are_spread_around_their_own_points(sim):
    pad = sim.reader.pads[FINGERS.index("index")]
    pos = pad.taxel_pos
    tip, base = pos[5], pos[115]  # a taxel in row 0 and one in row 11
    depth = np.full(120, 1e-4)
    w = sim.reader._weights(pos, depth, np.stack([tip, base]))
    assert np.allclose(w.sum(1), 1.0)
    assert w[0].argmax() == 5 and w[1].argmax() == 115
    # No taxel has depth: the Gaussian alone still places the force and conserves it.
    w0 = sim.reader._weights(pos, np.zeros(120), np.stack([tip]))
    assert np.isclose(w0.sum(), 1.0) and w0[0].argmax() == 5
