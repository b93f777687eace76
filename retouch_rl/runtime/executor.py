"""The wall-clock executor: one command per control tick, the multi-rate schedule on real time.

Each tick ``k`` (due at ``t0 + k * control_dt`` on the monotonic clock) the executor reads the
robot's newest observation and advances the same chunk clock as the sim-time collector
(``collectors.schedules``: ``landing``, ``due_full``, ``due_refine``, ``launch``, ``holding``,
``advance``), with the calls handed to the context worker (full pass) and the refinement worker
(``refine`` at the offsets) instead of being run inline. It then sends one command: the chunk's
action at its phase, or the held last command.

When a result lands (``latency=``):

- ``fixed``: a call launched at tick ``k`` with a configured latency of ``L`` ms lands at tick
  ``k + ceil(L / control_dt)``, as in sim time. If the call is not done by then, the executor waits
  for it (``stall_ms``), so the result still lands on that tick and the command sequence equals
  the sim-time collector's; the compute time over ``L`` is a counted deadline miss, and the late
  command a late tick.
- ``measured``: a call lands at the first tick after it is done; the configured latency is then
  only the budget the misses are counted against.

The policy is anything with ``full_pass(td)``, ``refine(td, offset, update_latents)`` and
``state_spec()``: a local ``ReTouchPolicy`` or a ``runtime.client.PolicyClient``.
"""
from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase

from retouch_rl.collectors import schedules as S
from retouch_rl.collectors.latency import LatencyConfig, ms_to_steps
from retouch_rl.runtime.latency_log import ChunkLog, RunStats
from retouch_rl.runtime.robot import Robot
from retouch_rl.runtime.workers import Job, Worker
from retouch_rl.schema import HORIZON, STATE_DIM, Keys

NOT_YET = 2**40  # the clock's countdown for a measured-latency call that has not finished
# What a policy call reads from the robot's observation (the state is added under Keys.POLICY).
POLICY_INPUTS = (Keys.IMAGES, Keys.INSTRUCTION, Keys.TASK_ID, Keys.PROPRIO, Keys.TACTILE_WINDOW)


@dataclass(frozen=True)
class RuntimeConfig:
    """Which schedule, how results land, and the noise seed (as ``MultiRatePolicy``'s ``seed``)."""

    schedule: str = "blocking"
    offsets: tuple[int, ...] | None = None
    latency: LatencyConfig = LatencyConfig()
    seed: int = 0
    warmup: bool = True  # one untimed full pass + refinement before the clock starts


def policy_variant(policy) -> str:
    return getattr(getattr(policy, "cfg", None), "variant", None) or getattr(policy, "variant", "full")


class RealtimeExecutor:
    """Drive ``robot`` with ``policy`` on the wall clock (see the module docstring)."""

    def __init__(self, policy, robot: Robot, cfg: RuntimeConfig = RuntimeConfig(), log: ChunkLog | None = None,
                 on_tick: Callable[[int, torch.Tensor], None] | None = None) -> None:
        for name in ("full_pass", "refine", "state_spec"):
            if not callable(getattr(policy, name, None)):
                raise ValueError(f"policy: expected an object with a {name}() method, got {type(policy).__name__}")
        self.policy, self.robot, self.cfg = policy, robot, cfg
        self.schedule = S.make_schedule(cfg.schedule, cfg.offsets)
        S.check_runtime(self.schedule)  # the execution baselines run in sim time only
        S.check_variant(self.schedule, policy_variant(policy))
        self.dt = float(robot.control_dt)
        self.budget_ms = {"full": cfg.latency.full_ms, "refine": cfg.latency.refine_ms}
        self.fixed_steps = {k: ms_to_steps(v, self.dt) for k, v in self.budget_ms.items()}
        self.log = log or ChunkLog(None)
        self.stats = RunStats(self.dt)
        self.on_tick = on_tick
        self.workers = {"full": Worker("context"), "refine": Worker("refine")}
        self._gen = torch.Generator().manual_seed(cfg.seed)
        self._chunk_index = 0
        self._chunk: dict | None = None
        self._new_episode(None)

    # --- episode state ---------------------------------------------------------------------------
    def _new_episode(self, episode: int | None) -> None:
        """A fresh chunk clock and no state: the robot started an episode (the env reset)."""
        self._finish_chunk(None)
        self._episode = episode
        self.clock = S.new_clock(1)
        self.state: TensorDictBase | None = None  # the landed chunk's policy state, batch (1,)
        self.job: Job | None = None  # the call in flight (one at a time, as in sim time)
        self.last: torch.Tensor | None = None  # the last command sent

    def _inputs(self, obs: TensorDictBase) -> TensorDictBase:
        """A fresh (1,) TensorDict of the policy inputs and a shallow copy of the landed state; the
        worker writes its results into it, never into what the executor holds."""
        td = obs.select(*POLICY_INPUTS, strict=False).unsqueeze(0).copy()
        if self.state is not None:
            td.set(Keys.POLICY, self.state.copy())
        return td

    # --- launching and landing -------------------------------------------------------------------
    def _launch(self, kind: str, offset: int, obs: TensorDictBase, tick: int) -> int:
        td = self._inputs(obs)
        if kind == "full":
            td.set(Keys.NOISE, torch.randn((1, HORIZON, STATE_DIM), generator=self._gen))
            call = self.policy.full_pass
        else:
            update = self.schedule.update_latents

            def call(t):
                return self.policy.refine(t, offset, update_latents=update)

        fields = {"kind": kind, "offset": offset, "launch_tick": tick, "budget_ms": self.budget_ms[kind]}
        if kind == "full":
            self._finish_chunk(tick)
        self.job = self.workers[kind].submit(fields, call, td)
        self._chunk["calls"].append(self.job)
        return self.fixed_steps[kind] if self.cfg.latency.mode == "fixed" else NOT_YET

    def _land(self, tick: int) -> None:
        """Land the in-flight call whose time has come (``S.landing``), waiting for it if needed."""
        job = self.job
        if job is None:
            return
        if self.cfg.latency.mode == "measured" and job.launch_tick < tick and job.done():
            self.clock = {**self.clock, "wait": torch.zeros_like(self.clock["wait"])}
        arrived = S.landing(self.clock)
        if not bool(arrived.any()):
            return
        if not job.done():
            start = time.perf_counter()
            job.future.exception()  # waits; a failed call raises below
            job.stall_ms = 1e3 * (time.perf_counter() - start)
            self.stats.stalls += 1
        out = job.result()
        job.land_tick = tick
        # The call wrote into a shallow copy of the landed state: its policy entries are the new state
        # (a refinement replaced chunk and latents, and left the context and the chunk's noise as they were).
        self.state = out.get(Keys.POLICY)
        self.job = None
        self.clock = S.land(self.clock, arrived)

    def _plan(self, obs: TensorDictBase, tick: int) -> None:
        """``S.plan_step`` with every result (full passes too) landed from the workers."""
        self._land(tick)
        if bool(S.due_full(self.clock).any()):
            self.clock = S.launch(self.clock, S.due_full(self.clock), slot=0,
                                  latency_steps=self._launch("full", 0, obs, tick))
        for slot, offset in enumerate(self.schedule.refine_offsets, start=1):
            due = S.due_refine(self.clock, self.schedule, offset)
            if bool(due.any()):
                steps = self._launch("refine", offset, obs, tick)
                self.clock = S.launch(self.clock, due, slot=slot, latency_steps=steps)
        self._land(tick)

    # --- one tick --------------------------------------------------------------------------------
    def step(self, tick: int) -> torch.Tensor:
        """Read, plan, send one command, advance the chunk clock; returns the command."""
        obs = self.robot.read_observation()
        episode = int(obs.get(Keys.EPISODE)) if Keys.EPISODE in obs.keys() else 0
        if episode != self._episode:
            self._new_episode(episode)
        proprio = obs.get(Keys.PROPRIO)
        last = self.last if bool(self.clock["active"][0]) else proprio
        self._plan(obs, tick)
        hold = bool(S.holding(self.clock, self.schedule)[0])
        action = last if hold else self.state.get(Keys.CHUNK[1])[0, int(self.clock["phase"][0])]
        self.stats.send_times.append(time.perf_counter())  # when the command is issued (a lockstep robot then steps)
        self.robot.send_command(action)
        before = int(self.clock["discarded"][0])
        self.clock = S.advance(self.clock, self.schedule)
        if int(self.clock["discarded"][0]) > before:  # its chunk ended first: the result is dropped
            self.job, self.stats.discarded = None, self.stats.discarded + 1
        self.last = action
        self._chunk["ticks"] += 1
        self._chunk["held"] += hold
        if self.on_tick is not None:
            self.on_tick(tick, action)
        return action

    # --- the chunk log ---------------------------------------------------------------------------
    def _finish_chunk(self, next_start: int | None) -> None:
        """Write the current chunk's record and open the next one (``next_start`` None: close)."""
        if self._chunk is not None:
            calls = [job.record() for job in self._chunk.pop("calls")]
            for call in calls:
                self.stats.add_call(call)
            self.log.write({**self._chunk, "calls": calls})
            self._chunk_index += 1
        self._chunk = None if next_start is None else {
            "chunk": self._chunk_index, "episode": self._episode, "start_tick": next_start, "ticks": 0, "held": 0,
            "late_ticks": 0, "calls": []}

    # --- the loop --------------------------------------------------------------------------------
    def warmup(self) -> None:
        """One full pass and one refinement outside the clock: the first call of a fresh process
        allocates and initialises kernels and would otherwise miss its deadline by seconds."""
        td = self._inputs(self.robot.read_observation())
        td.set(Keys.NOISE, torch.zeros(1, HORIZON, STATE_DIM))
        with torch.no_grad():
            out = self.policy.full_pass(td)
            offset = (self.schedule.refine_offsets or (HORIZON // 2,))[0]
            self.policy.refine(out, offset, update_latents=self.schedule.update_latents)

    def run(self, ticks: int) -> dict:
        """``ticks`` control ticks on the monotonic clock; returns the run's summary."""
        if self.cfg.warmup:
            self.warmup()
        t0 = time.perf_counter()
        try:
            for k in range(ticks):
                due = t0 + k * self.dt
                delay = due - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
                self.step(k)
                late = self.stats.send_times[-1] - due
                if late > self.dt:  # the command missed its period
                    self.stats.late_ticks += 1
                    self._chunk["late_ticks"] += 1
                    # Re-anchor the grid on this command rather than send a burst of catch-up commands.
                    t0 = self.stats.send_times[-1] - k * self.dt
        finally:
            self.close()
        return self.stats.summary()

    def close(self) -> None:
        for worker in self.workers.values():
            worker.close()
        self._finish_chunk(None)
        self.log.close()
