"""Cob Grasp: the rubric on hand-made states, the crush window, the hidden cob, the settings and the
experts (full and force-blind)."""
import mujoco
import numpy as np
import pytest

from retouch_rl.envs import expert_policy, make_env
from retouch_rl.envs.sim import TactileHandSim
from retouch_rl.envs.task import TaskStatus
from retouch_rl.envs.tasks.cob_grasp import COB_HALF, LIFT, MAX_TILT, SLIP, CobGrasp
from retouch_rl.schema import Keys

G = 9.81
# Two cobs at the ends of maturity (setting_params): the hold (~1.5-2 m g / (2 mu)) and crush
# windows of one lie far apart from the other's.
TENDER = {"mass": 0.035, "friction": 1.1, "crush_force": 0.5, "spread": 0.0}  # m g / (2 mu) = 0.16 N
FIRM = {"mass": 0.15, "friction": 0.42, "crush_force": 5.3, "spread": 0.0}  # m g / (2 mu) = 1.75 N


@pytest.fixture(scope="module")
def sim():
    return TactileHandSim("CobGrasp")


def _run(sim, blind=None, max_steps=None):
    while sim.termination is None and (max_steps is None or sim.steps < max_steps):
        sim.step(sim.expert_action(blind))


def _pinch_and_lift(sim, seed, options=None):
    """Run the expert until the cob is pinched and lifted (a hand-made starting state)."""
    sim.reset(seed, options)
    while not sim.status.rubric.get("stable_grasp"):
        sim.step(sim.expert_action())
        assert sim.termination is None


def _turn_cob(sim, angle):
    """Tilt the cob by ``angle`` (rad) about the line through the two pad centres (the pinch line,
    along world x), so it stays between the pads."""
    t, d = sim.task, sim.data
    pivot = (d.geom_xpos[t.pads["thumb"]] + d.geom_xpos[t.pads["index"]]) / 2
    c, s = np.cos(angle), np.sin(angle)
    rot = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    d.qpos[t.qadr: t.qadr + 3] = pivot + rot @ (d.xpos[t.body] - pivot)
    d.qpos[t.qadr + 3: t.qadr + 7] = [np.cos(angle / 2), np.sin(angle / 2), 0, 0]
    mujoco.mj_forward(sim.model, sim.data)


def _hold_arm(sim, hand):
    """``(18,)`` command: the arm where it is, the hand at ``hand``."""
    return np.concatenate([sim.proprio[:6], hand])


def _pinch(sim):
    """Normal force (N) of the harder-pressing of the thumb and index pads on the cob."""
    t = sim.task
    return max(sim.contact_force(t.pads[f], t.geom) for f in ("thumb", "index"))


# ---- rubric -------------------------------------------------------------------------------------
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
    _run(sim)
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


# ---- the crush window ---------------------------------------------------------------------------
def test_squeezing_past_the_crush_limit_crushes_the_cob(sim):
    _pinch_and_lift(sim, 4)
    t = sim.task
    steps = 0
    while sim.termination is None:
        sim.step(_hold_arm(sim, t.press(sim, 1.6 * t.crush)))  # the arm holds, the pinch overloads
        steps += 1
    assert sim.termination == "failure" and sim.reason == "the cob was crushed"
    assert sim.status.credit == 0.0  # a crushed cob loses the lift and the pinch it had earned
    assert steps * sim.cfg.control_dt <= t.p.crush_time + 0.1


def test_an_overload_shorter_than_the_crush_time_leaves_the_cob_whole(sim):
    _pinch_and_lift(sim, 4)
    t = sim.task
    for _ in range(2):  # 40 ms over the limit, then the expert's own pinch again
        sim.step(_hold_arm(sim, t.press(sim, 1.6 * t.crush)))
    assert _pinch(sim) > t.crush
    _run(sim)
    assert sim.termination == "success"


def test_too_weak_a_pinch_leaves_the_cob_in_its_holder(sim):
    sim.reset(5, {"setting_params": FIRM})
    _run(sim, blind=0.7, max_steps=500)  # 0.4 m g / (2 mu): the pads slide up the cob
    assert sim.termination is None and sim.status.credit == 0.0
    assert sim.task.base_lift(sim) < LIFT / 5


def test_the_full_expert_pinches_within_the_window_of_each_hidden_cob(sim):
    holds = {}
    for name, cob in (("tender", TENDER), ("firm", FIRM)):
        sim.reset(6, {"setting_params": cob})
        forces = []
        while sim.termination is None:
            sim.step(sim.expert_action())
            forces.append(_pinch(sim))
            if sim.task.held_since is not None:
                holds.setdefault(name, []).append(forces[-1])
        assert sim.termination == "success", name
        need = cob["mass"] * G / (2 * cob["friction"])
        assert need < np.mean(holds[name]) < cob["crush_force"]
        assert max(forces) < 1.5 * cob["crush_force"]  # the transient stays short of crushing
    assert np.mean(holds["firm"]) > 5 * np.mean(holds["tender"])  # touch set the pinch, not a constant


def test_no_fixed_pinch_holds_both_a_tender_and_a_firm_cob(sim):
    """Each fixed force fails one of the two cobs (crushes the tender one or cannot lift the firm
    one) within the steps the full expert needs for both."""
    for force in (0.4, 1.3, 3.5):
        results = []
        for cob in (TENDER, FIRM):
            sim.reset(6, {"setting_params": cob})
            _run(sim, blind=force, max_steps=500)
            results.append(sim.termination)
        assert results.count("success") <= 1, (force, results)


def test_the_hidden_cob_follows_its_maturity(sim):
    cobs = []
    for seed in range(30):
        sim.reset(seed)
        h = sim.task.hidden
        assert sim.model.body_mass[sim.task.body] == pytest.approx(h["mass"])
        assert sim.model.geom_friction[sim.task.geom, 0] == pytest.approx(h["friction"])
        cobs.append((h["mass"], h["friction"], h["crush_force"]))
    m, mu, crush = np.array(cobs).T
    need = m * G / (2 * mu)
    assert need.max() / need.min() > 8  # a wide range of holding forces ...
    assert 2.0 < (crush / need).min() and (crush / need).max() < 4.5  # ... each with its own crush limit
    assert np.corrcoef(m, mu)[0, 1] < -0.5  # heavier cobs are slicker


def test_the_hidden_properties_change_only_with_the_hidden_seed(sim):
    sim.reset(7)
    a = (dict(sim.task.hidden), sim.task.xy.copy(), sim.task.height)
    sim.reset(7, {"hidden_seed": 99})
    b = (dict(sim.task.hidden), sim.task.xy.copy(), sim.task.height)
    assert a[0] != b[0] and np.array_equal(a[1], b[1]) and a[2] == b[2]


def test_cobs_of_other_mass_rest_and_take_the_first_touch_alike():
    """The holder's contacts make the cob's mass invisible until the pinch lifts it: two episodes
    that differ in mass alone agree to nanometres at the reset and at the first touch."""
    sims = [TactileHandSim("CobGrasp") for _ in range(2)]
    for s, mass in zip(sims, (0.03, 0.15)):
        s.reset(2, {"setting_params": {"mass": mass, "friction": 0.8, "crush_force": 2.0, "spread": 0.0}})
    assert np.abs(sims[0].data.qpos - sims[1].data.qpos).max() < 1e-7
    while not any(np.abs(s.true_tactile).max() > 0 for s in sims):
        action = sims[0].expert_action()
        for s in sims:
            s.step(action)
        assert sims[0].steps < 300
    assert np.abs(sims[0].data.qpos - sims[1].data.qpos).max() < 1e-7


def test_setting_params_are_checked():
    with pytest.raises(ValueError, match="mass"):
        TactileHandSim("CobGrasp", setting_params={"mass": -0.1})
    with pytest.raises(ValueError, match="friction"):
        TactileHandSim("CobGrasp", setting_params={"friction": (1.0, 0.5)})


# ---- settings, determinism ----------------------------------------------------------------------
def test_positions_follow_the_setting():
    p = CobGrasp.param_spec("standard")
    (x0, x1), (y0, y1) = p["x"].default, p["y"].default
    inside = lambda q: x0 <= q[0] <= x1 and y0 <= q[1] <= y1  # noqa: E731
    for setting, expect_inside in (("standard", True), ("position", False)):
        s = TactileHandSim("CobGrasp", setting=setting)
        for seed in range(10):
            s.reset(seed)
            assert inside(s.task.xy) == expect_inside
            assert p["height"].default[0] <= s.task.height <= p["height"].default[1]
            assert s.data.xpos[s.task.body][2] == pytest.approx(s.task.height + COB_HALF, abs=1e-3)


def test_reset_and_step_are_deterministic_by_seed(sim):
    runs = []
    for seed in (4, 4, 5):
        sim.reset(seed)
        _run(sim, max_steps=120)
        runs.append((sim.data.qpos.copy(), sim.tactile.copy()))
    assert np.array_equal(runs[0][0], runs[1][0]) and np.array_equal(runs[0][1], runs[1][1])
    assert not np.array_equal(runs[0][0], runs[2][0])


# ---- the expert ---------------------------------------------------------------------------------
def test_the_expert_pinches_with_the_thumb_and_index_pads(sim):
    sim.reset(8)
    t = sim.task
    shares, thumb = [], []
    while sim.termination is None:
        sim.step(sim.expert_action())
        if t.held_since is not None:
            shares.append(sim.contact_force(list(t.pads.values()), t.geom) / sim.contact_force(t.hand_geom, t.geom))
            thumb.append(sim.pad_forces()[0, 2])
    assert sim.termination == "success" and sim.status.credit == 1.0
    assert np.mean(shares) > 0.95 and min(thumb) > 0.1  # the pads carry the load, the thumb opposed


def test_the_expert_grasps_again_after_the_cob_is_put_back(sim):
    _pinch_and_lift(sim, 9)
    t = sim.task
    sim.data.qpos[t.qadr: t.qadr + 7] = [*t.xy, t.height + COB_HALF, 1, 0, 0, 0]  # snatched back
    sim.data.qvel[:] = 0.0
    mujoco.mj_forward(sim.model, sim.data)
    t0 = sim.time
    _run(sim)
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
    td = env.rollout(480, expert_policy(), break_when_any_done=False)
    assert td["next", Keys.SCORE].amax(-1).tolist() == [1.0, 1.0]
    env.close()
