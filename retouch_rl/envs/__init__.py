"""MuJoCo tactile-hand environments: the seven ReTouch tasks as gymnasium and TorchRL envs.

``make_env(task, setting, num_envs, render, image_size, seed, expert_labels)`` builds a TorchRL
env; ``gymnasium.make("retouch_rl/<Task>-v0")`` a gymnasium one. ``TASKS`` lists the seven paper
tasks (the default task-id order), ``registered_tasks()`` every registered task, ``SETTINGS[task]``
the valid settings of each. A task of your own is a ``Task`` subclass in any file, registered with
``register_task`` (see ``docs/envs.md``).
"""
from retouch_rl.envs.config import CONTROL_DT, SimConfig  # noqa: E402
from retouch_rl.envs.gl_backend import BACKEND as GL_BACKEND  # noqa: F401  first: before anything imports mujoco
from retouch_rl.envs.task import (  # noqa: E402
    SETTINGS,
    TASKS,
    Task,
    TaskStatus,
    _register_gym_id,
    load_task_modules,
    register_task,
    registered_tasks,
)
from retouch_rl.envs.torchrl_env import TactileHandTorchEnv, expert_policy, make_env  # noqa: E402

# The built-ins' ids exist at import; a task of your own gets its id when it registers.
for _name in TASKS:
    _register_gym_id(_name)

__all__ = [
    "CONTROL_DT",
    "SETTINGS",
    "TASKS",
    "SimConfig",
    "TactileHandTorchEnv",
    "Task",
    "TaskStatus",
    "expert_policy",
    "load_task_modules",
    "make_env",
    "register_task",
    "registered_tasks",
]
