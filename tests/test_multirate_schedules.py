"""The schedules' sim-time semantics, on the chunk clock alone (no model needed).

A tiny ledger plays the model's part: each call returns a fixed latency and tags the chunk it
would produce, so every executed step can be traced to "held" or "(chunk version, action index)".
"""
import pytest
import torch

from retouch_rl.collectors import schedules as S
from retouch_rl.collectors.latency import LatencyConfig, LatencyModel, ms_to_steps
from retouch_rl.schema import HORIZON


class Ledger:
    """Records which result each env executes; versions are (chunk number, offset of the call)."""

    def __init__(self, batch: int, full_steps: int, refine_steps: int):
        self.current = [None] * batch
        self.pending = [None] * batch
        self.chunks = [0] * batch
        self.full_steps, self.refine_steps = full_steps, refine_steps
        self.calls = []

    def on_full(self, mask):
        for i in mask.nonzero().flatten().tolist():
            self.chunks[i] += 1
            self.current[i] = (self.chunks[i], 0)
            self.calls.append((i, 0))
        return self.full_steps

    def on_refine(self, offset, mask):
        for i in mask.nonzero().flatten().tolist():
            self.pending[i] = (self.chunks[i], offset)
            self.calls.append((i, offset))
        return self.refine_steps

    def on_land(self, mask):
        for i in mask.nonzero().flatten().tolist():
            self.current[i] = self.pending[i]


def run(schedule, steps, full_steps=3, refine_steps=1, batch=1, resets=None):
    """Step the clock; return per env the list of 'hold' or (version, action index) and the clock."""
    ledger = Ledger(batch, full_steps, refine_steps)
    clock, trace = S.new_clock(batch), [[] for _ in range(batch)]
    for t in range(steps):
        if resets and t in resets:  # what the TensorDictPrimer does on a partial reset
            m = resets[t]
            clock = {k: torch.where(m, torch.zeros_like(v), v) for k, v in clock.items()}
        clock = S.plan_step(
            clock, schedule, on_land=ledger.on_land, on_full=ledger.on_full, on_refine=ledger.on_refine
        )
        hold = S.holding(clock, schedule)
        for i in range(batch):
            trace[i].append("hold" if hold[i] else (ledger.current[i], int(clock["phase"][i])))
        clock = S.advance(clock, schedule)
    return trace, clock, ledger


def test_paper_latency_is_three_full_steps_and_one_refine_step_at_50hz():
    model = LatencyModel(LatencyConfig.preset("paper"), control_dt=0.02)
    assert model.fixed_steps() == (3, 1)
    assert ms_to_steps(40.0, 0.02) == 2 and ms_to_steps(40.01, 0.02) == 3 and ms_to_steps(0.0, 0.02) == 0


def test_blocking_holds_for_each_calls_latency_then_executes_from_the_offset():
    trace, clock, _ = run(S.make_schedule("blocking"), steps=22)
    t = trace[0]
    assert t[:3] == ["hold"] * 3  # full pass: 3 steps
    assert t[3:7] == [((1, 0), k) for k in range(4)]
    assert t[7] == "hold"  # refinement at offset 4: 1 step
    assert t[8:12] == [((1, 4), k) for k in range(4, 8)]
    assert t[12] == "hold" and t[17] == "hold"
    assert t[18:22] == [((1, 12), k) for k in range(12, 16)]
    assert int(clock["held"][0]) == 6  # one chunk costs 16 + 3 + 3 * 1 steps of sim time
    assert int(clock["phase"][0]) == 0 and int(clock["calls"][0]) == 0  # rolled over


def test_nonblocking_suffix_lands_after_its_latency_while_the_chunk_keeps_executing():
    trace, clock, _ = run(S.make_schedule("nonblocking"), steps=19, refine_steps=2)
    t = trace[0]
    assert t[:3] == ["hold"] * 3  # nothing is left to execute while the first chunk is computed
    steps = t[3:19]
    assert [s[1] for s in steps] == list(range(16))  # phase never stops
    versions = [s[0] for s in steps]
    assert versions[:6] == [(1, 0)] * 6  # refinement at 4 launched at phase 4 lands at phase 6
    assert versions[6:10] == [(1, 4)] * 4
    assert versions[10:14] == [(1, 8)] * 4
    assert versions[14:] == [(1, 12)] * 2
    assert int(clock["held"][0]) == 3 and int(clock["discarded"][0]) == 0


def test_nonblocking_discards_a_result_that_arrives_after_its_chunk_ended():
    trace, clock, ledger = run(S.make_schedule("nonblocking"), steps=3 + 16 + 1, refine_steps=5)
    versions = [s[0] for s in trace[0][3:19]]
    # 4 lands at 9; 8 is skipped (model busy); 12 would land at 17 > 15: discarded.
    assert versions[:9] == [(1, 0)] * 9 and versions[9:] == [(1, 4)] * 7
    assert [c for c in ledger.calls if c[1]] == [(0, 4), (0, 12)]
    assert int(clock["discarded"][0]) == 1
    assert trace[0][19] == "hold"  # the next chunk's full pass


def test_no_intra_chunk_executes_the_offset_zero_chunk_whole():
    trace, clock, ledger = run(S.make_schedule("no_intra_chunk"), steps=3 + 16)
    assert trace[0][3:] == [((1, 0), k) for k in range(16)]
    assert ledger.calls == [(0, 0)] and int(clock["held"][0]) == 3


def test_fixed_latents_calls_refine_without_updating_latents_and_blocks():
    schedule = S.make_schedule("fixed_latents")
    assert schedule.blocking and not schedule.update_latents and schedule.refine_offsets == (4, 8, 12)
    _, clock, _ = run(schedule, steps=22)
    assert int(clock["held"][0]) == 6


def test_offsets_are_configurable_and_validated():
    trace, _, ledger = run(S.make_schedule("blocking", offsets=(6,)), steps=3 + 16 + 1)
    assert [c[1] for c in ledger.calls] == [0, 6]
    assert trace[0][3 + 6] == "hold"
    for bad in ((0, 4), (8, 4), (16,)):
        with pytest.raises(ValueError, match="schedule.offsets"):
            S.make_schedule("blocking", offsets=bad)
    with pytest.raises(ValueError, match="nonblocking"):
        S.make_schedule("sometimes")


def test_fixed_latents_schedule_rejects_variants_without_latents():
    with pytest.raises(ValueError, match="no_future_tactile"):
        S.check_variant(S.make_schedule("fixed_latents"), "no_future_tactile")
    S.check_variant(S.make_schedule("blocking"), "no_future_tactile")


def test_each_env_keeps_its_own_phase_across_partial_resets():
    reset_env1 = torch.tensor([False, True])
    trace, _, ledger = run(S.make_schedule("blocking"), steps=30, batch=2, resets={10: reset_env1})
    assert trace[0] == run(S.make_schedule("blocking"), steps=30)[0][0]  # env 0 is unaffected
    t1 = trace[1]
    assert t1[10:13] == ["hold"] * 3  # env 1 restarts: new full pass, phase 0
    assert t1[13] == ((2, 0), 0)
    assert [c for c in ledger.calls if c[0] == 1][:3] == [(1, 0), (1, 4), (1, 0)]


def test_latency_config_rejects_bad_values():
    with pytest.raises(ValueError, match="latency.mode"):
        LatencyConfig(mode="guess")
    with pytest.raises(ValueError, match="latency.full_ms"):
        LatencyConfig(full_ms=-1.0)
    with pytest.raises(ValueError, match="control_dt"):
        LatencyModel(LatencyConfig(), control_dt=0.0)


# --- the execution baselines' stream clock ----------------------------------------------------


def run_stream(schedule, steps, latency=3, batch=1, resets=None):
    """Step the stream clock; per env the steps where a call started, and 'hold' or the
    (call number, action index) executed at each step."""
    clock, trace = S.new_stream_clock(batch), [[] for _ in range(batch)]
    calls, current, pending = [[] for _ in range(batch)], [None] * batch, [None] * batch
    for t in range(steps):
        if resets and t in resets:  # what the TensorDictPrimer does on a partial reset
            m = resets[t]
            clock = {k: torch.where(m, torch.zeros_like(v), v) for k, v in clock.items()}

        def on_call(mask, _clock, t=t):
            for i in mask.nonzero().flatten().tolist():
                calls[i].append(t)
                pending[i] = len(calls[i])
            return latency

        def on_land(mask, _clock):
            for i in mask.nonzero().flatten().tolist():
                current[i] = pending[i]

        clock = S.plan_stream_step(clock, schedule, on_land=on_land, on_call=on_call)
        hold = S.holding_stream(clock)
        for i in range(batch):
            trace[i].append("hold" if hold[i] else (current[i], HORIZON - int(clock["left"][i])))
        clock = S.advance_stream(clock)
    return trace, clock, calls


def test_temporal_ensemble_calls_as_soon_as_the_previous_call_landed():
    schedule = S.make_schedule("temporal_ensemble")
    trace, clock, calls = run_stream(schedule, steps=20)
    assert calls[0] == [0, 3, 6, 9, 12, 15, 18]  # one call in flight at a time
    assert trace[0][:4] == ["hold"] * 3 + [(1, 3)]  # the first chunk from its action 3 (3 steps late)
    assert trace[0][6] == (2, 3) and int(clock["held"][0]) == 3
    assert run_stream(schedule, steps=5, latency=0)[2][0] == [0, 1, 2, 3, 4]  # ACT: every step
    every5 = S.make_schedule("temporal_ensemble", options={"replan_every": 5})
    assert run_stream(every5, steps=16)[2][0] == [0, 5, 10, 15]


def test_rtc_calls_every_execution_horizon_and_executes_while_the_call_runs():
    trace, clock, calls = run_stream(S.make_schedule("rtc"), steps=27)
    assert calls[0] == [0, 8, 16, 24]
    assert trace[0][8:12] == [(1, 8), (1, 9), (1, 10), (2, 3)]  # the old chunk runs during the call
    assert int(clock["held"][0]) == 3 and int(clock["discarded"][0]) == 0
    short = S.make_schedule("rtc", options={"execution_horizon": 2})  # shorter than the latency
    assert run_stream(short, steps=10)[2][0] == [0, 3, 6, 9]


def test_async_blend_calls_when_the_queue_falls_to_the_threshold():
    trace, clock, calls = run_stream(S.make_schedule("async_blend"), steps=27)
    assert calls[0] == [0, 8, 16, 24]  # 8 of 16 actions left: 0.5, LeRobot's default threshold
    assert trace[0][10:12] == [(1, 10), (2, 3)] and int(clock["held"][0]) == 3
    empty = S.make_schedule("async_blend", options={"queue_threshold": 0.0})  # only when the queue is empty
    trace, clock, calls = run_stream(empty, steps=35)
    assert calls[0] == [0, 16, 32] and trace[0][16:20] == ["hold"] * 3 + [(2, 3)]
    assert int(clock["held"][0]) == 3 + 3 + 3


def test_stream_result_older_than_a_chunk_is_discarded():
    trace, clock, calls = run_stream(S.make_schedule("async_blend"), steps=20, latency=HORIZON + 1)
    assert calls[0] == [0, 17] and trace[0] == ["hold"] * 20 and int(clock["discarded"][0]) == 1


def test_stream_envs_keep_their_own_clock_across_partial_resets():
    schedule = S.make_schedule("rtc")
    trace, _, calls = run_stream(schedule, steps=30, batch=2, resets={10: torch.tensor([False, True])})
    assert trace[0] == run_stream(schedule, steps=30)[0][0] and calls[0] == [0, 8, 16, 24]
    assert calls[1] == [0, 8, 10, 18, 26] and trace[1][10:14] == ["hold"] * 3 + [(3, 3)]


def test_stream_options_are_validated_in_one_line():
    for options, field in (({"replan_every": 0}, "replan_every"), ({"execution_horizon": 17}, "execution_horizon"),
                           ({"queue_threshold": 1.5}, "queue_threshold"), ({"guidance_beta": -1.0}, "guidance_beta"),
                           ({"blend_old": float("inf")}, "blend_old"), ({"replan_every": 2.5}, "replan_every")):
        with pytest.raises(ValueError, match=f"schedule_options.{field}: expected") as err:
            S.make_schedule("temporal_ensemble", options=options)
        assert "\n" not in str(err.value)
    with pytest.raises(ValueError, match="async_blend"):
        S.make_schedule("sometimes")


def test_the_wall_clock_runtime_refuses_the_execution_baselines():
    from retouch_rl.runtime.executor import RealtimeExecutor, RuntimeConfig

    class Policy:
        def full_pass(self, td): ...
        def refine(self, td, offset, update_latents=True): ...
        def state_spec(self): ...

    for name in S.STREAM_SCHEDULES:
        with pytest.raises(ValueError, match=r"^schedule: the wall-clock runtime supports blocking, nonblocking, "
                                             r"no_intra_chunk, fixed_latents, got '" + name) as err:
            RealtimeExecutor(Policy(), robot=None, cfg=RuntimeConfig(schedule=name))
        assert "\n" not in str(err.value)
