"""Sponge Wipe: the wipe and scratch rubric on hand-made presses, the hidden foam, settings, and
the full and force-blind experts on the real model."""
import mujoco
import numpy as np
import pytest

from retouch_rl.envs import expert_policy, make_env
from retouch_rl.envs.sim import TactileHandSim
from retouch_rl.envs.tasks.sponge_wipe import BASE_HALF_Z, N_MARKS, SpongeWipe
from retouch_rl.envs.touch_audit import vision_probe
from retouch_rl.schema import Keys

P = SpongeWipe.params["standard"]
WIPE, SCRATCH = P["wipe_force"].default, P["scratch_force"].default
PADS = ("index", "middle", "ring", "little")


@pytest.fixture(scope="module")
def sim():
    return TactileHandSim("SpongeWipe")


def _run(sim, blind=None, max_steps=None):
    """Run the expert. Returns, per step with the hand on the sponge: the board force (N), the
    commanded press depth below the uncompressed top (m) and the share of the hand's force on the
    sponge that goes through the finger pads."""
    t, log = sim.task, []
    pads = [sim.geom_id(f"{f}_pad") for f in PADS]
    while sim.termination is None and (max_steps is None or sim.steps < max_steps):
        sim.step(sim.expert_action(blind))
        hand = sim.contact_force(t.hand_geom, t.sponge_geoms)
        if hand > 1.0:
            share = sim.contact_force(pads, t.sponge_geoms) / hand
            log.append((t.force, t.rest_top(sim) - t._commanded_point(sim)[2], share))
    return np.array(log).reshape(-1, 3)


def _press(sim, xy, force, steps, slide=(0.0, 0.0)):
    """Put the sponge's base on the board at ``xy`` (one unpressed step), then push it down with
    ``force`` N for ``steps`` control steps, sliding it by ``slide`` (m) before each; the foam is
    not involved. Returns the board forces (N) of the pressed steps."""
    t, d = sim.task, sim.data
    d.qpos[t.qadr: t.qadr + 7] = [*xy, t.height + BASE_HALF_Z, 1, 0, 0, 0]
    d.qvel[:] = 0.0
    mujoco.mj_forward(sim.model, d)
    sim.step(sim.proprio)
    forces = []
    for _ in range(steps):
        if sim.termination is not None:
            break
        d.qpos[t.qadr: t.qadr + 2] += slide
        d.xfrc_applied[t.sponge, 2] = -force
        sim.step(sim.proprio)
        forces.append(t.force)
    d.xfrc_applied[t.sponge, 2] = 0.0
    return np.array(forces)


def test_the_board_starts_with_every_mark_and_scores_zero(sim):
    sim.reset(0)
    for _ in range(10):
        sim.step(sim.proprio)
    assert (sim.task.paint == 1.0).all() and sim.status.credit == 0.0
    assert (sim.model.geom_rgba[sim.task.marks, 3] == 1.0).all()


def test_paint_comes_off_in_proportion_to_force_times_sliding_and_only_from_the_wipe_force(sim):
    sim.reset(1)
    t = sim.task
    mark = t.mark_xy(sim)[0].copy()
    assert _press(sim, mark, WIPE + 1.0, 15)[-1] > WIPE  # pressed hard enough but still: nothing wiped
    assert _press(sim, mark - [0.01, 0], WIPE - 1.5, 10, slide=(0.002, 0))[-1] < WIPE  # slid, too light
    assert t.paint[0] > 0.999 and sim.status.credit == 0.0
    forces = _press(sim, mark - [0.01, 0], 6.0, 10, slide=(0.002, 0))
    expected = forces[forces >= WIPE].sum() * 0.002 / t.p.paint_work
    assert 0.05 < 1.0 - t.paint[0] == pytest.approx(expected, rel=0.05)
    assert sim.model.geom_rgba[t.marks[0], 0] > t.mark_rgba[0]  # the mark fades toward the board
    for _ in range(5):  # strokes to and fro
        _press(sim, mark - [0.01, 0], 6.0, 10, slide=(0.002, 0))
    assert t.paint[0] == 0.0 and sim.status.credit == 0.5 and sim.status.rubric["some_removed"]
    assert sim.model.geom_rgba[t.marks[0], 3] == 0.0  # gone


def test_wiping_every_mark_scores_one_and_ends_the_episode(sim):
    sim.reset(2)
    t = sim.task
    for k in range(N_MARKS):
        for _ in range(6):
            if t.paint[k] > 0:  # the sponge may cover two marks at once
                _press(sim, t.mark_xy(sim)[k] - [0.01, 0], 6.0, 10, slide=(0.002, 0))
    assert sim.status.credit == 1.0 and sim.termination == "success"


def test_holding_the_press_over_the_scratch_force_fails_but_a_brief_spike_does_not(sim):
    sim.reset(3)
    t = sim.task
    mark = t.mark_xy(sim)[0].copy()
    for _ in range(6):
        _press(sim, mark - [0.01, 0], 6.0, 10, slide=(0.002, 0))
    credit = sim.status.credit
    hold = int(round(t.p.scratch_time / sim.cfg.control_dt))
    assert (_press(sim, mark, SCRATCH + 4.0, hold - 4)[3:] > SCRATCH).all()  # a kick shorter than scratch_time
    _press(sim, mark, 6.0, hold)  # ... paid back by time below the scratch force
    assert sim.termination is None
    _press(sim, mark, SCRATCH + 1.0, hold + 5)
    assert sim.termination == "failure" and "scratched" in sim.reason
    assert credit > 0 and sim.status.credit == credit  # the marks already wiped stay wiped


def _load_top(sim, forces, steps=3):
    """Press the foam's top with each of ``forces`` (N) in turn, ``steps`` control steps each;
    returns the compression (m) after each."""
    t, out = sim.task, []
    for f in forces:
        sim.data.xfrc_applied[t.top, 2] = -f
        for _ in range(steps):
            sim.step(sim.proprio)
        out.append(t.compression(sim))
    sim.data.xfrc_applied[t.top, 2] = 0.0
    return np.array(out)


def test_the_foam_stiffness_is_hidden_and_sets_how_far_a_press_sinks_it(sim):
    ks, seen = [], []
    for hidden_seed in (11, 12):
        sim.reset(4, {"hidden_seed": hidden_seed})
        t = sim.task
        seen.append((sim.data.qpos[t.qadr: t.qadr + 7].copy(), t.mark_xy(sim).copy(), t.height))
        k, give = t.hidden["foam_stiffness"], t.p.foam_give
        lo, hi = t.p.foam_stiffness
        assert lo <= k <= hi and abs(t.compression(sim)) < 1e-9
        ks.append(k)
        ramp = np.arange(0.1, 5.01, 0.1)  # pressed in slowly: the loading branch
        sunk = _load_top(sim, ramp)
        assert np.abs(sunk[ramp < give - 0.05]).max() < 1e-6  # nothing gives below the foam's give
        assert sunk[-1] == pytest.approx((5.0 - give) / k, rel=0.02)
        held = _load_top(sim, [5.0 - 1.5 * give], steps=20)  # eased off by less than twice the give
        assert held[0] == pytest.approx(sunk[-1], abs=2e-4)  # the foam's hysteresis holds it
    assert ks[0] != ks[1]
    for a, b in zip(*seen):  # what the cameras see is the same (to float rounding)
        assert np.allclose(a, b, rtol=0, atol=1e-12)


def test_two_foam_stiffnesses_render_alike_at_reset_and_first_touch():
    assert vision_probe("SpongeWipe", "standard", 0) == (0, 0)


def test_settings_heights_and_params():
    s = TactileHandSim("SpongeWipe", setting="height")
    seen = set()
    for seed in range(10):
        s.reset(seed)
        top = s.data.geom_xpos[s.task.board_geom][2] + s.model.geom_size[s.task.board_geom][2]
        assert top == pytest.approx(s.task.height)
        seen.add(s.task.height)
    assert seen == {0.025, 0.05} and not seen & set(P["board_height"].default)  # the test heights are unseen
    s = TactileHandSim("SpongeWipe", setting_params={"foam_stiffness": 400.0})
    s.reset(0)
    assert s.task.hidden["foam_stiffness"] == 400.0
    for bad in ({"foam_stiffness": (-5.0, 100.0)}, {"scratch_time": 0.0}, {"wipe_force": "hard"}):
        with pytest.raises(ValueError, match="setting_params"):
            TactileHandSim("SpongeWipe", setting_params=bad)


def test_reset_and_step_are_deterministic_by_seed(sim):
    runs = []
    for seed in (3, 3, 4):
        sim.reset(seed)
        _run(sim, max_steps=60)
        runs.append((sim.data.qpos.copy(), sim.tactile.copy()))
    assert np.array_equal(runs[0][0], runs[1][0]) and np.array_equal(runs[0][1], runs[1][1])
    assert not np.array_equal(runs[0][0], runs[2][0])


@pytest.fixture(scope="module")
def soft_and_stiff():
    """The full expert on one episode with a soft and with a stiff foam."""
    out = {}
    for k in (200.0, 800.0):
        s = TactileHandSim("SpongeWipe", setting_params={"foam_stiffness": k})
        s.reset(6)
        log = _run(s)
        out[k] = (s.termination, s.status.credit, log)
    return out


def test_the_expert_holds_the_force_window_with_its_finger_pads(soft_and_stiff):
    for termination, credit, log in soft_and_stiff.values():
        force = log[len(log) // 5:, 0]  # past the first press
        assert termination == "success" and credit == 1.0
        assert log[:, 2].mean() > 0.95  # the pads carry the press
        assert np.mean((force >= WIPE) & (force <= SCRATCH)) > 0.9 and force.max() < SCRATCH + 1.0


def test_the_expert_feels_its_way_to_a_deeper_press_on_softer_foam(soft_and_stiff):
    soft, stiff = soft_and_stiff[200.0][2], soft_and_stiff[800.0][2]
    assert np.median(soft[:, 1]) - np.median(stiff[:, 1]) > 0.01  # m: the hidden stiffness sets the depth
    assert abs(np.median(soft[:, 0]) - np.median(stiff[:, 0])) < 0.5  # N: ... not the force


def test_a_fixed_press_depth_fails_the_soft_or_the_stiff_foam(soft_and_stiff):
    """The depth that wipes with the soft foam scratches with the stiff one; the one that wipes
    with the stiff foam leaves the soft one's paint on."""
    soft_depth = float(np.median(soft_and_stiff[200.0][2][:, 1]))
    stiff_depth = float(np.median(soft_and_stiff[800.0][2][:, 1]))
    s = TactileHandSim("SpongeWipe", setting_params={"foam_stiffness": 800.0})
    s.reset(6)
    _run(s, blind=soft_depth)
    assert s.termination == "failure" and "scratched" in s.reason
    s = TactileHandSim("SpongeWipe", setting_params={"foam_stiffness": 200.0})
    s.reset(6)
    _run(s, blind=stiff_depth, max_steps=400)  # the full expert is done by then
    assert s.termination is None and (s.task.paint == 1.0).all()


def test_the_expert_recovers_when_the_sponge_is_moved_away(sim):
    sim.reset(6)
    _run(sim, max_steps=180)
    t = sim.task
    assert sim.termination is None and (t.paint > 0).any()  # mid-wipe
    board = sim.model.body_pos[t.board][:2]
    sim.data.qpos[t.qadr: t.qadr + 3] = [*(board + [-0.06, 0.08]), t.height + BASE_HALF_Z]
    mujoco.mj_forward(sim.model, sim.data)
    _run(sim)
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
