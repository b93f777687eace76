"""gymnasium's and TorchRL's env checkers pass on every implemented task."""
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from torchrl.envs.utils import check_env_specs

import retouch_rl.envs as envs
from retouch_rl.envs.gym_env import TactileHandEnv
from retouch_rl.schema import VIEWS, Keys


@pytest.mark.parametrize("task", envs.registered_tasks())
def test_gymnasium_check_env_passes(task):
    env = TactileHandEnv(task, render=True, image_size=32)
    check_env(env, skip_render_check=True)
    env.close()


@pytest.mark.parametrize("task", envs.registered_tasks())
def test_torchrl_check_env_specs_passes(task):
    env = envs.make_env(task, render=True, image_size=32, expert_labels=True)
    check_env_specs(env)
    td = env.reset()
    assert td[Keys.TACTILE_WINDOW].shape == (10, 5, 120, 3)
    assert td[Keys.PROPRIO].shape == (18,)
    assert all(td[Keys.IMAGES, v].shape == (32, 32, 3) and td[Keys.IMAGES, v].dtype == torch.uint8 for v in VIEWS)
    assert td[Keys.INSTRUCTION] == env.instruction
    assert td[Keys.TASK_ID].item() == envs.TASKS.index(task)
    env.close()


def test_batched_env_resets_partially_and_runs_the_expert():
    env = envs.make_env("ButtonPress", num_envs=2, render=False, seed=3, expert_labels=True)
    check_env_specs(env)
    td = env.rollout(150, envs.expert_policy(), break_when_any_done=False)
    assert td.batch_size == (2, 150)
    assert td["next", Keys.SCORE].amax(-1).tolist() == [1.0, 1.0]  # done envs were reset and went on
    assert td["next", "done"].sum() >= 2


def test_env_seed_fixes_the_episodes():
    a = envs.make_env("ButtonPress", render=False, seed=5, expert_labels=True)
    b = envs.make_env("ButtonPress", render=False, seed=5, expert_labels=True)
    ra, rb = (e.rollout(5, envs.expert_policy()) for e in (a, b))
    assert torch.equal(ra["next", Keys.PROPRIO], rb["next", Keys.PROPRIO])
    c = envs.make_env("ButtonPress", render=False, seed=6, expert_labels=True)
    assert not torch.equal(c.rollout(5, envs.expert_policy())[Keys.EXPERT_ACTION], ra[Keys.EXPERT_ACTION])


def test_rendering_falls_back_to_the_other_backend(tmp_path):
    """With MUJOCO_GL naming a backend that cannot start here, the renderer still produces images."""
    import subprocess
    import sys
    import textwrap

    code = textwrap.dedent(
        """
        import numpy as np
        from retouch_rl.envs.render import MultiViewRenderer
        from retouch_rl.envs.sim import TactileHandSim
        sim = TactileHandSim("ButtonPress")
        sim.reset(0)
        r = MultiViewRenderer(sim.model, 32)
        img = r.render(sim.data)["front"]
        assert img.shape == (32, 32, 3) and img.std() > 1.0
        print("backend", r.backend)
        """
    )
    env = {"MUJOCO_GL": "osmesa", "PYOPENGL_PLATFORM": "osmesa", "PATH": "/usr/bin:/bin"}
    import os

    env["PYTHONPATH"] = os.pathsep.join(sys.path)
    res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "backend" in res.stdout
