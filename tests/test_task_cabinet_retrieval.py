"""Cabinet Retrieval: the rubric on hand-made states, occlusion, randomization, and the expert."""
import mujoco
import numpy as np
import pytest

from retouch_rl.envs.expert_utils import hand_side
from retouch_rl.envs.render import MultiViewRenderer
from retouch_rl.envs.sim import TactileHandSim
from retouch_rl.envs.tasks.cabinet_retrieval import BEAKER_HALF, FRICTIONLOSS, MASS_RANGE, OPENED, TRAVEL


@pytest.fixture(scope="module")
def sim():
    return TactileHandSim("CabinetRetrieval")


def _run_expert(sim, until=lambda s: False, max_steps=None):
    while sim.termination is None and not until(sim) and (max_steps is None or sim.steps < max_steps):
        sim.step(sim.expert_action())


def _set_drawer(sim, opening):
    sim.data.qpos[sim.task.dq_adr] = opening
    mujoco.mj_forward(sim.model, sim.data)


def _put_beaker(sim, xy, z=BEAKER_HALF):
    adr = sim.task.qadr
    sim.data.qpos[adr: adr + 7] = [*xy, z, 1, 0, 0, 0]
    sim.data.qvel[:] = 0.0
    mujoco.mj_forward(sim.model, sim.data)


def test_a_closed_drawer_scores_zero(sim):
    sim.reset(0)
    for _ in range(10):
        sim.step(sim.proprio)
    assert sim.status.credit == 0.0 and not sim.status.success


def test_an_open_drawer_scores_half_and_keeps_it_when_pushed_shut(sim):
    sim.reset(1)
    _set_drawer(sim, 0.5 * TRAVEL)
    assert sim.task.evaluate(sim).credit == 0.0  # half way is not open
    _set_drawer(sim, OPENED * TRAVEL + 0.01)
    assert sim.task.evaluate(sim).credit == 0.5
    _set_drawer(sim, 0.0)
    status = sim.task.evaluate(sim)
    assert status.credit == 0.5 and status.rubric == {"opened": True, "placed": False}


def test_a_released_beaker_on_the_mat_scores_one(sim):
    sim.reset(2)
    _set_drawer(sim, TRAVEL)
    mat = sim.data.xpos[sim.task.mat][:2].copy()
    _put_beaker(sim, mat + [0.08, 0.0])  # on the table but off the mat
    for _ in range(5):
        sim.step(sim.proprio)
    assert sim.status.credit == 0.5 and not sim.status.success
    _put_beaker(sim, mat + [0.01, 0.0])
    sim.step(sim.proprio)
    assert sim.status.credit == 1.0 and sim.termination == "success"


def test_a_tipped_or_held_beaker_does_not_count_as_placed(sim):
    sim.reset(2)
    mat = sim.data.xpos[sim.task.mat][:2].copy()
    adr = sim.task.qadr
    sim.data.qpos[adr: adr + 7] = [*mat, 0.03, np.cos(0.75), np.sin(0.75), 0, 0]  # lying on its side
    mujoco.mj_forward(sim.model, sim.data)
    assert not sim.task.on_mat(sim)


def test_the_closed_drawer_hides_the_beaker_from_the_cameras(sim):
    sim.reset(3)
    renderer = MultiViewRenderer(sim.model, 64)
    try:
        shown = renderer.render(sim.data)
        xy = sim.data.xpos[sim.task.beaker][:2].copy()
        _put_beaker(sim, xy, z=-5.0)  # out of the scene, under the floor
        gone = renderer.render(sim.data)
        for view in shown:
            assert np.array_equal(shown[view], gone[view])  # removing it changes no pixel: occluded
        _set_drawer(sim, TRAVEL)
        _put_beaker(sim, xy - [0.0, TRAVEL], z=0.008 + BEAKER_HALF)
        out = renderer.render(sim.data)
        _put_beaker(sim, xy, z=-5.0)
        assert not np.array_equal(out["side"], renderer.render(sim.data)["side"])  # open: it shows
    finally:
        renderer.close()


def test_randomization_is_seeded_and_hidden_inside(sim):
    seen = []
    for seed in range(5):
        sim.reset(seed)
        t = sim.task
        assert FRICTIONLOSS[0] <= sim.model.dof_frictionloss[t.dof] <= FRICTIONLOSS[1]
        assert MASS_RANGE[0] <= sim.model.body_mass[t.beaker] <= MASS_RANGE[1]
        b, cab = sim.data.xpos[t.beaker], sim.data.xpos[t.cabinet]
        assert b[1] > cab[1] + 0.05  # inside the cabinet
        seen.append((round(float(sim.model.dof_frictionloss[t.dof]), 4), *np.round(b[:2], 4)))
    assert len(set(seen)) == 5


def test_reset_and_steps_are_deterministic_by_seed(sim):
    runs = []
    for _ in range(2):
        sim.reset(4)
        _run_expert(sim, max_steps=40)
        runs.append((sim.data.qpos.copy(), sim.tactile.copy()))
    assert np.array_equal(runs[0][0], runs[1][0]) and np.array_equal(runs[0][1], runs[1][1])


def test_the_expert_opens_the_drawer_and_places_the_beaker(sim):
    sim.reset(5)
    felt = 0.0
    while sim.termination is None:
        sim.step(sim.expert_action())
        if sim.task.opening(sim) < 0.05:
            felt = max(felt, float(sim.tactile[1:, :, 2].sum()))
    assert sim.termination == "success" and sim.status.credit == 1.0
    assert felt > 1.0  # the handle grip was felt on the finger pads (N)
    assert sim.time < 40.0


def test_the_expert_reopens_a_drawer_pushed_shut(sim):
    """Closed loop: the drawer is slammed shut while the hand is on its way to the beaker."""
    sim.reset(6)
    _run_expert(sim, until=lambda s: s.status.rubric.get("opened") and not s.task.handle_held(s))
    _run_expert(sim, max_steps=sim.steps + 20)
    adr = sim.task.qadr
    q_beaker = sim.data.qpos[adr: adr + 7].copy()
    opening = sim.task.opening(sim)
    sim.data.qpos[sim.task.dq_adr] = 0.0
    sim.data.qpos[adr + 1] += opening  # the beaker rides back in with its drawer
    sim.data.qvel[:] = 0.0
    mujoco.mj_forward(sim.model, sim.data)
    assert not np.array_equal(q_beaker, sim.data.qpos[adr: adr + 7])
    _run_expert(sim)
    assert sim.termination == "success" and sim.status.credit == 1.0


def test_the_expert_leaves_a_start_above_the_cabinet_without_hitting_it(sim):
    """Closed loop from a state it never plans for: the hand just above the cabinet's top."""
    sim.reset(4)
    top = sim.data.xpos[sim.task.cabinet] + [0.0, 0.09, 0.0]
    q = sim.ik.solve(sim.proprio, sim.grasp_site, np.array([top[0], top[1], 0.24]), hand_side())
    sim.set_robot_qpos(q)
    m, d, cabinet = sim.model, sim.data, sim.task.cabinet
    robot = m.body_rootid[m.geom_bodyid] == m.body("arm_base").id  # (ngeom,) robot geoms
    hits = 0
    while sim.termination is None:
        sim.step(sim.expert_action())
        g1, g2 = d.contact.geom1[: d.ncon], d.contact.geom2[: d.ncon]
        on_cabinet = (m.geom_bodyid[g1] == cabinet) | (m.geom_bodyid[g2] == cabinet)
        hits += int((on_cabinet & (robot[g1] | robot[g2])).sum())
    assert sim.termination == "success" and sim.status.credit == 1.0
    assert hits == 0  # it rose clear of the carcass before moving on


@pytest.mark.slow
def test_expert_scores_at_least_095_over_20_seeds():
    s = TactileHandSim("CabinetRetrieval")
    scores = []
    for seed in range(20):
        s.reset(seed)
        _run_expert(s)
        scores.append(s.status.credit)
    print(f"CabinetRetrieval expert mean score over 20 seeds: {np.mean(scores):.3f}")
    assert np.mean(scores) >= 0.95
