"""Button Press: rubric on hand-made states, randomization, and the scripted expert."""
import numpy as np
import pytest

from retouch_rl.envs.sim import TactileHandSim
from retouch_rl.envs.tasks.button_press import HEIGHT_RANGE, TRAVEL


@pytest.fixture(scope="module")
def sim():
    return TactileHandSim("ButtonPress")


def _set_travel(sim, fraction):
    sim.data.qpos[sim.task.qadr] = -fraction * TRAVEL
    return sim.task.evaluate(sim)


def test_a_pressed_button_scores_one_and_ends_the_episode(sim):
    sim.reset(0)
    assert _set_travel(sim, 0.0).credit == 0.0
    assert _set_travel(sim, 0.5).credit == 0.0  # half way is not pressed
    status = _set_travel(sim, 0.7)
    assert status.credit == 1.0 and status.success and status.rubric == {"pressed": True}


def test_credit_is_kept_after_the_button_springs_back(sim):
    sim.reset(0)
    _set_travel(sim, 0.8)
    assert _set_travel(sim, 0.0).credit == 1.0


def test_pedestal_height_is_randomized_within_range(sim):
    heights = set()
    for seed in range(6):
        sim.reset(seed)
        assert HEIGHT_RANGE[0] <= sim.task.height <= HEIGHT_RANGE[1]
        heights.add(round(sim.task.height, 4))
    assert len(heights) == 6


def test_the_expert_presses_the_button_with_the_index_pad(sim):
    sim.reset(3)
    touched = 0.0
    while sim.termination is None:
        sim.step(sim.expert_action())
        touched = max(touched, float(sim.tactile[1, :, 2].sum()))
    assert sim.termination == "success" and sim.status.credit == 1.0
    assert touched > 0.5  # the press was felt on the index pad (N)
    assert sim.steps * sim.cfg.control_dt < 10.0


def test_the_expert_recovers_from_a_displaced_start(sim):
    """Closed loop: start from a posture the expert never plans for (hand pushed aside and low)."""
    sim.reset(4)
    q = sim.proprio.astype(np.float64)
    q[0] += 0.4
    q[1] += 0.2
    sim.set_robot_qpos(q)
    while sim.termination is None:
        sim.step(sim.expert_action())
    assert sim.status.credit == 1.0


@pytest.mark.slow
def test_expert_scores_at_least_095_over_20_seeds():
    s = TactileHandSim("ButtonPress")
    scores = []
    for seed in range(20):
        s.reset(seed)
        while s.termination is None:
            s.step(s.expert_action())
        scores.append(s.status.credit)
    print(f"ButtonPress expert mean score over 20 seeds: {np.mean(scores):.3f}")
    assert np.mean(scores) >= 0.95
