"""Pipette Press: rubric on hand-made states, randomization, determinism and the expert."""
import numpy as np
import pytest

from retouch_rl.envs.robot import HOME
from retouch_rl.envs import expert_policy, make_env
from retouch_rl.envs.sim import TactileHandSim
from retouch_rl.envs.tasks.pipette_press import STIFFNESS_RANGE, THUMB_MCP, TRAVEL
from retouch_rl.schema import Keys


@pytest.fixture(scope="module")
def sim():
    return TactileHandSim("PipettePress")


def _run_expert(sim, max_steps=None):
    while sim.termination is None and (max_steps is None or sim.steps < max_steps):
        sim.step(sim.expert_action())


def _grasp_without_pressing(sim, seed, hold_steps=25):
    """The expert's grasp, with the thumb kept off the button (a hand-made state)."""
    sim.reset(seed)
    while not sim.task.grasped(sim) or hold_steps > 0:
        a = sim.expert_action()
        a[6 + THUMB_MCP] = 0.0
        sim.step(a)
        hold_steps -= sim.task.grasped(sim)
        assert sim.termination is None


def _set_travel(sim, fraction):
    sim.data.qpos[sim.task.button_qadr] = -fraction * TRAVEL
    return sim.task.evaluate(sim)


def test_a_pipette_in_its_rack_scores_zero(sim):
    sim.reset(0)
    for _ in range(10):
        sim.step(sim.proprio)
    assert sim.status.credit == 0.0 and sim.task.travel(sim) == 0.0


def test_a_grasp_alone_scores_04(sim):
    _grasp_without_pressing(sim, 1)
    assert sim.status.credit == pytest.approx(0.4)
    assert sim.status.rubric == {"grasped": True, "third": False, "half": False}
    assert sim.task.travel(sim) < 0.1


def test_button_travel_earns_03_at_a_third_and_03_more_at_a_half(sim):
    _grasp_without_pressing(sim, 2)
    assert _set_travel(sim, 0.3).credit == pytest.approx(0.4)
    status = _set_travel(sim, 0.36)
    assert status.credit == pytest.approx(0.7) and not status.success
    assert _set_travel(sim, 0.0).credit == pytest.approx(0.7)  # credit once earned is kept
    status = _set_travel(sim, 0.52)
    assert status.credit == pytest.approx(1.0) and status.success


def test_pressing_the_button_without_holding_the_pipette_earns_nothing(sim):
    sim.reset(3)
    status = _set_travel(sim, 0.8)
    assert status.credit == 0.0 and not status.success


def test_spring_stiffness_is_randomized_and_hidden(sim):
    ks = set()
    for seed in range(6):
        sim.reset(seed)
        k = sim.model.jnt_stiffness[sim.task.button]
        assert STIFFNESS_RANGE[0] <= k <= STIFFNESS_RANGE[1]
        ks.add(round(float(k), 3))
    assert len(ks) == 6


def test_reset_and_step_are_deterministic_by_seed(sim):
    runs = []
    for seed in (4, 4, 5):
        sim.reset(seed)
        _run_expert(sim, max_steps=60)
        runs.append((sim.data.qpos.copy(), sim.tactile.copy()))
    assert np.array_equal(runs[0][0], runs[1][0]) and np.array_equal(runs[0][1], runs[1][1])
    assert not np.array_equal(runs[0][0], runs[2][0])


def test_the_expert_grasps_and_presses_with_the_thumb_pad(sim):
    sim.reset(6)
    felt = 0.0
    while sim.termination is None:
        sim.step(sim.expert_action())
        felt = max(felt, float(sim.tactile[0, :, 2].sum()))
    assert sim.termination == "success" and sim.status.credit == 1.0
    assert felt > 1.0  # the press is felt on the thumb pad (N)


def test_the_expert_recovers_when_the_hand_is_pulled_off(sim):
    _grasp_without_pressing(sim, 7)
    sim.set_robot_qpos(HOME)  # hand snatched back to its home posture, pipette left in the rack
    assert not sim.task.grasped(sim)
    _run_expert(sim)
    assert sim.termination == "success" and sim.status.credit == 1.0


def test_the_batched_torchrl_env_runs_the_expert_to_full_score():
    env = make_env("PipettePress", setting="standard", num_envs=2, render=False, seed=0, expert_labels=True)
    td = env.rollout(250, expert_policy(), break_when_any_done=False)
    assert td["next", Keys.SCORE].amax(-1).tolist() == [1.0, 1.0]
    env.close()


@pytest.mark.slow
def test_expert_scores_at_least_095_over_20_seeds():
    s = TactileHandSim("PipettePress")
    scores = []
    for seed in range(20):
        s.reset(seed)
        _run_expert(s)
        scores.append(s.status.credit)
    print(f"PipettePress expert mean score over 20 seeds: {np.mean(scores):.3f}")
    assert np.mean(scores) >= 0.95
