"""MultiRatePolicy on the real MuJoCo env: partial resets in a batched env, reproducibility by seed."""
import pytest
import torch
from torchrl.envs import TransformedEnv

from retouch_rl.collectors.latency import LatencyConfig
from retouch_rl.collectors.multirate_policy import MultiRatePolicy
from retouch_rl.envs import make_env
from retouch_rl.modules.configuration import PolicyConfig
from retouch_rl.modules.policy import ReTouchPolicy
from retouch_rl.schema import Keys

TASK = "ButtonPress"


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    return ReTouchPolicy(PolicyConfig.preset("tiny")).eval()


def primed_env(mr, num_envs=1, seed=0):
    env = make_env(TASK, num_envs=num_envs, render=True, image_size=32, seed=seed)
    return TransformedEnv(env, mr.make_tensordict_primer())


def test_phase_bookkeeping_survives_a_partial_reset_in_a_batched_env(tiny):
    mr = MultiRatePolicy(tiny, "blocking", latency=LatencyConfig.preset("paper"))
    env = primed_env(mr, num_envs=2)
    td = env.reset()
    for _ in range(7):  # 3 held (full pass) + 4 executed: both envs reach offset 4
        _, td = env.step_and_maybe_reset(mr(td))
    assert td[Keys.PHASE].tolist() == [4, 4]
    td = env.reset(td.set("_reset", torch.tensor([[False], [True]])))  # env 1 alone restarts
    assert td[Keys.PHASE].tolist() == [4, 0] and td["policy", "active"].tolist() == [True, False]
    noise = td[Keys.NOISE].clone()
    phases, held = [], []
    for _ in range(6):
        td = mr(td)
        phases.append(td[Keys.PHASE].tolist()), held.append(td["policy", "held"].tolist())
        _, td = env.step_and_maybe_reset(td)
    # env 0: refinement hold at 4 (1 step), then 4..8; env 1: full-pass hold (3 steps), then 0..2
    assert [p[0] for p in phases] == [4, 5, 6, 7, 8, 8] and [h[0] for h in held] == [4, 4, 4, 4, 4, 5]
    assert [p[1] for p in phases] == [0, 0, 0, 1, 2, 3] and [h[1] for h in held] == [1, 2, 3, 3, 3, 3]
    assert torch.equal(td[Keys.NOISE][0], noise[0]) and not torch.equal(td[Keys.NOISE][1], noise[1])


def rollout(tiny, schedule, seed, steps=30):
    mr = MultiRatePolicy(tiny, schedule, latency=LatencyConfig.preset("paper"), seed=seed)
    env = primed_env(mr, seed=seed)
    return env.rollout(steps, mr, break_when_any_done=False)


@pytest.mark.parametrize("schedule", ["blocking", "nonblocking"])
def test_fixed_latency_rollouts_repeat_bit_for_bit(tiny, schedule):
    a, b = rollout(tiny, schedule, seed=1), rollout(tiny, schedule, seed=1)
    for key in (Keys.ACTION, ("next", Keys.PROPRIO), ("next", Keys.TACTILE), Keys.CHUNK, Keys.PHASE):
        assert torch.equal(a[key], b[key]), key
    c = rollout(tiny, schedule, seed=2)
    assert not torch.equal(a[Keys.ACTION], c[Keys.ACTION])


def test_blocking_holds_the_last_command_while_a_result_is_in_flight(tiny):
    td = rollout(tiny, "blocking", seed=0, steps=30)
    actions, held = td[Keys.ACTION], td["policy", "held"]
    start = td[Keys.PROPRIO][0]
    assert torch.equal(actions[0], start) and torch.equal(actions[2], start)  # pose held during the full pass
    steps_held = (held[1:] - held[:-1]).nonzero().flatten() + 1
    for t in steps_held.tolist():
        if t > 3:
            assert torch.equal(actions[t], actions[t - 1])  # refinement holds repeat the command
