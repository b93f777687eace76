"""The execution baselines on the real `tiny` ReTouchPolicy through the real collector, paper latency.

Each test records the chunks the policy produced and the steps their calls started, recomputes the
executed actions by hand from the schedule's definition, and compares with what the collector
stored (ACT's ensemble, RTC's frozen prefix and guidance, LeRobot's 0.3 / 0.7 blend).
"""
import math

import pytest
import torch

from retouch_rl.collectors import rtc
from retouch_rl.collectors.builders import CollectorConfig, EnvConfig, make_collector
from retouch_rl.collectors.latency import LatencyConfig
from retouch_rl.collectors.multirate_policy import MultiRatePolicy
from retouch_rl.envs import make_env
from retouch_rl.modules.configuration import PolicyConfig
from retouch_rl.modules.flow_matching import euler_sample
from retouch_rl.modules.policy import ReTouchPolicy, example_inputs
from retouch_rl.schema import HORIZON, Keys

ENV = EnvConfig(task="ButtonPress", render=True, image_size=32)
PAPER = LatencyConfig.preset("paper")
DELAY = 3  # the paper's full pass at 50 Hz


@pytest.fixture(scope="module")
def tiny():
    """Untrained, with statistics that keep its targets within 0.05 rad-scale noise of the start pose,
    so the episode is not ended by a protective stop while the chunks are checked."""
    torch.manual_seed(0)
    policy = ReTouchPolicy(PolicyConfig.preset("tiny")).eval()
    home = make_env(ENV.task, render=False, seed=0).reset()[Keys.PROPRIO]
    policy.set_normalization({"action_mean": home, "action_std": torch.full((18,), 0.05),
                              "proprio_mean": home, "proprio_std": torch.ones(18)})
    return policy


class Recorder:
    """The tiny policy with every full pass's chunk recorded (what the schedule received)."""

    def __init__(self, policy):
        self.policy, self.cfg, self.chunks = policy, policy.cfg, []

    def full_pass(self, td, **kw):
        out = self.policy.full_pass(td, **kw)
        self.chunks.append(out[Keys.CHUNK][0].clone())
        return out

    def refine(self, td, offset, update_latents=True, **kw):
        return self.policy.refine(td, offset, update_latents, **kw)

    def state_spec(self):
        return self.policy.state_spec()


def collect(policy, schedule, frames, records=(), **options):
    """One batch of ``frames`` steps from the single-process collector; the episode must not end.
    ``records`` are emptied once the collector is built: building it runs the policy once on a probe."""
    mr = MultiRatePolicy(policy, schedule, latency=PAPER, seed=0, schedule_options=options or None)
    c = make_collector(CollectorConfig(kind="single", frames_per_batch=frames, total_frames=frames), ENV, mr)
    for record in records:
        record.clear()
    try:
        batch = next(iter(c)).clone()
    finally:
        c.shutdown()
    assert not batch["next", "done"].any()
    return batch


def launches(batch):
    """Steps at which a call started (the stored clock counts the calls of the episode)."""
    calls = batch[Keys.POLICY, "calls"]
    prev = torch.cat([calls.new_zeros(1), calls[:-1]])
    return (calls > prev).nonzero().flatten().tolist()


def test_temporal_ensemble_action_is_the_weighted_mean_of_every_covering_chunk(tiny):
    m = 0.5  # a strong decay, so an ordering error shows
    rec = Recorder(tiny)
    batch = collect(rec, "temporal_ensemble", 24, [rec.chunks], ensemble_m=m)
    starts = launches(batch)
    assert starts[:4] == [0, 3, 6, 9]  # a call as soon as the previous one landed
    actions, checked = batch[Keys.ACTION], 0
    for step in range(DELAY, 24):
        covering = [(s, c) for s, c in zip(starts, rec.chunks) if s + DELAY <= step < s + HORIZON]
        weights = [math.exp(-m * i) for i in range(len(covering))]  # i = 0 the oldest
        expected = sum(w * c[step - s] for w, (s, c) in zip(weights, covering)) / sum(weights)
        torch.testing.assert_close(actions[step], expected, rtol=0, atol=1e-5)
        checked += len(covering) >= 3
    assert checked >= 10
    assert batch[Keys.POLICY, "held"][-1] == DELAY  # only the first call holds


def test_rtc_freezes_the_latency_prefix_and_guides_the_overlap(tiny, monkeypatch):
    made, plain = [], []
    real = rtc.rtc_chunk

    def recording(policy, td, noise, old, overlap, delay, beta, validate=True):
        out = real(policy, td, noise, old, overlap, delay, beta, validate)
        unguided = real(policy, td.clone(), noise, old, overlap, delay, 0.0, validate)
        made.append((out[0].clone(), old[0].clone(), int(overlap[0]), int(delay)))
        plain.append(unguided[0])
        return out

    monkeypatch.setattr(rtc, "rtc_chunk", recording)
    batch = collect(tiny, "rtc", 27, [made, plain])
    starts = launches(batch)
    assert starts == [0, 8, 16, 24]  # every execution horizon (8 steps) from the last call
    actions = batch[Keys.ACTION]
    for k in range(1, len(starts)):
        new, old, overlap, delay = made[k]
        prev, s_prev, s = made[k - 1][0], starts[k - 1], starts[k]
        assert (delay, overlap) == (DELAY, HORIZON - (s - s_prev))
        assert torch.equal(new[:delay], prev[s - s_prev : s - s_prev + delay])  # frozen: the old actions
        # what ran while the call was in flight is the old chunk, then the new one from d on
        for j in range(min(delay, 27 - s)):
            assert torch.equal(actions[s + j], prev[s - s_prev + j])
        for j in range(delay, min(HORIZON, 27 - s) if k + 1 == len(starts) else starts[k + 1] - s + delay):
            assert torch.equal(actions[s + j], new[j])
        # guidance pulls the soft part of the overlap toward the old chunk
        soft = slice(delay, overlap)
        guided = (new[soft] - old[soft]).abs().mean()
        unguided = (plain[k][soft] - old[soft]).abs().mean()
        assert guided < 0.8 * unguided


def test_rtc_without_guidance_is_the_full_pass(tiny):
    td = example_inputs(tiny.cfg, batch=2, seed=3)
    noise = torch.randn(2, HORIZON, 18, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        direct = tiny.full_pass(td.clone().set(Keys.NOISE, noise))[Keys.CHUNK]
        old = direct + 1.0
        overlap = torch.tensor([8, 2])
        chunk = rtc.rtc_chunk(tiny, td, noise, old, overlap, DELAY, beta=0.0)
        x0 = euler_sample(rtc.velocity_field(tiny, td), noise, tiny.cfg.flow_steps)
        weights = rtc.prefix_weights(torch.tensor([DELAY, DELAY]), overlap)
        guided0 = rtc.guided_euler_sample(rtc.velocity_field(tiny, td), noise, torch.zeros_like(noise), weights, 0.0,
                                          tiny.cfg.flow_steps)
    assert torch.equal(guided0, x0)  # the guided loop with beta = 0 is the plain Euler integration
    assert torch.equal(chunk[0, DELAY:], direct[0, DELAY:]) and torch.equal(chunk[0, :DELAY], old[0, :DELAY])
    assert torch.equal(chunk[1, 2:], direct[1, 2:]) and torch.equal(chunk[1, :2], old[1, :2])  # overlap < d


def test_rtc_prefix_weights_follow_the_paper():
    w = rtc.prefix_weights(torch.tensor([3]), torch.tensor([8]))[0]
    c = torch.tensor([(8 - i) / 6 for i in range(3, 8)])
    assert torch.equal(w[:3], torch.ones(3)) and torch.equal(w[8:], torch.zeros(8))
    torch.testing.assert_close(w[3:8], c * torch.expm1(c) / math.expm1(1.0))
    assert rtc.guidance_weight(1.0, 5.0) == 5.0 and rtc.guidance_weight(0.5, 5.0) == 2.0  # clipped at the noise end


def test_async_blend_overlap_is_three_tenths_old_seven_tenths_new(tiny):
    rec = Recorder(tiny)
    batch = collect(rec, "async_blend", 30, [rec.chunks])
    starts = launches(batch)
    assert starts == [0, 8, 16, 24]  # the queue fell to 8 of 16 actions; each landed 3 steps later
    queue, expected = {}, {}
    for step in range(30):
        for s, chunk in zip(starts, rec.chunks):
            if s + DELAY == step:  # LeRobot's aggregation: blend where both cover a step, else append
                for t in range(step, s + HORIZON):
                    queue[t] = 0.3 * queue[t] + 0.7 * chunk[t - s] if t in queue else chunk[t - s]
        if step in queue:
            expected[step] = queue.pop(step)
    actions = batch[Keys.ACTION]
    assert sorted(expected) == list(range(DELAY, 30))
    for step, action in expected.items():
        torch.testing.assert_close(actions[step], action, rtol=0, atol=1e-6)
    first = rec.chunks[0][11] * 0.3 + rec.chunks[1][3] * 0.7  # step 11: first chunk's 11, second's 3
    torch.testing.assert_close(actions[11], first, rtol=0, atol=1e-6)


def test_stream_schedules_refuse_bad_options(tiny):
    with pytest.raises(ValueError, match=r"schedule_options.ensemble_m"):
        MultiRatePolicy(tiny, "temporal_ensemble", schedule_options={"ensemble_m": float("nan")})
    with pytest.raises(ValueError, match=r"schedule_options: unknown \['beta'\]"):
        MultiRatePolicy(tiny, "rtc", schedule_options={"beta": 1.0})
    with pytest.raises(ValueError, match=r"schedule_options: only the execution baselines"):
        MultiRatePolicy(tiny, "blocking", schedule_options={"replan_every": 2})
    with pytest.raises(ValueError, match=r"schedule: 'rtc' samples the chunk itself"):
        MultiRatePolicy(Recorder(tiny), "rtc")
