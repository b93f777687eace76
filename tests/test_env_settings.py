"""Settings as data, hidden properties, the blindfold, failures and unstable endings: the env
contract every task shares, on a small task built for the purpose."""
import gymnasium as gym
import mujoco
import numpy as np
import pytest

from retouch_rl.envs import make_env
from retouch_rl.envs.gym_env import TactileHandEnv
from retouch_rl.envs.params import Param
from retouch_rl.envs.robot import HOME
from retouch_rl.envs.sim import TactileHandSim
from retouch_rl.envs.spec_utils import WORLD_CONAFFINITY, WORLD_CONTYPE, set_contact
from retouch_rl.envs.task import BlindfoldError, BlindSweep, Task


class Weights(Task):
    """A box of hidden mass on the table; it 'breaks' when pressed harder than ``limit``."""

    name = "ButtonPress"  # any valid name: used directly, never registered
    settings = ("standard", "heavy")
    params = {
        "standard": {"mass": Param((0.1, 0.3), "box mass range, kg", minimum=0.0),
                     "limit": Param(5.0, "breaking force, N", minimum=0.0)},
        "heavy": {"mass": Param((1.0, 2.0), "box mass range, kg", train=(1.0, 2.0), test=(2.0, 4.0))},
    }
    blind = BlindSweep("depth", "m", tuple(np.linspace(0.0, 0.01, 8)))

    def build(self, spec, cfg):
        body = spec.worldbody.add_body(name="box", pos=[0.55, 0.0, 0.02])
        body.add_freejoint(name="box")
        g = body.add_geom(name="box", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.02] * 3, mass=0.2)
        set_contact(g, cfg, contype=WORLD_CONTYPE, conaffinity=WORLD_CONAFFINITY | 2 | 4)

    def bind(self, sim):
        self.body, self.geom = sim.body_id("box"), sim.geom_id("box")
        self.qadr = int(sim.model.jnt_qposadr[sim.joint_id("box")])

    def reset(self, sim, rng):
        super().reset(sim, rng)
        sim.data.qpos[self.qadr: self.qadr + 3] = [rng.uniform(0.5, 0.6), rng.uniform(-0.1, 0.1), 0.02]
        lo, hi = self.p.mass
        self.set_hidden(mass=self.hidden_rng.uniform(lo, hi))
        sim.model.body_mass[self.body] = self.hidden["mass"]

    def evaluate(self, sim):
        broke = sim.contact_force(self.geom) > 100 * self.p.limit  # the table's support never breaks it
        return self.award(0.0, failure="the box broke" if broke else None)

    def expert(self, sim, blind=None):
        if blind is None:
            sim.pad_forces()  # the full expert reads touch
            _ = self.hidden["mass"]
        return HOME


def test_setting_params_reach_the_task_from_every_constructor():
    sim = TactileHandSim(Weights(), setting_params={"limit": 9.0})
    assert sim.task.p.limit == 9.0 and sim.task.p.mass == (0.1, 0.3)
    heavy = TactileHandSim(Weights("heavy"))
    assert heavy.task.p.mass == (1.0, 2.0) and heavy.task.p.limit == 5.0  # the standard params hold too
    env = make_env("ButtonPress", render=False, setting_params=None)
    assert env.envs[0].sim.task.setting == "standard"
    genv = gym.make("retouch_rl/ButtonPress-v0", render=False, setting="dead_finger",
                    setting_params={"fault_finger": 3})
    assert genv.unwrapped.sim.task.p.fault_finger == 3


def test_reset_options_change_the_params_for_that_episode_only():
    sim = TactileHandSim(Weights())
    sim.reset(0, {"setting_params": {"mass": (1.0, 1.0)}})
    assert sim.task.hidden["mass"] == 1.0
    sim.reset(0)
    assert 0.1 <= sim.task.hidden["mass"] <= 0.3
    env = TactileHandEnv(Weights(), render=False)
    env.reset(seed=0, options={"setting_params": {"mass": (2.0, 2.0)}})
    assert env.sim.model.body_mass[env.sim.task.body] == 2.0


@pytest.mark.parametrize("given, match", [
    ({"masss": 1.0}, r"unknown setting_params \['masss'\]; valid: \['limit', 'mass'\]"),
    ({"limit": "hard"}, r"setting_params.limit: expected a number"),
    ({"mass": (0.3, 0.1)}, r"setting_params.mass: range low 0.3 > high 0.1"),
    ({"mass": (-1.0, 0.1)}, r"setting_params.mass: expected finite values >= 0.0"),
    ({"limit": float("nan")}, r"setting_params.limit: expected finite values"),
])
def test_bad_setting_params_name_the_field(given, match):
    with pytest.raises(ValueError, match=match):
        TactileHandSim(Weights(), setting_params=given)


def test_a_hidden_seed_changes_the_hidden_properties_alone():
    a, b = TactileHandSim(Weights()), TactileHandSim(Weights())
    a.reset(5)
    b.reset(5, {"hidden_seed": 123})
    # The visible scene is the same (the settle on the table differs by micrometres with the mass).
    assert np.allclose(a.data.qpos, b.data.qpos, atol=1e-5)
    assert a.task.hidden["mass"] != b.task.hidden["mass"]
    c = TactileHandSim(Weights())
    c.reset(5)
    assert c.task.hidden == a.task.hidden  # and the seed alone reproduces both


def test_the_blindfold_refuses_touch_forces_and_hidden_properties():
    sim = TactileHandSim(Weights())
    sim.reset(0)
    sim.expert_action()  # the full expert may read them
    with sim.blindfold():
        for read in (sim.pad_forces, sim.pad_slip, lambda: sim.contact_force(sim.task.geom),
                     lambda: sim.task.hidden):
            with pytest.raises(BlindfoldError):
                read()
    sim.expert_action(blind=0.005)  # the blind expert reads none of them
    assert sim.task.hidden  # and the blindfold is off again


def test_a_task_failure_ends_the_episode_with_its_reason():
    env = TactileHandEnv(Weights(), render=False, setting_params={"limit": 0.0})
    env.reset(seed=0)
    _, _, terminated, truncated, info = env.step(HOME.astype(np.float32))
    assert terminated and not truncated
    assert info["termination"] == "failure" and info["reason"] == "the box broke"


def test_an_unstable_end_keeps_the_last_finite_state_and_says_why():
    env = TactileHandEnv(Weights(), render=False)
    obs0, _ = env.reset(seed=0)
    for _ in range(3):
        obs_before, *_ = env.step(HOME.astype(np.float32))
    qpos_before = env.sim.data.qpos.copy()
    env.sim.data.qvel[env.sim.dof_adr[1]] = 1e12  # the next step diverges
    obs, reward, terminated, _, info = env.step(HOME.astype(np.float32))
    assert terminated and info["termination"] == "unstable" and info["reason"]
    assert all(np.isfinite(v).all() for k, v in obs.items() if k not in ("instruction", "task_id"))
    assert np.array_equal(obs["proprio"], obs_before["proprio"])  # the last finite state, not the reset pose
    assert np.array_equal(env.sim.data.qpos, qpos_before)
    assert np.isfinite(env.sim.data.qpos).all()
