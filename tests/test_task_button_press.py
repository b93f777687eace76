"""Button Press: the latch rubric on hand-made states, the detent and break on the real model, the
touch-reading expert against the force-blind one, and the randomization."""
import numpy as np
import pytest

from retouch_rl.envs.sim import TactileHandSim
from retouch_rl.envs.tasks.button_press import BLIND_HOLD, LAMP_OFF, LAMP_ON, TRAVEL, ButtonPress


@pytest.fixture(scope="module")
def sim():
    return TactileHandSim("ButtonPress")


def _button(force, **params):
    """A sim whose buttons all need ``force`` N to actuate."""
    return TactileHandSim("ButtonPress", setting_params={"actuation_force": (force, force), **params})


def _run(sim, blind=None, max_steps=None):
    """Run an expert to the end (or ``max_steps``); returns the largest finger force on the cap."""
    peak = 0.0
    while sim.termination is None and (max_steps is None or sim.steps < max_steps):
        sim.step(sim.expert_action(blind))
        peak = max(peak, sim.task.force)
    return peak


def _place(sim, travel, speed=0.0):
    """Put the (untouched) button at ``travel`` of its travel, moving down at ``speed`` m/s."""
    sim.task._mechanism(sim, travel)  # the detent snaps as the button passes its give
    sim.data.qpos[sim.task.qadr] = -travel * TRAVEL
    sim.data.qvel[sim.task.dof] = -speed
    return sim.task.evaluate(sim)


def test_a_button_let_go_in_its_latch_window_is_pressed_and_lights_the_lamp(sim):
    sim.reset(0)
    assert np.allclose(sim.model.mat_rgba[sim.task.lamp], LAMP_OFF)
    assert _place(sim, 0.0).credit == 0.0
    assert _place(sim, 0.4).credit == 0.0  # past the detent, short of the latch
    status = _place(sim, 0.8)
    assert status.credit == 1.0 and status.success and status.rubric == {"pressed": True}
    assert np.allclose(sim.model.mat_rgba[sim.task.lamp], LAMP_ON)
    sim.reset(0)
    assert np.allclose(sim.model.mat_rgba[sim.task.lamp], LAMP_OFF)  # the lamp goes out for a new episode


def test_a_button_still_driven_through_the_window_is_not_latched(sim):
    sim.reset(0)
    assert _place(sim, 0.8, speed=0.05).credit == 0.0
    assert not sim.task.latched


def test_a_press_below_the_actuation_force_never_moves_the_button():
    s = _button(4.0)
    s.reset(1)
    peak = _run(s, blind=2.5, max_steps=400)
    assert 2.0 < peak < 4.0  # it pressed, and the detent held
    assert s.termination is None and s.status.credit == 0.0
    assert s.task.travel(s) < 0.02


def test_pressing_on_past_the_give_breaks_a_soft_button():
    s = _button(1.5)
    s.reset(1)
    peak = _run(s, blind=5.0)
    assert s.termination == "failure" and "broke" in s.reason and s.status.credit == 0.0
    assert peak > s.task.break_force


def test_a_button_held_down_on_its_stop_counts_only_once_let_go():
    s = _button(3.0, break_ratio=3.0)  # a button that takes the press without breaking
    s.reset(2)
    while not s.task.latched:
        s.step(s.expert_action(4.0))
        assert s.termination is None
    latched_at = s.time
    assert s.task.force > s.task.p.ease_force and s.status.credit == 0.0  # held down, not yet let go
    _run(s, blind=4.0)
    assert s.termination == "success" and s.time >= latched_at + 0.5 * BLIND_HOLD


@pytest.mark.parametrize("seed", [3, 6])
def test_the_full_expert_feels_the_give_and_stops_below_the_break_limit(seed):
    peaks = {}
    for force in (1.5, 5.0):
        s = _button(force)
        s.reset(seed)
        peaks[force] = _run(s)
        assert s.termination == "success" and s.status.credit == 1.0
        # It pushed up to the actuation force (sampled at control rate) and stopped short of the break.
        assert 0.95 * s.task.actuation_force <= peaks[force] < s.task.break_force
        assert s.pad_forces()[1, 2] > 0.0 and s.steps * s.cfg.control_dt < 6.0
    assert peaks[5.0] > peaks[1.5] + 3.0  # the hidden force sets how hard the expert ends up pressing


def test_the_best_fixed_force_fails_where_the_full_expert_succeeds():
    """A force-blind press of 4 N: the full expert presses both buttons, the blind one breaks the
    soft one and cannot move the stiff one."""
    for force, blind_end in ((2.0, "failure"), (5.5, None)):
        s = _button(force)
        s.reset(4)
        _run(s, blind=4.0, max_steps=500)
        assert s.termination == blind_end and s.status.credit == 0.0
        s.reset(4)
        _run(s)
        assert s.termination == "success"


def test_the_hidden_force_changes_nothing_the_cameras_see():
    a, b = TactileHandSim("ButtonPress"), TactileHandSim("ButtonPress")
    a.reset(5)
    b.reset(5, {"hidden_seed": 99})
    assert a.task.hidden["actuation_force"] != b.task.hidden["actuation_force"]
    assert np.array_equal(a.model.body_pos, b.model.body_pos)
    assert np.array_equal(a.model.mat_rgba, b.model.mat_rgba) and np.array_equal(a.data.qpos, b.data.qpos)
    with a.blindfold():
        a.expert_action(blind=3.0)  # the force-blind expert reads neither touch nor the hidden force


def test_pedestal_pose_and_actuation_force_are_randomized_within_their_ranges(sim):
    p = ButtonPress.params["standard"]
    seen = set()
    for seed in range(6):
        sim.reset(seed)
        t = sim.task
        x, y = sim.model.body_pos[t.pedestal][:2]
        assert p["height"].default[0] <= t.height <= p["height"].default[1]
        assert p["x"].default[0] <= x <= p["x"].default[1] and p["y"].default[0] <= y <= p["y"].default[1]
        lo, hi = p["actuation_force"].default
        assert lo <= t.hidden["actuation_force"] <= hi
        assert t.hidden["break_force"] == pytest.approx(t.p.break_ratio * t.hidden["actuation_force"])
        seen.add(round(t.height, 4))
    assert len(seen) == 6


@pytest.mark.parametrize("params, match", [({"break_ratio": 0.9}, "break_ratio"),
                                           ({"latch_travel": 0.1}, "latch_travel"),
                                           ({"actuation_force": (3.0, 1.0)}, "actuation_force")])
def test_bad_setting_params_are_refused(params, match):
    with pytest.raises(ValueError, match=match):
        TactileHandSim("ButtonPress", setting_params=params)


def test_the_expert_recovers_from_a_displaced_start(sim):
    """Closed loop: start from a posture the expert never plans for (hand pushed aside and low)."""
    sim.reset(4)
    q = sim.proprio.astype(np.float64)
    q[0] += 0.4
    q[1] += 0.2
    sim.set_robot_qpos(q)
    _run(sim)
    assert sim.status.credit == 1.0


def test_asking_the_expert_twice_at_one_state_gives_one_answer(sim):
    sim.reset(1)
    while sim.task.force < 1.0:  # mid-press: the ramp's touch memory is in use
        sim.step(sim.expert_action())
    assert np.array_equal(sim.expert_action(), sim.expert_action())
