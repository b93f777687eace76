"""MuJoCo tactile-hand environments: the seven ReTouch tasks as gymnasium and TorchRL envs.

``make_env(task, setting, num_envs, render, image_size, seed, expert_labels)`` builds a TorchRL
env; ``gymnasium.make("retouch_rl/<Task>-v0")`` a gymnasium one. ``TASKS`` lists the seven task
names (task-id order), ``SETTINGS[task]`` the valid settings of each implemented task. Adding a
task is one file under ``retouch_rl/envs/tasks/`` (see ``docs/envs.md``).
"""
from retouch_rl.envs.gl_backend import BACKEND as GL_BACKEND  # first: before anything imports mujoco

import gymnasium as _gym  # noqa: E402

from retouch_rl.envs.config import CONTROL_DT, SimConfig  # noqa: E402
from retouch_rl.envs.task import SETTINGS, TASKS, Task, TaskStatus, register_task, registered_tasks  # noqa: E402
from retouch_rl.envs.torchrl_env import TactileHandTorchEnv, expert_policy, make_env  # noqa: E402

for _name in TASKS:
    if f"retouch_rl/{_name}-v0" not in _gym.registry:
        _gym.register(
            id=f"retouch_rl/{_name}-v0",
            entry_point="retouch_rl.envs.gym_env:TactileHandEnv",
            kwargs={"task": _name},
            max_episode_steps=None,  # the env truncates at the task's own timeout
            disable_env_checker=True,
        )

__all__ = [
    "CONTROL_DT",
    "SETTINGS",
    "TASKS",
    "SimConfig",
    "TactileHandTorchEnv",
    "Task",
    "TaskStatus",
    "expert_policy",
    "make_env",
    "register_task",
    "registered_tasks",
]
