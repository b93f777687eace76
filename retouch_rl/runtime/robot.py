"""The robot interface the runtime drives, and a simulated robot that implements it.

A robot is anything with ``control_dt`` (seconds), ``read_observation()`` (the newest observation
as an unbatched TensorDict with the schema's keys: ``proprio``, ``tactile_window``, ``images``,
``instruction``, ``task_id``, plus ``episode`` and ``step``), ``send_command(action)`` ((18,)
absolute joint targets, rad) and ``close()``. A real hand's driver implements the same four names.

``SimRobot`` runs the MuJoCo env of one task as that robot:

- ``realtime=True``: its own thread steps the env once per control period on the monotonic clock,
  with the newest command; a period with no fresh command repeats the last one (as a servo loop
  holds its set-point) and is counted in ``stale_ticks``;
- ``realtime=False`` (lockstep): each ``send_command`` steps the env once, so the observation
  sequence depends only on the commands, which is what the equivalence tests compare.

An episode that ends (success, timeout, protective stop) is scored and the env is reset, as a
collector's ``step_and_maybe_reset`` does; the next observation has the next ``episode`` number.
"""
from __future__ import annotations

import threading
import time
from typing import Protocol, runtime_checkable

import torch
from tensordict import TensorDictBase

from retouch_rl.schema import STATE_DIM, Keys, check_tensor


@runtime_checkable
class Robot(Protocol):
    control_dt: float

    def read_observation(self) -> TensorDictBase: ...

    def send_command(self, action: torch.Tensor) -> None: ...

    def close(self) -> None: ...


class SimRobot:
    """One simulated hand on the MuJoCo env of ``task`` (see the module docstring)."""

    def __init__(self, task: str, setting: str = "standard", *, image_size: int = 96, seed: int = 0,
                 realtime: bool = True, task_names=None, setting_params: dict | None = None, **env_kwargs) -> None:
        from retouch_rl.envs import make_env

        def build():
            return make_env(task, setting, render=True, image_size=image_size, seed=seed, task_names=task_names,
                            setting_params=setting_params, **env_kwargs)

        self.realtime = bool(realtime)
        self.scores: list[float] = []  # final score of every finished episode
        self.terminations: list[str] = []
        self.steps = 0
        self.stale_ticks = 0  # realtime periods that repeated the last command
        self._episode = 0
        self._lock = threading.Lock()
        self._fresh = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        if not self.realtime:
            self._open(build)
            return
        # The renderer's GL context belongs to the thread that made it, so the servo thread builds,
        # steps and closes the env; the caller waits here until the first observation exists.
        ready, failed = threading.Event(), []
        self._thread = threading.Thread(target=self._servo, args=(build, ready, failed), name="sim-robot", daemon=True)
        self._thread.start()
        ready.wait()
        if failed:
            raise failed[0]

    def _open(self, build) -> None:
        self.env = build()
        self.control_dt = float(self.env.control_dt)
        self._obs = self._stamp(self.env.reset())
        self._command = self._obs.get(Keys.PROPRIO).clone()  # before any command: hold the start pose

    def _stamp(self, td: TensorDictBase) -> TensorDictBase:
        td.set(Keys.EPISODE, torch.tensor(self._episode))
        td.set(Keys.STEP, torch.tensor(self.steps))
        return td

    def read_observation(self) -> TensorDictBase:
        with self._lock:
            return self._obs

    def send_command(self, action: torch.Tensor) -> None:
        action = check_tensor("action", torch.as_tensor(action, dtype=torch.float32).reshape(-1), (STATE_DIM,))
        with self._lock:
            self._command, self._fresh = action.clone(), True
        if not self.realtime:
            self._step()

    def _step(self) -> None:
        with self._lock:
            command, fresh = self._command, self._fresh
            self._fresh = False
            obs = self._obs
        if self.realtime and not fresh:
            self.stale_ticks += 1
        out = self.env.step(obs.exclude(Keys.EPISODE, Keys.STEP).set(Keys.ACTION, command))
        nxt = out.get("next")
        self.steps += 1
        if bool(nxt.get("done").any()):
            self.scores.append(float(nxt.get(Keys.SCORE)))
            self.terminations.append(self.env.envs[0].sim.termination or "")
            self._episode += 1
            nxt = self.env.reset()
            command = nxt.get(Keys.PROPRIO).clone()
            with self._lock:
                if not self._fresh:
                    self._command = command
        with self._lock:
            self._obs = self._stamp(nxt.exclude("reward", "done", "terminated", "truncated"))

    def _servo(self, build, ready: threading.Event, failed: list) -> None:
        """The realtime loop: one env step per period of the monotonic clock."""
        try:
            self._open(build)
        except BaseException as e:  # handed to the constructor
            failed.append(e)
            return
        finally:
            ready.set()
        try:
            start, k = time.perf_counter(), 0
            while not self._stop.is_set():
                k += 1
                delay = start + k * self.control_dt - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
                elif delay < -self.control_dt:  # fell a whole period behind: re-anchor instead of bursting
                    start = time.perf_counter() - k * self.control_dt
                self._step()
        finally:
            self.env.close()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(10)
        elif hasattr(self, "env"):
            self.env.close()
