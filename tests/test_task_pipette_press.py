"""Pipette Press: the rubric on hand-made states, the hidden spring, the grip, and the experts."""
import numpy as np
import pytest

from retouch_rl.envs import expert_policy, make_env
from retouch_rl.envs.robot import HOME
from retouch_rl.envs.sim import TactileHandSim
from retouch_rl.envs.tasks.pipette_press import STACK, THUMB_MCP, TRAVEL, PipettePress
from retouch_rl.schema import Keys


@pytest.fixture(scope="module")
def sim():
    return TactileHandSim(PipettePress())


def _run(sim, blind=None, max_steps=None):
    while sim.termination is None and (max_steps is None or sim.steps < max_steps):
        sim.step(sim.expert_action(blind))


def _lift_without_pressing(sim, seed):
    """The expert's grasp and lift, its thumb kept at its light touch (a hand-made state)."""
    sim.reset(seed)
    while not sim.status.rubric.get("lifted") or sim.task.tip_lift(sim) < 0.04:
        a = sim.expert_action()
        if sim.task.tip_lift(sim) > 0.0:  # out of the rack, where the expert would start pressing
            a[6 + THUMB_MCP] = sim.task.hold(sim)
        sim.step(a)
        assert sim.termination is None and sim.steps < 600
    assert sim.task.travel(sim) == 0.0


def _set_travel(sim, share, wait_s=0.0):
    sim.data.qpos[sim.task.plunger_qadr] = -share * TRAVEL
    sim.data.time += wait_s
    return sim.task.evaluate(sim)


def _pad_share(sim):
    t = sim.task
    return sim.contact_force(t.pads, t.geoms) / sim.contact_force(t.hand_geom, t.geoms)


def test_a_pipette_in_its_rack_scores_zero_even_pressed(sim):
    sim.reset(0)
    for _ in range(10):
        sim.step(sim.proprio)
    assert sim.status.credit == 0.0
    status = _set_travel(sim, 0.7, wait_s=2.0)
    status = _set_travel(sim, 0.7)
    assert status.credit == 0.0 and not status.success


def test_lifting_it_out_of_the_rack_earns_04_with_the_pads_carrying_it(sim):
    _lift_without_pressing(sim, 1)
    assert sim.status.credit == pytest.approx(0.4)
    assert sim.status.rubric == {"lifted": True, "third": False, "held": False}
    assert _pad_share(sim) > 0.99  # index and middle pads under the flange, the thumb pad on the cap
    assert sim.contact_force(sim.task.pads[0], sim.task.geoms) > 0.02


def test_a_third_earns_03_and_the_band_held_for_hold_s_03_more(sim):
    _lift_without_pressing(sim, 2)
    assert _set_travel(sim, 0.3).credit == pytest.approx(0.4)
    status = _set_travel(sim, 0.4)
    assert status.credit == pytest.approx(0.7) and not status.success
    assert _set_travel(sim, 0.1).credit == pytest.approx(0.7)  # a third, once reached, is kept
    assert _set_travel(sim, 0.6).credit == pytest.approx(0.7)  # in the band: the hold starts
    status = _set_travel(sim, 0.6, wait_s=sim.task.p.hold_s * 0.6)
    assert status.credit == pytest.approx(0.7) and not status.success
    status = _set_travel(sim, 0.6, wait_s=sim.task.p.hold_s * 0.5)
    assert status.credit == pytest.approx(1.0) and status.success


def test_bottoming_out_loses_the_press_stages_and_restarts_the_hold(sim):
    _lift_without_pressing(sim, 3)
    assert _set_travel(sim, 0.7).credit == pytest.approx(0.7)
    status = _set_travel(sim, 0.95, wait_s=0.5)
    assert status.credit == pytest.approx(0.4) and status.rubric == {"lifted": True, "third": False, "held": False}
    status = _set_travel(sim, 0.7, wait_s=sim.task.p.hold_s * 0.6)  # back up in the band: the hold starts anew
    assert status.credit == pytest.approx(0.7) and not status.success


def test_the_spring_is_hidden_randomized_and_invisible_at_rest(sim):
    seen = []
    for seed in range(4):
        sim.reset(seed)
        h = sim.task.hidden
        assert 1.0 <= h["preload"] <= 10.0 and 5.0 <= h["stiffness"] <= 40.0
        seen.append((round(h["preload"], 3), round(h["stiffness"], 3)))
    assert len(set(seen)) == 4
    poses = []
    for hidden_seed in (11, 12):
        sim.reset(5, {"hidden_seed": hidden_seed})
        poses.append(sim.data.qpos.copy())
    assert sim.task.hidden != {} and np.abs(poses[0] - poses[1]).max() < 1e-5  # the cap sits on its hard stop (microns)


def test_reset_and_step_are_deterministic_by_seed(sim):
    runs = []
    for seed in (4, 4, 5):
        sim.reset(seed)
        _run(sim, max_steps=150)
        runs.append((sim.data.qpos.copy(), sim.tactile.copy()))
    assert np.array_equal(runs[0][0], runs[1][0]) and np.array_equal(runs[0][1], runs[1][1])
    assert not np.array_equal(runs[0][0], runs[2][0])


def test_the_expert_holds_the_band_with_the_force_the_hidden_spring_needs(sim):
    ends = []
    for hidden_seed in (7, 11):  # preload 1.8 N and 7.5 N
        sim.reset(6, {"hidden_seed": hidden_seed})
        shares = []
        while sim.termination is None:
            sim.step(sim.expert_action())
            if sim.status.rubric.get("third"):
                shares.append(_pad_share(sim))
        assert sim.termination == "success" and sim.status.credit == 1.0 and sim.steps < 600
        assert np.mean(shares) > 0.99
        h, x = sim.task.hidden, sim.task.travel(sim)
        assert 0.5 <= x <= sim.task.p.bottom_out
        felt = sim.pad_forces()[0, 2]
        assert felt == pytest.approx(h["preload"] + h["stiffness"] * x * TRAVEL, rel=0.25)
        ends.append(felt)
    assert abs(ends[0] - ends[1]) > 1.0  # the press force follows the hidden spring


def test_a_fixed_press_force_misses_the_band_where_touch_finds_it(sim):
    """5 N bottoms a light spring out and never starts a preloaded one; touch holds both in the band."""
    for hidden_seed, missed in ((16, lambda x: x > sim.task.p.bottom_out), (2, lambda x: x < 1 / 3)):
        sim.reset(7, {"hidden_seed": hidden_seed})  # preload 1.5 N, 37 N/m; 8.7 N, 36 N/m
        _run(sim)
        assert sim.termination == "success"
        sim.reset(7, {"hidden_seed": hidden_seed})
        _run(sim, blind=5.0, max_steps=450)
        assert missed(sim.task.travel(sim)) and sim.status.credit == pytest.approx(0.4)


def test_the_expert_grasps_again_when_the_hand_is_pulled_off(sim):
    sim.reset(8)
    while sim.contact_force(sim.task.pads[1:3], sim.task.geoms) < 0.2:  # finger pads reach the flange
        sim.step(sim.expert_action())
        assert sim.steps < 400
    sim.set_robot_qpos(HOME)  # snatched back: the pipette stays in its rack
    assert sim.task.tip_lift(sim) < 0.0
    _run(sim)
    assert sim.termination == "success"


def test_a_bottom_out_share_below_the_band_is_refused():
    with pytest.raises(ValueError, match="bottom_out"):
        TactileHandSim(PipettePress(), setting_params={"bottom_out": 0.4})


def test_the_cap_top_sits_a_stack_above_the_flange(sim):
    sim.reset(9)
    d, t = sim.data, sim.task
    dome = sim.geom_id("dome")
    top = d.geom_xpos[dome] + t.axis(sim) * sim.model.geom_size[dome, 2]
    assert (top - t.flange(sim)) @ t.axis(sim) == pytest.approx(STACK, abs=1e-5)


def test_the_batched_torchrl_env_runs_the_expert_to_full_score():
    env = make_env("PipettePress", setting="standard", num_envs=2, render=False, seed=0, expert_labels=True)
    td = env.rollout(500, expert_policy(), break_when_any_done=False)
    assert td["next", Keys.SCORE].amax(-1).tolist() == [1.0, 1.0]
    env.close()
