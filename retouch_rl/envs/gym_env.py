"""Gymnasium env of one task: ``gymnasium.make("retouch_rl/<Task>-v0", setting=..., render=...)``.

Observation (a Dict): ``tactile`` (5, 120, 3) N, ``tactile_window`` (10, 5, 120, 3), ``proprio``
(18,) rad, ``task_id`` () (the task's position in ``task_names``; default ``TASKS``, a task of your
own appended), ``instruction`` (text), and ``images`` -> ``wrist``/``front``/``side``
(H, W, 3) uint8 when ``render=True``. Action: (18,) absolute joint targets, clipped to the joint
ranges. Reward: the rubric credit gained this step, so an episode's return is its score.
``info``: ``score`` (credit so far), ``success``, ``rubric`` items, ``termination`` (None while
running; at the end "success", "failure", "timeout", "unstable", "protective_stop" or
"workspace") and, at the end, ``final_score`` and ``reason`` (why it ended, in words).

Settings are data: ``setting_params={...}`` at construction, or per episode
``reset(options={"setting_params": {...}})``; ``hidden_seed`` in the options draws the task's
hidden properties from their own seed. After an ``unstable`` end the observation is the last
finite state.
"""
from __future__ import annotations

import string
from collections.abc import Sequence

import gymnasium as gym
import numpy as np

from retouch_rl.envs.config import SimConfig
from retouch_rl.envs.render import MultiViewRenderer
from retouch_rl.envs.sim import TactileHandSim
from retouch_rl.envs.task import default_task_names, task_id
from retouch_rl.schema import HISTORY, STATE_DIM, TACTILE_FRAME, VIEWS

MAX_FORCE = 1e4  # N; bound of the tactile observation space (the protective stop is far below)


class TactileHandEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}

    def __init__(
        self,
        task: str,
        setting: str = "standard",
        render: bool = True,
        image_size: int = 96,
        cfg: SimConfig | None = None,
        render_mode: str | None = None,
        setting_params: dict | None = None,
        task_names: Sequence[str] | None = None,
    ):
        cfg = (cfg or SimConfig()).with_(image_size=image_size)
        self.sim = TactileHandSim(task, setting, cfg, setting_params)
        self.task_name = self.sim.task.name
        self.render_images = bool(render)
        self.render_mode = render_mode
        self._renderer: MultiViewRenderer | None = None
        self.instruction = self.sim.task.instruction
        # A policy numbers tasks as its training data did: pass its list to give it its own ids.
        self.task_names = tuple(task_names) if task_names is not None else default_task_names(self.task_name)
        self.task_id = task_id(self.task_name, self.task_names)
        self.control_dt = cfg.control_dt
        lo, hi = self.sim.low.astype(np.float32), self.sim.high.astype(np.float32)
        self.action_space = gym.spaces.Box(lo, hi, (STATE_DIM,), np.float32)
        spaces = {
            "tactile": gym.spaces.Box(-MAX_FORCE, MAX_FORCE, TACTILE_FRAME, np.float32),
            "tactile_window": gym.spaces.Box(-MAX_FORCE, MAX_FORCE, (HISTORY, *TACTILE_FRAME), np.float32),
            "proprio": gym.spaces.Box(lo - np.pi, hi + np.pi, (STATE_DIM,), np.float32),
            "task_id": gym.spaces.Discrete(len(self.task_names)),
            "instruction": gym.spaces.Text(max_length=256, charset=string.printable),
        }
        if self.render_images:
            size = cfg.image_size
            img = gym.spaces.Box(0, 255, (size, size, 3), np.uint8)
            spaces["images"] = gym.spaces.Dict({v: img for v in VIEWS})
        self.observation_space = gym.spaces.Dict(spaces)

    # ---- gymnasium API -------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is None:  # continue the env's own seeded stream
            seed = int(self.np_random.integers(2**31 - 1))
        self.sim.reset(seed, options)
        return self._obs(), self._info()

    def step(self, action):
        before = self.sim.status.credit
        self.sim.step(action)
        reward = float(self.sim.status.credit - before)
        term = self.sim.termination
        terminated = term is not None and term != "timeout"
        truncated = term == "timeout"
        return self._obs(), reward, terminated, truncated, self._info()

    def render(self):
        return self.images()["front"]

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # ---- helpers -------------------------------------------------------------------------------
    def images(self) -> dict[str, np.ndarray]:
        if self._renderer is None:
            self._renderer = MultiViewRenderer(self.sim.model, self.sim.cfg.image_size)
        return self._renderer.render(self.sim.data)

    def expert_action(self, blind: float | None = None) -> np.ndarray:
        return self.sim.expert_action(blind)

    def _obs(self) -> dict:
        obs = {
            "tactile": self.sim.tactile,
            "tactile_window": self.sim.tactile_window,
            "proprio": self.sim.proprio,
            "task_id": self.task_id,
            "instruction": self.instruction,
        }
        if self.render_images:
            obs["images"] = self.images()
        return obs

    def _info(self) -> dict:
        s = self.sim.status
        info = {"score": float(s.credit), "success": bool(s.success), "rubric": dict(s.rubric),
                "termination": self.sim.termination}
        if self.sim.termination is not None:
            info["final_score"] = float(s.credit)
            info["reason"] = self.sim.reason
        return info
