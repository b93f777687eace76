"""Bottle Grasp: hidden weight and friction, the crush window, the pinch, the pull, the experts."""
import mujoco
import numpy as np
import pytest

from retouch_rl.envs.sim import TactileHandSim
from retouch_rl.envs.tactile import pad_name
from retouch_rl.envs.tasks.bottle_grasp import HALF_HEIGHT, BottleGrasp
from retouch_rl.schema import FINGERS

# Seeds whose hidden draws the tests lean on (seed: mass kg, friction, crush limit N; grip needed):
LIGHT = 3  # 0.118 kg, 0.67, 4.2 N crush limit; 1.7 N of grip holds it
HEAVY = 2  # 0.444 kg, 0.53, 16.0 N crush limit; 8.3 N of grip holds it


@pytest.fixture(scope="module")
def sim():
    return TactileHandSim("BottleGrasp")


def _run(sim, blind=None, max_steps=None):
    while sim.termination is None and (max_steps is None or sim.steps < max_steps):
        sim.step(sim.expert_action(blind))


def _needed(sim) -> float:
    h = sim.task.hidden
    return h["mass"] * -sim.model.opt.gravity[2] / h["friction"]


def test_a_bottle_on_the_table_scores_zero(sim):
    sim.reset(0)
    for _ in range(10):
        sim.step(sim.proprio)
    assert sim.status.credit == 0.0 and not sim.status.success


def test_hidden_properties_come_from_the_hidden_seed_alone(sim):
    sim.reset(5)
    pose, hidden = sim.data.qpos[sim.task.qadr: sim.task.qadr + 7].copy(), dict(sim.task.hidden)
    assert sim.model.body_mass[sim.task.body] == pytest.approx(hidden["mass"])
    assert sim.model.geom_friction[sim.task.geom, 0] == pytest.approx(hidden["friction"])
    assert sim.model.geom_priority[sim.task.geom] > sim.model.geom_priority[sim.geom_id(pad_name("thumb"))]
    sim.reset(5, {"hidden_seed": 99})
    # What cameras see is the same: the solver's weights follow the mass, so a heavier bottle does
    # not rest deeper in the table.
    assert np.allclose(sim.data.qpos[sim.task.qadr: sim.task.qadr + 7], pose, atol=1e-9)
    assert sim.task.hidden["mass"] != hidden["mass"] and sim.task.hidden["friction"] != hidden["friction"]
    masses = []
    for seed in range(12):
        sim.reset(seed)
        h = sim.task.hidden
        assert 0.1 <= h["mass"] <= 0.5 and 0.45 <= h["friction"] <= 0.8
        # The window: holding needs mass * g / friction, the crush limit is 1.65-2.9 times that.
        assert 1.6 < h["crush_force"] / _needed(sim) < 3.0
        masses.append(h["mass"])
    assert max(masses) > 2.5 * min(masses)


def test_the_table_colour_changes_per_episode(sim):
    colours = set()
    for seed in range(4):
        sim.reset(seed)
        colours.add(tuple(np.round(sim.model.geom_rgba[sim.task.table], 3)))
    assert len(colours) == 4


def test_the_full_expert_grips_inside_the_window_and_the_weight_decides_its_grip(sim):
    pads = [sim.geom_id(pad_name(f)) for f in FINGERS]
    thumb = [sim.geom_id(pad_name("thumb"))]
    grips = {}
    for seed in (LIGHT, HEAVY):
        sim.reset(seed)
        held, pad_share, thumb_share = [], [], []
        while sim.termination is None:
            sim.step(sim.expert_action())
            if sim.status.rubric.get("lifted"):
                grip = sim.task.grip(sim)
                held.append(grip)
                pad_share.append(sim.contact_force(pads, [sim.task.geom]) / grip)
                thumb_share.append(sim.contact_force(thumb, [sim.task.geom]) / grip)
        assert sim.termination == "success" and sim.status.credit == 1.0
        grip = float(np.median(held))
        assert 1.2 * _needed(sim) < grip < 0.85 * sim.task.crush_force  # the window is hit and held
        grips[seed] = grip
        # The pads carry the load, the thumb's among them.
        assert np.mean(pad_share) > 0.95 and np.mean(thumb_share) > 0.4
    assert grips[HEAVY] > 2.5 * grips[LIGHT]


def test_a_fixed_squeeze_that_lifts_the_heavy_bottle_crushes_the_light_one(sim):
    sim.reset(HEAVY)
    _run(sim, blind=0.6)  # about 12 N of grip: 8.3 N hold the heavy bottle, 16 N crush it
    assert sim.termination == "success"
    sim.reset(LIGHT)
    _run(sim, blind=0.6)  # the light one crushes at 4.2 N
    assert sim.termination == "failure" and "crushed" in sim.reason
    assert sim.status.credit == 0.0


def test_too_little_grip_cannot_lift_a_heavy_bottle(sim):
    sim.reset(HEAVY)
    _run(sim, blind=0.17, max_steps=900)  # about 3.5 N of grip; 8.3 N are needed
    assert sim.status.credit == 0.0 and not sim.status.rubric.get("lifted")


def test_the_blind_expert_reads_no_touch(sim):
    sim.reset(0)
    for _ in range(200):
        sim.step(sim.expert_action(0.24))  # would raise BlindfoldError on any touch or hidden read


def test_the_expert_regrasps_a_bottle_put_back_on_the_table(sim):
    """State feedback: a bottle taken from the hand mid-hold and stood 4 cm away is grasped again."""
    sim.reset(LIGHT)
    d, task = sim.data, sim.task
    while not sim.status.rubric.get("lifted"):
        sim.step(sim.expert_action())
    x, y = d.xpos[task.body][:2]
    d.qpos[task.qadr: task.qadr + 7] = [x + 0.04, y, HALF_HEIGHT, 1, 0, 0, 0]
    d.qvel[sim.model.jnt_dofadr[sim.joint_id("bottle")]:][:6] = 0.0
    mujoco.mj_forward(sim.model, d)
    phases = set()
    while sim.termination is None:
        sim.step(sim.expert_action())
        phases.add(task.phase)
    assert {"descend", "close", "lift"} <= phases and sim.termination == "success"


def test_a_bottle_that_fell_over_ends_the_episode(sim):
    sim.reset(0)
    d, task = sim.data, sim.task
    d.qpos[task.qadr + 2: task.qadr + 7] = [0.02, np.cos(np.pi / 4), 0.0, np.sin(np.pi / 4), 0.0]  # lying
    mujoco.mj_forward(sim.model, d)
    _run(sim, max_steps=100)
    assert sim.termination == "failure" and sim.reason == "the bottle fell over"


def test_pull_dislodges_the_bottle_and_the_expert_recovers():
    s = TactileHandSim("BottleGrasp", setting="pull")
    s.reset(0)
    states, base_after = [], []
    while s.termination is None:
        s.step(s.expert_action())
        if not states or states[-1] != s.task.pull_state:
            states.append(s.task.pull_state)
        if s.task.pull_state == "done":
            base_after.append(s.task.base_height(s))
    assert states == ["off", "on", "done"] and s.task.dislodged and s.task.pull_peak > 0.2
    assert min(base_after) < 0.195  # it slid down the pinch,
    assert s.termination == "success" and s.status.credit == 1.0  # was caught and held 3 s more


def test_a_ten_times_faster_pull_ends_cleanly_with_finite_observations():
    rate = 10 * BottleGrasp.params["pull"]["pull_rate"].default
    s = TactileHandSim("BottleGrasp", setting="pull", setting_params={"pull_rate": rate})
    s.reset(1)
    pulled = False
    while s.termination is None:
        s.step(s.expert_action())
        pulled |= s.task.pull_state != "off"
        assert np.isfinite(s.tactile_window).all() and np.isfinite(s.proprio).all()
        assert np.isfinite(s.data.qpos).all() and np.isfinite(s.data.qvel).all()
    # The yank pulls this bottle out of the pinch; it falls over, which ends the episode.
    assert pulled and s.task.dislodged and s.task.pull_state == "done"
    assert s.termination == "failure" and s.reason == "the bottle fell over" and s.status.credit == 0.5


def test_the_pull_profile_is_drawn_per_episode_from_its_ranges():
    ranges = {"pull_after_s": (0.5, 1.5), "pull_rate": (0.02, 0.06), "pull_stiffness": (200.0, 400.0)}
    s = TactileHandSim("BottleGrasp", setting="pull", setting_params=ranges)
    drawn = []
    for seed in (0, 1):
        s.reset(seed)
        drawn.append((s.task.pull_after, s.task.pull_rate, s.task.pull_k))
        assert all(lo <= v <= hi for v, (lo, hi) in zip(drawn[-1], ranges.values()))
    assert drawn[0] != drawn[1]
    s.reset(0)
    while s.task.pull_state == "off" and s.termination is None:
        s.step(s.expert_action())
    assert s.task.pull_state == "on"  # the drawn start time, not the range, is what the pull waits for


def test_setting_params_are_validated():
    with pytest.raises(ValueError, match="pull_rate"):
        TactileHandSim("BottleGrasp", setting="pull", setting_params={"pull_rate": -1.0})
    with pytest.raises(ValueError, match="unknown setting_params"):
        TactileHandSim("BottleGrasp", setting_params={"pull_rate": 0.1})  # a pull parameter, standard setting


def test_pull_is_only_a_bottle_grasp_setting():
    with pytest.raises(ValueError, match="valid settings"):
        TactileHandSim("ButtonPress", setting="pull")


def test_same_seed_same_rollout():
    a, b = TactileHandSim("BottleGrasp", setting="pull"), TactileHandSim("BottleGrasp", setting="pull")
    for s in (a, b):
        s.reset(11)
        for _ in range(60):
            s.step(s.expert_action())
    assert np.array_equal(a.data.qpos, b.data.qpos) and np.array_equal(a.tactile_window, b.tactile_window)
