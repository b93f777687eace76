"""Sponge Wipe: rubric on hand-made states, heights per setting, determinism and the expert."""
import mujoco
import numpy as np
import pytest

from retouch_rl.envs import expert_policy, make_env
from retouch_rl.envs.sim import TactileHandSim
from retouch_rl.envs.tasks.sponge_wipe import HEIGHTS, N_MARKS, SPONGE_HALF, WIPE_FORCE
from retouch_rl.schema import Keys


@pytest.fixture(scope="module")
def sim():
    return TactileHandSim("SpongeWipe")


def _run_expert(sim, max_steps=None):
    while sim.termination is None and (max_steps is None or sim.steps < max_steps):
        sim.step(sim.expert_action())


def _press_sponge_on(sim, xy, force, steps=5):
    """Teleport the sponge over ``xy`` on the board and push it down with ``force`` N."""
    t = sim.task
    sim.data.qpos[t.qadr: t.qadr + 7] = [*xy, t.height + SPONGE_HALF[2], 1, 0, 0, 0]
    sim.data.qvel[:] = 0.0
    mujoco.mj_forward(sim.model, sim.data)
    sim.data.xfrc_applied[t.sponge, 2] = -force
    for _ in range(steps):
        if sim.termination is None:
            sim.step(sim.proprio)
    sim.data.xfrc_applied[t.sponge, 2] = 0.0
    return sim.status


def test_the_board_starts_with_every_mark_and_scores_zero(sim):
    sim.reset(0)
    for _ in range(10):
        sim.step(sim.proprio)
    assert sim.task.remaining.all() and sim.status.credit == 0.0
    assert (sim.model.geom_rgba[sim.task.marks, 3] == 1.0).all()


def test_a_resting_sponge_does_not_wipe_but_a_pressed_one_does(sim):
    sim.reset(1)
    marks = sim.task.mark_xy(sim).copy()
    assert _press_sponge_on(sim, marks[0], 0.0).credit == 0.0  # its own weight is below WIPE_FORCE
    status = _press_sponge_on(sim, marks[0], WIPE_FORCE + 2.0)
    assert status.credit == 0.5 and status.rubric == {"some_removed": True, "all_removed": False}
    assert not sim.task.remaining[0] and sim.model.geom_rgba[sim.task.marks[0], 3] == 0.0  # the mark vanished


def test_wiping_every_mark_scores_one_and_ends_the_episode(sim):
    sim.reset(2)
    marks = sim.task.mark_xy(sim).copy()
    for k in range(N_MARKS):
        if sim.task.remaining[k]:  # the sponge may cover two marks at once
            assert sim.status.credit == (0.5 if k else 0.0)
            status = _press_sponge_on(sim, marks[k], WIPE_FORCE + 2.0, steps=3)
    assert status.credit == 1.0 and status.success and sim.termination == "success"


def test_board_heights_follow_the_setting():
    for setting in ("standard", "height"):
        s = TactileHandSim("SpongeWipe", setting=setting)
        seen = set()
        for seed in range(12):
            s.reset(seed)
            assert s.task.height in HEIGHTS[setting]
            top = s.data.geom_xpos[s.task.board_geom][2] + s.model.geom_size[s.task.board_geom][2]
            assert top == pytest.approx(s.task.height)
            seen.add(s.task.height)
        assert seen == set(HEIGHTS[setting])  # every height of the setting occurs
    assert not set(HEIGHTS["standard"]) & set(HEIGHTS["height"])  # the test heights are unseen


def test_reset_and_step_are_deterministic_by_seed(sim):
    runs = []
    for seed in (3, 3, 4):
        sim.reset(seed)
        _run_expert(sim, max_steps=40)
        runs.append((sim.data.qpos.copy(), sim.tactile.copy()))
    assert np.array_equal(runs[0][0], runs[1][0]) and np.array_equal(runs[0][1], runs[1][1])
    assert not np.array_equal(runs[0][0], runs[2][0])


def test_the_expert_wipes_every_mark_pressing_with_the_finger_pads(sim):
    sim.reset(5)
    felt = 0.0
    while sim.termination is None:
        sim.step(sim.expert_action())
        felt = max(felt, float(sim.tactile[1:4, :, 2].sum()))
    assert sim.termination == "success" and sim.status.credit == 1.0
    assert felt > WIPE_FORCE  # the press is felt on the index, middle and ring pads (N)


def test_the_expert_recovers_when_the_sponge_is_moved_away(sim):
    sim.reset(6)
    _run_expert(sim, max_steps=150)
    t = sim.task
    assert sim.termination is None and t.remaining.any()  # mid-wipe
    board = sim.model.body_pos[t.board][:2]
    sim.data.qpos[t.qadr: t.qadr + 3] = [*(board + [-0.06, 0.08]), t.height + SPONGE_HALF[2]]
    mujoco.mj_forward(sim.model, sim.data)
    _run_expert(sim)
    assert sim.status.credit == 1.0


def test_a_flicked_sponge_stays_numerically_stable(sim):
    """A sponge flicked off the board spins; the integrator must not blow it up (see ``sponge_wipe.py``)."""
    dof = sim.model.jnt_dofadr[sim.joint_id("sponge")]
    for trial in range(6):
        sim.reset(trial)
        rng = np.random.default_rng(trial)
        t = sim.task
        quat = rng.normal(size=4)
        board = sim.model.body_pos[t.board][:2]
        sim.data.qpos[t.qadr: t.qadr + 7] = [*board, t.height + 0.15, *(quat / np.linalg.norm(quat))]
        sim.data.qvel[dof: dof + 6] = [*rng.normal(0, 0.3, 3), *rng.normal(0, 25, 3)]
        mujoco.mj_forward(sim.model, sim.data)
        for _ in range(60):
            sim.step(sim.proprio)
            assert sim.termination is None
        assert np.abs(sim.data.qvel[dof: dof + 6]).max() < 100.0


def test_the_batched_torchrl_env_runs_the_expert_to_full_score():
    env = make_env("SpongeWipe", setting="height", num_envs=2, render=False, seed=0, expert_labels=True)
    td = env.rollout(600, expert_policy(), break_when_any_done=False)
    assert td["next", Keys.SCORE].amax(-1).tolist() == [1.0, 1.0]
    env.close()


@pytest.mark.slow
@pytest.mark.parametrize("setting,threshold", [("standard", 0.95), ("height", 0.9)])
def test_expert_mean_score_over_20_seeds(setting, threshold):
    s = TactileHandSim("SpongeWipe", setting=setting)
    scores = []
    for seed in range(20):
        s.reset(seed)
        _run_expert(s)
        scores.append(s.status.credit)
    print(f"SpongeWipe/{setting} expert mean score over 20 seeds: {np.mean(scores):.3f}")
    assert np.mean(scores) >= threshold
