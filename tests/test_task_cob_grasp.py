"""Cob Grasp: rubric on hand-made states, positions per setting, determinism and the expert."""
import mujoco
import numpy as np
import pytest

from retouch_rl.envs import expert_policy, make_env
from retouch_rl.envs.sim import TactileHandSim
from retouch_rl.envs.task import TaskStatus
from retouch_rl.envs.tasks.cob_grasp import COB_HALF, HEIGHT_RANGE, LIFT, MAX_TILT, SLIP, TRAIN_X, TRAIN_Y
from retouch_rl.schema import Keys


@pytest.fixture(scope="module")
def sim():
    return TactileHandSim("CobGrasp")


def _run_expert(sim, max_steps=None):
    while sim.termination is None and (max_steps is None or sim.steps < max_steps):
        sim.step(sim.expert_action())


def _pinch_and_lift(sim, seed):
    """Run the expert until the cob is pinched and lifted (a hand-made starting state)."""
    sim.reset(seed)
    while not sim.status.rubric.get("stable_grasp"):
        sim.step(sim.expert_action())
        assert sim.termination is None


def _turn_cob(sim, angle):
    """Tilt the cob about its own centre by ``angle`` (rad) about the world x axis."""
    adr = sim.task.qadr
    sim.data.qpos[adr + 3: adr + 7] = [np.cos(angle / 2), np.sin(angle / 2), 0, 0]
    mujoco.mj_forward(sim.model, sim.data)


def test_a_cob_on_its_pedestal_scores_zero(sim):
    sim.reset(0)
    for _ in range(10):
        sim.step(sim.proprio)
    assert sim.status.credit == 0.0 and sim.task.base_lift(sim) == pytest.approx(0.0, abs=1e-3)


def test_a_lift_without_a_stable_pinch_scores_04(sim):
    _pinch_and_lift(sim, 1)
    assert sim.task.base_lift(sim) >= LIFT and sim.status.credit == pytest.approx(0.7)
    sim.task.status = TaskStatus()  # judge the same lift afresh, with the cob tipped in the hand
    _turn_cob(sim, MAX_TILT + 0.15)
    assert sim.task.touching(sim)  # still in the hand
    status = sim.task.evaluate(sim)
    assert status.credit == pytest.approx(0.4) and status.rubric["lifted"] and not status.rubric["stable_grasp"]


def test_a_stable_pinch_held_3s_scores_one(sim):
    _pinch_and_lift(sim, 2)
    assert sim.status.credit == pytest.approx(0.7)
    t0 = sim.time
    while sim.time - t0 < 2.9:
        sim.step(sim.expert_action())
        assert sim.status.credit == pytest.approx(0.7)
    _run_expert(sim)
    assert sim.termination == "success" and sim.status.credit == 1.0
    assert sim.time - t0 == pytest.approx(3.0, abs=0.1)


def test_a_slip_in_the_hand_restarts_the_hold(sim):
    _pinch_and_lift(sim, 3)
    for _ in range(50):
        sim.step(sim.expert_action())
    started = sim.task.held_since
    assert started is not None
    sim.data.qpos[sim.task.qadr + 2] -= SLIP + 0.004  # the cob slides down between the pads
    mujoco.mj_forward(sim.model, sim.data)
    sim.task.evaluate(sim)
    assert sim.task.held_since is None or sim.task.held_since > started


def test_positions_follow_the_setting():
    inside = lambda p: TRAIN_X[0] <= p[0] <= TRAIN_X[1] and TRAIN_Y[0] <= p[1] <= TRAIN_Y[1]  # noqa: E731
    for setting, expect_inside in (("standard", True), ("position", False)):
        s = TactileHandSim("CobGrasp", setting=setting)
        for seed in range(10):
            s.reset(seed)
            assert inside(s.task.xy) == expect_inside
            assert HEIGHT_RANGE[0] <= s.task.height <= HEIGHT_RANGE[1]
            assert s.data.xpos[s.task.body][2] == pytest.approx(s.task.height + COB_HALF, abs=1e-3)


def test_reset_and_step_are_deterministic_by_seed(sim):
    runs = []
    for seed in (4, 4, 5):
        sim.reset(seed)
        _run_expert(sim, max_steps=80)
        runs.append((sim.data.qpos.copy(), sim.tactile.copy()))
    assert np.array_equal(runs[0][0], runs[1][0]) and np.array_equal(runs[0][1], runs[1][1])
    assert not np.array_equal(runs[0][0], runs[2][0])


def test_the_expert_pinches_with_thumb_and_finger_pads(sim):
    sim.reset(6)
    _run_expert(sim)
    assert sim.termination == "success" and sim.status.credit == 1.0
    pressed = np.abs(sim.tactile[..., 2]).sum(-1) > 0.1
    assert pressed[0] and (pressed[1] or pressed[2])  # thumb against index / middle


def test_the_expert_grasps_again_after_the_cob_is_put_back(sim):
    _pinch_and_lift(sim, 7)
    t = sim.task
    sim.data.qpos[t.qadr: t.qadr + 7] = [*t.xy, t.height + COB_HALF, 1, 0, 0, 0]  # snatched back
    sim.data.qvel[:] = 0.0
    mujoco.mj_forward(sim.model, sim.data)
    t0 = sim.time
    _run_expert(sim)
    assert sim.termination == "success" and sim.time - t0 > 3.5


def test_a_cob_let_go_over_its_holder_lands_in_it_upright(sim):
    sim.reset(8)
    t = sim.task
    sim.data.qpos[t.qadr: t.qadr + 7] = [*(t.xy + [0.001, -0.001]), t.height + COB_HALF + 0.015, 1, 0, 0, 0]
    mujoco.mj_forward(sim.model, sim.data)
    for _ in range(50):
        sim.step(sim.proprio)
    assert sim.termination is None and sim.task.base_lift(sim) == pytest.approx(0.0, abs=2e-3)
    assert sim.task.tilt(sim) < MAX_TILT


def test_a_spinning_cob_flung_across_the_table_stays_numerically_stable(sim):
    """A knocked cob spins fast; the integrator must not blow it up (see ``cob_grasp.py``)."""
    dof = sim.model.jnt_dofadr[sim.joint_id("cob")]
    for trial in range(6):
        sim.reset(trial)
        rng = np.random.default_rng(trial)
        t = sim.task
        quat = rng.normal(size=4)
        sim.data.qpos[t.qadr: t.qadr + 7] = [*(t.xy + [0.0, 0.06]), t.height + 0.15, *(quat / np.linalg.norm(quat))]
        sim.data.qvel[dof: dof + 6] = [*rng.normal(0, 0.3, 3), *rng.normal(0, 25, 3)]
        mujoco.mj_forward(sim.model, sim.data)
        for _ in range(60):
            sim.step(sim.proprio)
            assert sim.termination is None
        assert np.abs(sim.data.qvel[dof: dof + 6]).max() < 100.0


def test_the_batched_torchrl_env_runs_the_expert_to_full_score():
    env = make_env("CobGrasp", setting="position", num_envs=2, render=False, seed=0, expert_labels=True)
    td = env.rollout(300, expert_policy(), break_when_any_done=False)
    assert td["next", Keys.SCORE].amax(-1).tolist() == [1.0, 1.0]
    env.close()


@pytest.mark.slow
@pytest.mark.parametrize("setting,threshold", [("standard", 0.95), ("position", 0.9)])
def test_expert_mean_score_over_20_seeds(setting, threshold):
    s = TactileHandSim("CobGrasp", setting=setting)
    scores = []
    for seed in range(20):
        s.reset(seed)
        _run_expert(s)
        scores.append(s.status.credit)
    print(f"CobGrasp/{setting} expert mean score over 20 seeds: {np.mean(scores):.3f}")
    assert np.mean(scores) >= threshold
