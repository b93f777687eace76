"""Liquid Transfer: the bulb's mechanics, the liquid it moves, the rubric, the experts and the lights."""
import mujoco
import numpy as np
import pytest

from retouch_rl.envs.render import MultiViewRenderer
from retouch_rl.envs.sim import TactileHandSim
from retouch_rl.envs.task import BlindfoldError
from retouch_rl.envs.touch_audit import vision_probe

SOFT, STIFF = 400.0, 2500.0  # N/m, bulbs near the ends of the hidden range


@pytest.fixture(scope="module")
def sim():
    return TactileHandSim("LiquidTransfer")


def _run(sim, blind=None, until=lambda s: False):
    while sim.termination is None and not until(sim):
        sim.step(sim.expert_action(blind))


def _press_cheeks(sim, force, steps=150):
    """Push both cheeks inward with ``force`` N each (no hand) and let them settle."""
    sim.data.qfrc_applied[:] = 0.0
    sim.data.qfrc_applied[sim.task.cheek_dof] = force
    for _ in range(steps):
        mujoco.mj_step(sim.model, sim.data)
    sim.data.qfrc_applied[:] = 0.0
    return sim.task.travel(sim)


def _place_tip(sim, xyz):
    """Teleport the dropper, upright, so that its tip is at ``xyz``."""
    t = sim.task
    offset = sim.data.xpos[t.body] - t.tip_pos(sim)
    sim.data.qpos[t.qadr: t.qadr + 7] = [*(np.asarray(xyz) + offset), 1, 0, 0, 0]
    mujoco.mj_forward(sim.model, sim.data)


def _set_travel(sim, per_cheek):
    sim.data.qpos[sim.task.cheek_qadr] = per_cheek
    mujoco.mj_forward(sim.model, sim.data)


def test_the_dropper_in_its_holder_scores_zero(sim):
    sim.reset(0)
    for _ in range(10):
        sim.step(sim.proprio)
    assert sim.status.credit == 0.0 and sim.task.volume == 0.0 and sim.task.travel(sim) == 0.0


@pytest.mark.parametrize("k", [SOFT, STIFF])
def test_the_bulb_gives_at_its_preload_then_travels_by_its_hidden_stiffness(k):
    s = TactileHandSim("LiquidTransfer", setting_params={"bulb_stiffness": k})
    s.reset(0)
    give = s.task.p.bulb_give
    assert _press_cheeks(s, 0.8 * give) < 1e-5  # below the give the cheeks stay on their stops
    travel = _press_cheeks(s, give + 1.0, steps=int(6 * 300 / k / 0.002) + 100)
    assert travel / 2 == pytest.approx(1.0 / k, rel=0.05)


def test_a_release_under_the_surface_draws_what_the_squeeze_pushed_out(sim):
    sim.reset(1)
    t, p = sim.task, sim.task.p
    source, beaker = sim.data.xpos[t.source].copy(), sim.data.xpos[t.beaker].copy()
    _place_tip(sim, [source[0], source[1], t.level - 0.01])
    _set_travel(sim, 0.002)
    t._flow(sim)  # squeezed with an empty tube: air bubbles out
    assert t.volume == 0.0
    _set_travel(sim, 0.0)
    t._flow(sim)  # released under the surface: liquid rises into the tube
    assert t.volume == pytest.approx(p.ml_per_m * 0.004)
    _set_travel(sim, 0.002)
    _set_travel(sim, 0.0)
    t._flow(sim)
    _set_travel(sim, 0.002)
    t._flow(sim)  # a second squeeze under the surface pushes the drawn liquid out first
    _set_travel(sim, 0.0)
    t._flow(sim)
    assert t.volume == pytest.approx(p.ml_per_m * 0.004)  # no more than the stroke: pumping does not help
    _place_tip(sim, [source[0], source[1] - 0.15, 0.2])  # in the air: a release draws nothing...
    _set_travel(sim, 0.0005)
    t._flow(sim)  # ...and a squeeze spills
    assert t.spilled == pytest.approx(p.ml_per_m * 0.001) and t.volume == pytest.approx(p.ml_per_m * 0.003)
    _place_tip(sim, [beaker[0], beaker[1], 0.06])
    _set_travel(sim, 0.003)
    t._flow(sim)
    assert t.dispensed == pytest.approx(p.ml_per_m * 0.003) and t.volume == pytest.approx(0.0, abs=1e-12)


def test_the_rubric_credits_aspiration_and_dispensing_and_fails_on_flooding_spilling_or_a_short_dose(sim):
    sim.reset(2)
    t, p = sim.task, sim.task.p
    t.volume = 0.9 * p.dose
    assert t.evaluate(sim).credit == 0.0  # not a dose
    t.volume = p.dose + 0.05
    _set_travel(sim, 0.001)
    t._travel = t.travel(sim)
    assert t.evaluate(sim).credit == 0.0  # a dose, but the bulb is still squeezed: the fill is not over
    _set_travel(sim, 0.0)
    t._travel = 0.0
    status = t.evaluate(sim)
    assert status.credit == pytest.approx(0.3) and status.rubric["aspirated"]
    t.dispensed = p.dose
    status = t.evaluate(sim)
    assert status.credit == pytest.approx(0.7) and status.success  # no grasp credit: never lifted
    sim.reset(2)
    t.volume = p.capacity + 0.01
    status = t.evaluate(sim)
    assert status.failure and "into the bulb" in status.failure and not status.rubric["aspirated"]
    sim.reset(2)
    t.spilled = p.spill_limit + 0.01
    assert "spilled" in t.evaluate(sim).failure
    sim.reset(2)
    t.dispensed, t.volume = 0.5 * p.dose, 0.0
    assert "short dose" in t.evaluate(sim).failure


def test_the_stiffness_is_hidden_and_drawn_apart_from_what_the_cameras_see(sim):
    sim.reset(3)
    t = sim.task
    seen = (sim.model.body_pos[[t.holder, t.source, t.beaker]].copy(), t.level, sim.model.body_mass[t.body])
    k = t.hidden["bulb_stiffness"]
    sim.reset(3, {"hidden_seed": 11})
    assert np.array_equal(sim.model.body_pos[[t.holder, t.source, t.beaker]], seen[0])
    assert (t.level, sim.model.body_mass[t.body]) == seen[1:]
    assert t.hidden["bulb_stiffness"] != k
    lo, hi = t.p.bulb_stiffness
    for seed in range(5):
        sim.reset(seed)
        assert lo <= t.hidden["bulb_stiffness"] <= hi
        assert sim.model.jnt_stiffness[t.cheek_joints[0]] == pytest.approx(t.hidden["bulb_stiffness"])
    with sim.blindfold(), pytest.raises(BlindfoldError):
        sim.task.hidden


def test_setting_params_are_checked():
    with pytest.raises(ValueError, match="bulb_stiffness"):
        TactileHandSim("LiquidTransfer", setting_params={"bulb_stiffness": (5.0, 100.0)})
    with pytest.raises(ValueError, match="unknown setting_params"):
        TactileHandSim("LiquidTransfer", setting_params={"bulb_colour": 1.0})


def test_the_full_expert_feels_the_stiffness_and_transfers_a_dose_held_by_the_pads():
    squeezes = {}
    for k in (SOFT, STIFF):
        s = TactileHandSim("LiquidTransfer", setting_params={"bulb_stiffness": k})
        s.reset(4)
        t = s.task
        shares, thumb = [], []
        while s.termination is None:
            s.step(s.expert_action())
            if t.grasped(s) and t.phase == "to_source":
                hand = s.contact_force(t.hand_geom, t.drop_geom)
                shares.append(s.contact_force(t.pad_geom, t.drop_geom) / max(hand, 1e-9))
                thumb.append(s.pad_forces()[0, 2])
            if t.phase == "dip":
                squeezes.setdefault(k, t._squeezed_at)
        assert s.termination == "success" and s.status.credit == pytest.approx(1.0)
        assert t.spilled < 0.02 and s.time < 40.0
        assert np.mean(shares) > 0.9 and np.mean(thumb) > 1.0  # the pads carry the hold, the thumb opposed
    # The squeeze it felt its way to lies past the give by about the stiffness times a fill's travel
    # (the pinch's friction on the leaning faces stiffens the bulb a little).
    give, x = t.p.bulb_give, 0.5 * 0.54 / t.p.ml_per_m
    for k, squeeze in squeezes.items():
        assert give + 0.7 * k * x < squeeze < give + 1.5 * k * x
    assert squeezes[STIFF] - squeezes[SOFT] > 0.7 * (STIFF - SOFT) * x


def test_overshooting_floods_the_bulb_and_undershooting_spoils_the_dose():
    """The force-blind expert at a squeeze that suits a middling bulb: too hard for a soft one,
    too light for a stiff one."""
    soft = TactileHandSim("LiquidTransfer", setting_params={"bulb_stiffness": SOFT})
    soft.reset(5)
    _run(soft, blind=8.0)
    assert soft.termination == "failure" and "into the bulb" in soft.reason
    assert soft.status.credit == pytest.approx(0.3)
    stiff = TactileHandSim("LiquidTransfer", setting_params={"bulb_stiffness": STIFF})
    stiff.reset(5)
    _run(stiff, blind=5.0)
    assert stiff.termination == "failure" and "short dose" in stiff.reason
    assert stiff.status.credit == pytest.approx(0.3)


def test_the_full_expert_reads_touch_and_the_blind_one_does_not(sim):
    sim.reset(6)
    for _ in range(5):
        sim.step(sim.expert_action(6.0))  # the force-blind expert runs blindfolded
    with sim.blindfold(), pytest.raises(BlindfoldError):
        sim.task.expert(sim)  # the full one reads the pads


def test_the_vision_probe_sees_no_stiffness():
    assert vision_probe("LiquidTransfer", "standard", 0, image_size=48) == (0, 0)


def test_lighting_moves_lights_and_shade_and_casts_shadows_while_standard_stays_put():
    lit = TactileHandSim("LiquidTransfer", setting="lighting")
    lit.reset(0)
    t, m = lit.task, lit.model
    assert m.vis.quality.shadowsize == 512 and m.light_castshadow[m.light("pattern_lamp").id]
    before = (m.light_diffuse[t.lamps].copy(), lit.data.mocap_pos[t.shade].copy())
    for _ in range(50):
        lit.step(lit.proprio)
    assert np.abs(m.light_diffuse[t.lamps] - before[0]).max() > 0.02
    assert np.linalg.norm(lit.data.mocap_pos[t.shade] - before[1]) > 0.01
    std = TactileHandSim("LiquidTransfer")
    std.reset(0)
    ms = std.model
    assert ms.vis.quality.shadowsize == 0 and not ms.light_castshadow.any() and ms.nmocap == 0
    before = ms.light_diffuse[std.task.lamps].copy()
    for _ in range(50):
        std.step(std.proprio)
    assert np.array_equal(ms.light_diffuse[std.task.lamps], before)


def test_dynamic_lights_change_the_images_of_a_still_scene():
    def change(setting):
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

    assert change("lighting") > 5.0 * max(change("standard"), 0.2)


def test_lighting_is_only_a_liquid_transfer_setting():
    with pytest.raises(ValueError, match="valid settings"):
        TactileHandSim("ButtonPress", setting="lighting")
