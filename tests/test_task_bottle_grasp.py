"""Bottle Grasp: rubric on hand-made states, the pull setting, and the scripted expert."""
import mujoco
import numpy as np
import pytest

from retouch_rl.envs.sim import TactileHandSim
from retouch_rl.envs.tasks.bottle_grasp import HALF_HEIGHT, MASSES


@pytest.fixture(scope="module")
def sim():
    return TactileHandSim("BottleGrasp")


def _run_expert(sim, max_steps=None):
    while sim.termination is None and (max_steps is None or sim.steps < max_steps):
        sim.step(sim.expert_action())


def _grip_and_lift(sim, seed):
    """Run the expert until the bottle is lifted 15 cm (a hand-made starting state)."""
    sim.reset(seed)
    while not sim.status.rubric.get("lifted"):
        sim.step(sim.expert_action())
        assert sim.termination is None


def test_a_bottle_on_the_table_scores_zero(sim):
    sim.reset(0)
    for _ in range(10):
        sim.step(sim.proprio)
    assert sim.status.credit == 0.0 and not sim.status.success


def test_a_lift_alone_scores_half_and_a_3s_hold_scores_one(sim):
    _grip_and_lift(sim, 1)
    assert sim.status.credit == 0.5
    t_lift = sim.time
    while sim.time - t_lift < 2.9:
        sim.step(sim.expert_action())
        assert sim.status.credit == 0.5
    _run_expert(sim)
    assert sim.termination == "success" and sim.status.credit == 1.0
    assert sim.time - t_lift == pytest.approx(3.0, abs=0.05)


def test_credit_for_the_lift_is_kept_after_a_drop(sim):
    _grip_and_lift(sim, 2)
    q = sim.data.qpos
    adr = sim.task.qadr
    q[adr: adr + 3] = [0.55, 0.0, HALF_HEIGHT]  # put the bottle back on the table
    sim.data.qvel[:] = 0.0
    mujoco.mj_forward(sim.model, sim.data)
    status = sim.task.evaluate(sim)
    assert status.credit == 0.5 and status.rubric == {"lifted": True, "held": False}  # items once earned stay
    assert sim.task.held_since is None and not status.success  # the hold clock restarts


def test_masses_and_positions_are_randomized_by_seed(sim):
    seen = []
    for seed in range(8):
        sim.reset(seed)
        assert sim.task.mass in MASSES
        seen.append((sim.task.mass, *np.round(sim.data.xpos[sim.task.body][:2], 4)))
    assert len(set(seen)) == 8 and len({s[0] for s in seen}) >= 2


def test_same_seed_same_rollout():
    a, b = TactileHandSim("BottleGrasp", setting="pull"), TactileHandSim("BottleGrasp", setting="pull")
    for s in (a, b):
        s.reset(11)
        for _ in range(60):
            s.step(s.expert_action())
    assert np.array_equal(a.data.qpos, b.data.qpos) and np.array_equal(a.tactile_window, b.tactile_window)


def test_the_expert_grasps_lifts_and_holds(sim):
    sim.reset(4)
    _run_expert(sim)
    assert sim.termination == "success" and sim.status.credit == 1.0
    assert (np.abs(sim.tactile[..., 2]).sum(-1) > 0.1).sum() >= 2  # the grip is felt on several pads


def test_the_expert_regrasps_a_bottle_moved_out_of_its_hand(sim):
    """Closed loop (DAgger-style): mid-approach the bottle is moved elsewhere; the expert follows."""
    sim.reset(5)
    for _ in range(120):
        sim.step(sim.expert_action())
    adr = sim.task.qadr
    sim.data.qpos[adr: adr + 7] = [0.5, 0.06, HALF_HEIGHT, 1, 0, 0, 0]
    sim.data.qvel[sim.model.jnt_dofadr[sim.joint_id("bottle")]:][:6] = 0.0
    mujoco.mj_forward(sim.model, sim.data)
    _run_expert(sim)
    assert sim.status.credit == 1.0


def test_pull_dislodges_the_bottle_and_the_expert_recovers():
    s = TactileHandSim("BottleGrasp", setting="pull")
    s.reset(0)
    peak = 0.0
    states = []
    while s.termination is None:
        s.step(s.expert_action())
        peak = max(peak, s.task.pull_force)
        if not states or states[-1] != s.task.pull_state:
            states.append(s.task.pull_state)
    assert states == ["off", "on", "done"]  # the pull happened, and ended with a dislodged bottle
    assert peak > 5.0
    assert s.termination == "success" and s.status.credit == 1.0  # re-lifted and held 3 s after it


def test_pull_is_only_a_bottle_grasp_setting():
    with pytest.raises(ValueError, match="valid settings"):
        TactileHandSim("ButtonPress", setting="pull")


@pytest.mark.slow
@pytest.mark.parametrize("setting,threshold", [("standard", 0.95), ("pull", 0.9)])
def test_expert_mean_score_over_20_seeds(setting, threshold):
    s = TactileHandSim("BottleGrasp", setting=setting)
    scores = []
    for seed in range(20):
        s.reset(seed)
        _run_expert(s)
        scores.append(s.status.credit)
    print(f"BottleGrasp/{setting} expert mean score over 20 seeds: {np.mean(scores):.3f}")
    assert np.mean(scores) >= threshold
