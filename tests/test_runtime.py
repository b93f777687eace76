"""The wall-clock executor on the simulated robot: the same commands as the sim-time collector.

The robot runs in lockstep (one env step per command), so the observations depend only on the
commands; with fixed latency a result lands on the tick the sim-time clock lands it, whatever the
machine's load (a late result is waited for and counted), so the comparisons are exact.
"""
import json
import math
import time

import pytest
import torch
from torchrl.envs import TransformedEnv

from retouch_rl.collectors.latency import LatencyConfig
from retouch_rl.collectors.multirate_policy import MultiRatePolicy
from retouch_rl.envs import make_env
from retouch_rl.modules.configuration import PolicyConfig
from retouch_rl.modules.policy import ReTouchPolicy
from retouch_rl.runtime import ChunkLog, RealtimeExecutor, RuntimeConfig, SimRobot
from retouch_rl.schema import Keys

TASK, SEED, IMAGE = "ButtonPress", 3, 32


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    return ReTouchPolicy(PolicyConfig.preset("tiny")).eval()


class SlowRefine(torch.nn.Module):
    """The tiny policy with every refinement 60 ms slower than it is: over any refinement budget here."""

    def __init__(self, policy):
        super().__init__()
        self.inner, self.cfg = policy, policy.cfg

    def full_pass(self, td, **kw):
        return self.inner.full_pass(td, **kw)

    def refine(self, td, offset, update_latents=True, **kw):
        time.sleep(0.06)
        return self.inner.refine(td, offset, update_latents, **kw)

    def state_spec(self):
        return self.inner.state_spec()


def sim_time_rollout(policy, schedule, latency, offsets, ticks):
    mr = MultiRatePolicy(policy, schedule, offsets=offsets, latency=latency, seed=SEED)
    env = TransformedEnv(make_env(TASK, render=True, image_size=IMAGE, seed=SEED), mr.make_tensordict_primer())
    return env.rollout(ticks, mr, break_when_any_done=False)


def wall_clock_run(policy, schedule, latency, offsets, ticks, log_path=None):
    robot = SimRobot(TASK, image_size=IMAGE, seed=SEED, realtime=False)
    commands = []
    executor = RealtimeExecutor(policy, robot, RuntimeConfig(schedule, offsets, latency, seed=SEED),
                                log=ChunkLog(log_path), on_tick=lambda k, a: commands.append(a.clone()))
    try:
        summary = executor.run(ticks)
        summary["last_obs"] = robot.read_observation()
    finally:
        robot.close()
    return torch.stack(commands), summary, executor.log.records


PAPER = LatencyConfig.preset("paper")


@pytest.mark.parametrize("schedule, offsets, latency, slow", [
    ("blocking", None, PAPER, False),
    ("nonblocking", (4, 8, 15), LatencyConfig("fixed", 52.25, 40.0), False),  # the offset-15 result expires
    ("no_intra_chunk", None, PAPER, False),
    ("fixed_latents", None, PAPER, True),  # every refinement over budget: waited for, counted, same steps
])
def test_fixed_latency_lands_every_result_on_the_sim_time_step(tiny, tmp_path, schedule, offsets, latency, slow):
    ticks = 24
    rollout = sim_time_rollout(tiny, schedule, latency, offsets, ticks)
    got, summary, records = wall_clock_run(SlowRefine(tiny) if slow else tiny, schedule, latency, offsets, ticks,
                                           tmp_path / "latency.jsonl")
    assert torch.equal(got, rollout[Keys.ACTION])
    for key in (Keys.PROPRIO, Keys.TACTILE, Keys.SCORE):  # so the sim ends in the same state, with the same score
        assert torch.equal(summary["last_obs"][key], rollout["next", key][-1]), key
    steps = {"full": math.ceil(latency.full_ms / 20 - 1e-9), "refine": math.ceil(latency.refine_ms / 20 - 1e-9)}
    calls = [c for r in records for c in r["calls"]]
    landed = [c for c in calls if c["land_tick"] is not None]
    assert landed and all(c["land_tick"] - c["launch_tick"] == steps[c["kind"]] for c in landed)
    lines = [json.loads(line) for line in (tmp_path / "latency.jsonl").read_text().splitlines()]
    assert lines == records and [r["chunk"] for r in lines] == list(range(len(lines)))
    if schedule == "nonblocking":
        assert summary["discarded"] == 1 and any(c["land_tick"] is None and c["offset"] == 15 for c in calls)
    if slow:
        refines = [c for c in calls if c["kind"] == "refine"]
        assert refines and all(c["missed"] and c["compute_ms"] > c["budget_ms"] for c in refines)
        assert summary["missed_refine"] == len(refines)


def test_measured_latency_lands_each_result_after_it_is_done(tiny):
    _, summary, records = wall_clock_run(tiny, "blocking", LatencyConfig("measured", 52.25, 19.54), None, 24)
    landed = [c for r in records for c in r["calls"] if c["land_tick"] is not None]
    assert landed and all(c["land_tick"] > c["launch_tick"] and c["stall_ms"] == 0.0 for c in landed)
    assert summary["ticks"] == 24 and summary["full_calls"] >= 1 and summary["full_p50_ms"] > 0


def test_sim_robot_steps_on_its_own_clock_and_holds_the_last_command():
    robot = SimRobot(TASK, image_size=IMAGE, seed=SEED, realtime=True)
    try:
        start = robot.read_observation()
        deadline = time.monotonic() + 30
        while robot.steps < 3 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert robot.steps >= 3 and robot.stale_ticks >= 3  # nothing was sent: the start pose is held
        assert int(robot.read_observation()[Keys.STEP]) >= 1 and int(start[Keys.STEP]) == 0
    finally:
        robot.close()
    with pytest.raises(ValueError, match="action: .*non-finite"):
        SimRobot(TASK, image_size=IMAGE, realtime=False).send_command(torch.full((18,), float("nan")))


def test_fixed_latents_schedule_is_refused_for_a_variant_without_latents():
    policy = ReTouchPolicy(PolicyConfig.preset("tiny", variant="no_future_tactile")).eval()

    class Robot:
        control_dt = 0.02

    with pytest.raises(ValueError, match="fixed_latents.*no_future_tactile"):
        RealtimeExecutor(policy, Robot(), RuntimeConfig("fixed_latents"))
