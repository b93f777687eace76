"""Cabinet Retrieval: the rubric, the catch and the spill, what the cameras cannot see, and the
expert that feels the drawer give and finds the beaker by touch."""
import mujoco
import numpy as np
import pytest

from retouch_rl.envs.expert_utils import hand_side
from retouch_rl.envs.render import MultiViewRenderer
from retouch_rl.envs.sim import TactileHandSim
from retouch_rl.envs.tasks.cabinet_retrieval import BEAKER_HALF, FLOOR_Z, OPENED, TRAVEL, CabinetRetrieval


@pytest.fixture(scope="module")
def sim():
    return TactileHandSim("CabinetRetrieval")


def _run_expert(sim, blind=None, until=lambda s: False, max_steps=None):
    while sim.termination is None and not until(sim) and (max_steps is None or sim.steps < max_steps):
        sim.step(sim.expert_action(blind))


def _set_drawer(sim, opening):
    sim.data.qpos[sim.task.dq_adr] = opening
    mujoco.mj_forward(sim.model, sim.data)


def _put_beaker(sim, xy, z=BEAKER_HALF, quat=(1, 0, 0, 0)):
    adr = sim.task.qadr
    sim.data.qpos[adr: adr + 7] = [*xy, z, *quat]
    sim.data.qvel[:] = 0.0
    mujoco.mj_forward(sim.model, sim.data)


def _open_with_beaker_at(sim, seed, depth):
    """Reset, then the drawer open (its catch let go) with the beaker ``depth`` behind its front."""
    sim.reset(seed)
    sim.task._catch(sim, False)
    _set_drawer(sim, TRAVEL - 0.005)
    front = sim.task.front(sim)
    _put_beaker(sim, [front[0], front[1] + depth], z=FLOOR_Z + BEAKER_HALF)


# ---- rubric ------------------------------------------------------------------------------------
def test_a_closed_drawer_scores_zero(sim):
    sim.reset(0)
    for _ in range(10):
        sim.step(sim.proprio)
    assert sim.status.credit == 0.0 and not sim.status.success


def test_an_open_drawer_scores_half_and_keeps_it_when_pushed_shut(sim):
    sim.reset(1)
    sim.task._catch(sim, False)
    _set_drawer(sim, 0.5 * TRAVEL)
    assert sim.task.evaluate(sim).credit == 0.0  # half way is not open
    _set_drawer(sim, OPENED * TRAVEL + 0.01)
    assert sim.task.evaluate(sim).credit == 0.5
    _set_drawer(sim, 0.0)
    status = sim.task.evaluate(sim)
    assert status.credit == 0.5 and status.rubric == {"opened": True, "placed": False}


def test_a_released_beaker_on_the_mat_scores_one(sim):
    sim.reset(2)
    sim.task._catch(sim, False)
    _set_drawer(sim, TRAVEL)
    mat = sim.data.xpos[sim.task.mat][:2].copy()
    _put_beaker(sim, mat + [0.08, 0.0])  # on the table but off the mat
    for _ in range(5):
        sim.step(sim.proprio)
    assert sim.status.credit == 0.5 and not sim.status.success
    _put_beaker(sim, mat + [0.01, 0.0])
    sim.step(sim.proprio)
    assert sim.status.credit == 1.0 and sim.termination == "success"


def test_a_beaker_the_drawer_tipped_spills_and_loses_the_opening(sim):
    """Tipped past the spill tilt before the hand ever touched it: the drawer's lurch spilled it."""
    sim.reset(3)
    sim.task._catch(sim, False)
    _set_drawer(sim, TRAVEL)
    front = sim.task.front(sim)
    tilt = 0.5 * (sim.task.p.spill_tilt + 0.1)
    _put_beaker(sim, [front[0], front[1] + 0.1], z=FLOOR_Z + BEAKER_HALF, quat=(np.cos(tilt), np.sin(tilt), 0, 0))
    sim.step(sim.proprio)
    assert sim.termination == "failure" and "spilled" in sim.reason
    assert sim.status.credit == 0.0 and not sim.status.rubric["opened"]


# ---- the hidden properties and what the cameras show -------------------------------------------
def test_the_beaker_in_the_black_drawer_shows_to_no_camera_open_or_shut(sim):
    sim.reset(3)
    renderer = MultiViewRenderer(sim.model, 64)
    try:
        for opening in (0.0, TRAVEL):
            _set_drawer(sim, opening)
            front = sim.task.front(sim)
            views = []
            for depth in (0.08, 0.14):
                _put_beaker(sim, [front[0], front[1] + depth], z=FLOOR_Z + BEAKER_HALF)
                views.append(renderer.render(sim.data))
            _put_beaker(sim, [front[0], front[1] + 0.1], z=-5.0)  # out of the scene, under the floor
            views.append(renderer.render(sim.data))
            for v in views[0]:
                assert all(np.array_equal(views[0][v], other[v]) for other in views[1:])
        mat = sim.data.xpos[sim.task.mat][:2].copy()
        _put_beaker(sim, mat)
        on_table = renderer.render(sim.data)
        assert any(not np.array_equal(on_table[v], views[-1][v]) for v in on_table)  # out of it, it shows
    finally:
        renderer.close()


def test_hidden_properties_come_from_the_hidden_seed_alone(sim):
    sim.reset(4)
    a, cabinet_a = dict(sim.task.hidden), sim.data.xpos[sim.task.cabinet].copy()
    sim.reset(4, {"hidden_seed": 11})
    b, cabinet_b = dict(sim.task.hidden), sim.data.xpos[sim.task.cabinet].copy()
    assert np.array_equal(cabinet_a, cabinet_b)  # what a camera sees is the same
    assert all(a[k] != b[k] for k in a)
    p = sim.task.p
    for h in (a, b):
        assert p.stiction[0] <= h["stiction"] <= p.stiction[1] and p.sliding[0] <= h["sliding"] <= p.sliding[1]
        assert p.beaker_depth[0] <= h["beaker_depth"] <= p.beaker_depth[1]


def test_setting_params_are_validated():
    with pytest.raises(ValueError, match="stiction"):
        CabinetRetrieval(setting_params={"stiction": (-1.0, 5.0)})
    with pytest.raises(ValueError, match="beaker_depth"):
        CabinetRetrieval(setting_params={"beaker_depth": (0.02, 0.1)})  # the pinch does not fit


def test_reset_and_steps_are_deterministic_by_seed(sim):
    runs = []
    for _ in range(2):
        sim.reset(4)
        _run_expert(sim, max_steps=40)
        runs.append((sim.data.qpos.copy(), sim.tactile.copy()))
    assert np.array_equal(runs[0][0], runs[1][0]) and np.array_equal(runs[0][1], runs[1][1])


# ---- the drawer's physics ----------------------------------------------------------------------
def test_the_catch_holds_below_the_breakaway_force_and_lets_go_above_it(sim):
    sim.reset(5, {"setting_params": {"stiction": 15.0, "sliding": 3.0}})
    _put_beaker(sim, sim.data.xpos[sim.task.mat][:2] + [0.1, 0.0])  # out of the drawer: it cannot spill
    dof = sim.task.dof
    sim.data.qfrc_applied[dof] = 12.0  # pulling it open, below the breakaway
    for _ in range(50):
        sim.step(sim.proprio)
    assert sim.task.opening(sim) < 0.001
    sim.data.qfrc_applied[dof] = 18.0
    for _ in range(5):
        sim.step(sim.proprio)
    assert sim.task.opening(sim) > 0.01  # it broke free
    sim.data.qfrc_applied[dof] = 2.0  # below the sliding friction: it stops
    for _ in range(50):
        sim.step(sim.proprio)
    stopped = sim.task.opening(sim)
    for _ in range(10):
        sim.step(sim.proprio)
    assert abs(sim.task.opening(sim) - stopped) < 1e-4
    sim.data.qfrc_applied[dof] = 0.0


# ---- the window: a fixed pull fails both ways, the expert's felt pull opens it -----------------
def test_a_fixed_pull_below_the_breakaway_never_opens_the_drawer(sim):
    sim.reset(0)  # stiction 22.9 N
    _run_expert(sim, blind=12.0, max_steps=400)
    assert sim.termination is None and sim.task.opening(sim) < 0.002


def test_a_fixed_pull_that_breaks_the_drawer_free_slams_it_and_spills_the_beaker(sim):
    sim.reset(3)  # stiction 10.2 N
    _run_expert(sim, blind=12.0, max_steps=600)
    assert sim.termination == "failure" and "lurched" in sim.reason and sim.status.credit == 0.0


def test_the_expert_pulls_up_to_the_hidden_breakaway_then_eases_off(sim):
    """The hidden stiction sets the peak pull the pads feel; after the give the drawer glides."""
    peaks = {}
    for stiction in (10.0, 25.0):
        sim.reset(6, {"setting_params": {"stiction": stiction}})
        peak, fastest, tilt = 0.0, 0.0, 0.0
        while sim.task.opening(sim) < OPENED * TRAVEL and sim.termination is None:
            sim.step(sim.expert_action())
            if sim.task.handle_held(sim):
                if sim.task.opening(sim) < 0.002:
                    peak = max(peak, sim.task.pull_felt(sim))
                fastest = max(fastest, float(sim.data.qvel[sim.task.dof]))
                tilt = max(tilt, sim.task.tilt(sim))
        peaks[stiction] = peak
        assert sim.termination is None and fastest < 0.4 and tilt < sim.task.p.spill_tilt
    assert peaks[10.0] == pytest.approx(10.0, abs=4.0) and peaks[25.0] == pytest.approx(25.0, abs=4.0)


# ---- the beaker: found by touch ----------------------------------------------------------------
def test_the_pads_find_a_beaker_that_the_blind_grasp_at_its_mean_place_misses(sim):
    """The blind expert takes the beaker where it stands on average (mid-range depth): one that
    stands away from there is missed; the full expert sweeps its pads until they touch it."""
    for depth in (0.085, 0.135):
        _open_with_beaker_at(sim, 7, depth)
        _run_expert(sim, max_steps=1500)
        assert sim.termination == "success"
        _open_with_beaker_at(sim, 7, depth)
        _run_expert(sim, blind=15.0, max_steps=700)
        assert sim.termination != "success" and not sim.task.on_mat(sim)
    _open_with_beaker_at(sim, 7, float(np.mean(sim.task.p.beaker_depth)))
    _run_expert(sim, blind=15.0, max_steps=1500)
    assert sim.termination == "success"  # at its mean place, the blind grasp works


def test_the_expert_opens_the_drawer_and_places_the_beaker_on_the_pads(sim):
    sim.reset(5)
    t = sim.task
    handle, beaker, thumb = [], [], []
    while sim.termination is None:
        sim.step(sim.expert_action())
        total = sim.contact_force(t.hand_geom, t.handle_geom)
        if t.handle_held(sim) and total > 1.0:
            handle.append(sim.contact_force(t.pad_geom, t.handle_geom) / total)
        total = sim.contact_force(t.hand_geom, t.beaker_geom)
        if t.holding(sim, None) and total > 1.0:
            beaker.append(sim.contact_force(t.pad_geom, t.beaker_geom) / total)
            thumb.append(sim.contact_force(t.pad_geom[0], t.beaker_geom) / total)
    assert sim.termination == "success" and sim.status.credit == 1.0
    assert sim.time < 30.0
    assert np.mean(handle) > 0.9  # the hook pulls on the fingertip pads, not the palm
    assert np.mean(beaker) > 0.7 and np.mean(thumb) > 0.3  # a pinch: pads and thumb pad


def test_the_expert_reopens_a_drawer_pushed_shut(sim):
    """Closed loop: the drawer is slammed shut (the beaker rides in with it, the catch holds it
    again) while the hand is on its way to the beaker."""
    sim.reset(6)
    _run_expert(sim, until=lambda s: s.status.rubric.get("opened") and not s.task.handle_held(s))
    _run_expert(sim, max_steps=sim.steps + 20)
    adr = sim.task.qadr
    opening = sim.task.opening(sim)
    sim.data.qpos[sim.task.dq_adr] = 0.0
    sim.data.qpos[adr + 1] += opening
    sim.data.qvel[:] = 0.0
    mujoco.mj_forward(sim.model, sim.data)
    sim.step(sim.proprio)
    assert sim.data.eq_active[sim.task.catch] == 1  # caught again
    _run_expert(sim)
    assert sim.termination == "success" and sim.status.credit == 1.0


def test_the_expert_leaves_a_start_above_the_cabinet_without_hitting_it(sim):
    """Closed loop from a state it never plans for: the hand just above the cabinet's top."""
    sim.reset(4)
    top = sim.data.xpos[sim.task.cabinet] + [0.0, 0.09, 0.0]
    q = sim.ik.solve(sim.proprio, sim.grasp_site, np.array([top[0], top[1], 0.24]), hand_side())
    sim.set_robot_qpos(q)
    m, d, cabinet = sim.model, sim.data, sim.task.cabinet
    robot = m.body_rootid[m.geom_bodyid] == m.body("arm_base").id  # (ngeom,) robot geoms
    hits = 0
    while sim.termination is None:
        sim.step(sim.expert_action())
        g1, g2 = d.contact.geom1[: d.ncon], d.contact.geom2[: d.ncon]
        on_cabinet = (m.geom_bodyid[g1] == cabinet) | (m.geom_bodyid[g2] == cabinet)
        hits += int((on_cabinet & (robot[g1] | robot[g2])).sum())
    assert sim.termination == "success" and sim.status.credit == 1.0
    assert hits == 0  # it rose clear of the carcass before moving on
