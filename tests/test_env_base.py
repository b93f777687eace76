"""The env base shared by every task: inputs, stops, determinism, the tactile window."""
import gymnasium as gym
import numpy as np
import pytest

import retouch_rl.envs as envs
from retouch_rl.envs.config import SimConfig
from retouch_rl.envs.gym_env import TactileHandEnv
from retouch_rl.envs.robot import HOME, JOINT_RANGES
from retouch_rl.envs.sim import TactileHandSim
from retouch_rl.envs.tasks.button_press import ButtonPress
from retouch_rl.schema import HISTORY


@pytest.fixture(scope="module")
def sim():
    return TactileHandSim("ButtonPress")


def test_task_list_and_settings_follow_the_contract():
    assert envs.TASKS == ("PipettePress", "BottleGrasp", "CobGrasp", "SpongeWipe", "ButtonPress",
                          "CabinetRetrieval", "LiquidTransfer")
    for task in envs.registered_tasks():
        assert envs.SETTINGS[task][0] == "standard"
    assert envs.CONTROL_DT == pytest.approx(0.02)


def test_unknown_task_or_setting_lists_the_valid_ones():
    with pytest.raises(ValueError, match="valid tasks: .*ButtonPress"):
        TactileHandSim("Juggling")
    with pytest.raises(ValueError, match=r"valid settings: \['standard', 'dead_finger'"):
        TactileHandSim("ButtonPress", setting="pull")
    with pytest.raises(ValueError, match="valid SimConfig fields"):
        envs.make_env("ButtonPress", render=False, bogus=1)


def test_bad_actions_raise_and_out_of_range_actions_are_clipped(sim):
    sim.reset(0)
    with pytest.raises(ValueError, match=r"action: expected shape \(18,\)"):
        sim.step(np.zeros(17))
    bad = HOME.copy()
    bad[3] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        sim.step(bad)
    far = HOME.copy()
    far[6:] = 100.0  # far beyond the hand's ranges: clipped to the upper limits
    sim.step(far)
    assert np.allclose(sim.data.ctrl[6:18], JOINT_RANGES[6:, 1])
    assert np.isfinite(sim.data.qpos).all()


def test_same_seed_gives_the_same_episode():
    a, b = TactileHandSim("ButtonPress"), TactileHandSim("ButtonPress")
    outs = []
    for s in (a, b):
        s.reset(7)
        for _ in range(15):
            s.step(s.expert_action())
        outs.append((s.data.qpos.copy(), s.tactile.copy()))
    assert np.array_equal(outs[0][0], outs[1][0]) and np.array_equal(outs[0][1], outs[1][1])
    a.reset(8)
    assert not np.array_equal(a.model.body_pos, b.model.body_pos)


def test_the_tactile_window_pads_with_the_first_frame_then_slides(sim):
    sim.reset(1)
    w = sim.tactile_window
    assert w.shape == (HISTORY, 5, 120, 3)
    assert all(np.array_equal(w[k], w[0]) for k in range(HISTORY))
    frames = []
    for _ in range(12):
        sim.step(sim.expert_action())
        frames.append(sim.tactile.copy())
    assert np.array_equal(sim.tactile_window, np.stack(frames[-HISTORY:]))


def test_a_diverging_simulation_ends_as_unstable(sim):
    sim.reset(0)
    sim.data.qvel[sim.dof_adr[1]] = np.inf
    sim.step(HOME)
    assert sim.termination == "unstable"


def test_gym_info_reports_the_termination_with_the_credit_earned():
    env = TactileHandEnv("ButtonPress", render=False)
    env.reset(seed=0)
    env.sim.data.qvel[env.sim.dof_adr[0]] = np.nan
    _, reward, terminated, truncated, info = env.step(HOME.astype(np.float32))
    assert terminated and not truncated and reward == 0.0
    assert info["termination"] == "unstable" and info["final_score"] == 0.0


def test_a_force_breach_is_a_protective_stop():
    s = TactileHandSim("ButtonPress", cfg=SimConfig(max_contact_force=0.5))
    s.reset(0)
    while s.termination is None:
        s.step(s.expert_action())
    assert s.termination == "protective_stop" and s.status.credit == 0.0


def test_leaving_the_workspace_ends_the_episode():
    s = TactileHandSim("ButtonPress", cfg=SimConfig(workspace_high=(1.1, 0.7, 0.2)))
    s.reset(0)
    s.step(HOME)
    assert s.termination == "workspace"


class QuickButton(ButtonPress):
    timeout_s = 0.1


def test_the_timeout_truncates_with_the_credit_earned():
    env = TactileHandEnv(QuickButton(), render=False)
    env.reset(seed=0)
    ends = [env.step(HOME.astype(np.float32))[2:4] for _ in range(5)]
    assert ends[-1] == (False, True) and all(e == (False, False) for e in ends[:-1])
    info = env._info()
    assert info["termination"] == "timeout" and info["final_score"] == 0.0


def test_gymnasium_ids_are_registered_for_all_tasks():
    for task in envs.TASKS:
        assert f"retouch_rl/{task}-v0" in gym.registry
    env = gym.make("retouch_rl/ButtonPress-v0", render=False)
    obs, info = env.reset(seed=0)
    assert obs["proprio"].shape == (18,) and info["score"] == 0.0 and "images" not in obs


def test_thumb_and_index_pads_meet_in_a_pinch(sim):
    from retouch_rl.envs.expert_utils import pinch

    sim.reset(0)
    q = HOME.copy()
    q[6:] = pinch(1.3)
    for _ in range(50):
        sim.step(q)
    thumb, index = sim.tactile[0].sum(0), sim.tactile[1].sum(0)
    assert thumb[2] > 1.0 and index[2] > 1.0  # both pads pressed (+z = inward normal)
    assert (np.linalg.norm(sim.tactile[0], axis=-1) > 0.01).sum() >= 3


def test_settings_behaves_like_a_read_only_dict():
    assert "ButtonPress" in envs.SETTINGS and "Juggling" not in envs.SETTINGS
    assert envs.SETTINGS.get("Juggling") is None
    assert set(envs.SETTINGS) == set(envs.registered_tasks())
    with pytest.raises(KeyError):
        envs.SETTINGS["Juggling"]


def test_the_control_rate_is_configurable():
    env = envs.make_env("ButtonPress", render=False, substeps=5)
    assert env.control_dt == pytest.approx(0.01)
    sim = env.envs[0].sim
    assert sim.max_steps == 6000  # 60 s at 100 Hz
    env.reset()
    t0 = sim.time
    env.rand_step()
    assert sim.time - t0 == pytest.approx(0.01)


def test_a_task_module_that_fails_to_import_is_named_when_its_task_is_asked_for(monkeypatch):
    from retouch_rl.envs import task as registry

    registry.task_class("ButtonPress")  # load every module first
    monkeypatch.delitem(registry._REGISTRY, "CobGrasp")
    monkeypatch.setitem(registry._BROKEN, "retouch_rl.envs.tasks.cob_grasp", SyntaxError("invalid syntax (line 3)"))
    with pytest.raises(ValueError, match=r"cob_grasp: SyntaxError: invalid syntax"):
        TactileHandSim("CobGrasp")
    assert TactileHandSim("ButtonPress").task.name == "ButtonPress"  # the others still work
