"""Liquid Transfer: the rubric on hand-made states, the liquid model, lighting, and the expert."""
import numpy as np
import pytest

from retouch_rl.envs.render import MultiViewRenderer
from retouch_rl.envs.sim import TactileHandSim
from retouch_rl.envs.tasks.liquid_transfer import CAPACITY, LEVEL_RANGE, MASS_RANGE, SQUEEZE_RANGE


@pytest.fixture(scope="module")
def sim():
    return TactileHandSim("LiquidTransfer")


def _run_expert(sim, until=lambda s: False, max_steps=None):
    while sim.termination is None and not until(sim) and (max_steps is None or sim.steps < max_steps):
        sim.step(sim.expert_action())


def test_the_dropper_in_its_holder_scores_zero(sim):
    sim.reset(0)
    for _ in range(10):
        sim.step(sim.proprio)
    assert sim.status.credit == 0.0 and sim.task.volume == 0.0 and not sim.status.success


def test_rubric_credits_grasp_aspirate_and_dispense(sim):
    sim.reset(1)
    task = sim.task
    _run_expert(sim, until=lambda s: s.status.rubric.get("grasped"))
    assert sim.status.credit == pytest.approx(0.3) and task.volume == 0.0
    task.volume = 0.4 * CAPACITY  # not enough to count as aspirated
    assert task.evaluate(sim).credit == pytest.approx(0.3)
    task.volume = 0.6 * CAPACITY
    assert task.evaluate(sim).credit == pytest.approx(0.6)
    task.volume, task.dispensed = 0.0, 0.3 * CAPACITY  # credit once earned stays; 0.3 ml is too little
    status = task.evaluate(sim)
    assert status.credit == pytest.approx(0.6) and not status.success
    task.dispensed = 0.6 * CAPACITY
    status = task.evaluate(sim)
    assert status.credit == pytest.approx(1.0) and status.success


def test_a_squeeze_aspirates_only_below_the_surface_and_spills_elsewhere(sim):
    sim.reset(2)
    task = sim.task
    _run_expert(sim, until=lambda s: s.task.volume > 0)  # the first squeeze inside the source
    assert task.submerged(sim) and task.squeezed(sim)
    assert task.volume == pytest.approx(2.5 * sim.cfg.control_dt)
    _run_expert(sim, until=lambda s: s.task.tip_pos(s)[2] > 0.1)  # carried up, on the way to the beaker
    assert task.volume == pytest.approx(CAPACITY) and task.spilled == 0.0  # released before leaving
    # Squeeze in mid-air, the arm held still: the liquid is lost, not dispensed.
    for _ in range(40):
        a = sim.proprio.copy()
        a[10:] = 1.5
        sim.step(a)
    assert task.spilled > 0.5 and task.dispensed == 0.0


def test_randomization_is_seeded_and_within_ranges(sim):
    seen = []
    for seed in range(5):
        sim.reset(seed)
        t = sim.task
        assert SQUEEZE_RANGE[0] <= t.squeeze_n <= SQUEEZE_RANGE[1]
        assert LEVEL_RANGE[0] <= t.level <= LEVEL_RANGE[1]
        assert MASS_RANGE[0] <= sim.model.body_mass[t.body] <= MASS_RANGE[1]
        seen.append((round(t.squeeze_n, 3), *np.round(sim.data.xpos[t.body][:2], 4)))
    assert len(set(seen)) == 5


def test_reset_and_steps_are_deterministic_by_seed(sim):
    runs = []
    for _ in range(2):
        sim.reset(3)
        _run_expert(sim, max_steps=30)
        runs.append((sim.task.squeeze_n, sim.data.qpos.copy(), sim.tactile.copy()))
    assert runs[0][0] == runs[1][0]
    assert np.array_equal(runs[0][1], runs[1][1]) and np.array_equal(runs[0][2], runs[1][2])


def test_the_expert_transfers_the_liquid(sim):
    sim.reset(4)
    _run_expert(sim)
    assert sim.termination == "success" and sim.status.credit == pytest.approx(1.0)
    assert sim.task.dispensed >= 0.5 * CAPACITY and sim.task.spilled == 0.0
    assert sim.time < 30.0


def test_lighting_changes_during_the_episode_and_standard_lights_stay():
    s = TactileHandSim("LiquidTransfer", setting="lighting")
    s.reset(0)
    lamps = s.task.lamps
    before = s.model.light_diffuse[lamps].copy()
    for _ in range(50):
        s.step(s.expert_action())
    assert np.abs(s.model.light_diffuse[lamps] - before).max() > 0.02
    std = TactileHandSim("LiquidTransfer")
    std.reset(0)
    before = std.model.light_diffuse[std.task.lamps].copy()
    for _ in range(50):
        std.step(std.expert_action())
    assert np.array_equal(std.model.light_diffuse[std.task.lamps], before)


def test_the_expert_refills_a_dropper_that_lost_its_liquid(sim):
    """Closed loop: liquid vanishes mid-carry (as after a stray squeeze); the expert goes back."""
    sim.reset(5)
    task = sim.task
    _run_expert(sim, until=lambda s: s.task.volume >= CAPACITY and s.task.tip_pos(s)[2] > 0.1)
    task.volume = 0.2 * CAPACITY
    _run_expert(sim, until=lambda s: s.task.submerged(s))
    assert task.dispensed == 0.0  # it went back to the source, not on to the beaker
    _run_expert(sim)
    assert sim.termination == "success" and sim.status.credit == pytest.approx(1.0)


def test_dynamic_lights_change_the_images_of_a_still_scene():
    def frames(setting):
        s = TactileHandSim("LiquidTransfer", setting=setting)
        s.reset(1)
        r = MultiViewRenderer(s.model, 48, views=("front",))
        try:
            first = r.render(s.data)["front"].astype(float)
            for _ in range(60):  # 1.2 s holding still
                s.step(s.proprio)
            return np.abs(r.render(s.data)["front"].astype(float) - first).mean()
        finally:
            r.close()

    assert frames("lighting") > 5.0 * max(frames("standard"), 0.2)


def test_lighting_is_only_a_liquid_transfer_setting():
    with pytest.raises(ValueError, match="valid settings"):
        TactileHandSim("ButtonPress", setting="lighting")


@pytest.mark.slow
@pytest.mark.parametrize("setting,threshold", [("standard", 0.95), ("lighting", 0.9)])
def test_expert_mean_score_over_20_seeds(setting, threshold):
    s = TactileHandSim("LiquidTransfer", setting=setting)
    scores = []
    for seed in range(20):
        s.reset(seed)
        _run_expert(s)
        scores.append(s.status.credit)
    print(f"LiquidTransfer/{setting} expert mean score over 20 seeds: {np.mean(scores):.3f}")
    assert np.mean(scores) >= threshold
