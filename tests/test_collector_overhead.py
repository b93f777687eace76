"""What the collector stores per step: the multi-rate state once (as env state, not under "next"),
the same steps as a hand-written loop, bit for bit, and no copy of the state an idle step left alone."""
import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs import TransformedEnv

from retouch_rl.collectors.latency import LatencyConfig
from retouch_rl.collectors.multirate_policy import MultiRatePolicy
from retouch_rl.envs import make_env
from retouch_rl.modules.configuration import PolicyConfig
from retouch_rl.modules.policy import ReTouchPolicy
from retouch_rl.schema import Keys

STEPS = 30  # > one 22-step blocking chunk: a full pass, three refinements and the next full pass


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    return ReTouchPolicy(PolicyConfig.preset("tiny")).eval()


def primed(tiny, seed=0, validate=True):
    mr = MultiRatePolicy(tiny, "blocking", latency=LatencyConfig.preset("paper"), seed=seed, validate=validate)
    env = make_env("ButtonPress", render=True, image_size=32, seed=seed)
    return mr, TransformedEnv(env, mr.make_tensordict_primer())


def collected(tiny):
    mr, env = primed(tiny)
    c = Collector(env, mr, frames_per_batch=STEPS, total_frames=STEPS, auto_register_policy_transforms=False)
    # TorchRL 0.14.1 calls the policy once while it builds its buffers (on a copy of the first step,
    # to find the output keys, even with a ``spec`` when the env already holds every key); that
    # dry run draws a chunk's noise, so restart the stream to compare with the loop.
    mr.reset_rng()
    (batch,) = [b.clone() for b in c]
    c.shutdown()
    return batch


def test_policy_state_is_env_state_and_not_repeated_under_next(tiny):
    _, env = primed(tiny)
    assert Keys.PHASE in env.full_state_spec.keys(True, True)
    assert Keys.PHASE not in env.full_observation_spec.keys(True, True)
    batch = collected(tiny)
    assert ("next", Keys.POLICY) not in batch.keys(True) and ("next", Keys.PROPRIO) in batch.keys(True)
    assert batch[Keys.PHASE][:8].tolist() == [0, 0, 0, 1, 2, 3, 4, 4]  # the state after each step's call


def test_collected_batch_equals_the_hand_loop_steps_bit_for_bit(tiny):
    batch = collected(tiny)
    mr, env = primed(tiny)
    td, steps = env.reset(), []
    for _ in range(STEPS):
        step, td = env.step_and_maybe_reset(mr(td))
        steps.append(step.clone())  # a snapshot: a later in-place write would show in the batch alone
    loop = torch.stack(steps)
    keys = set(loop.keys(True, True)) - {Keys.INSTRUCTION, ("next", Keys.INSTRUCTION)}
    assert keys == set(batch.keys(True, True)) - {("collector", "traj_ids"), Keys.INSTRUCTION, ("next", Keys.INSTRUCTION)}
    for key in sorted(keys, key=str):
        assert torch.equal(batch[key], loop[key]), key


def test_an_idle_step_replaces_only_the_clock_and_the_command(tiny):
    mr, env = primed(tiny)
    td = env.reset()
    for _ in range(4):  # the full pass is in flight for 3 steps, then the chunk executes
        _, td = env.step_and_maybe_reset(mr(td))
    before = td.get(Keys.POLICY).copy()
    after = mr(td).get(Keys.POLICY)
    assert after["phase"] == before["phase"] + 1  # executed an action, called nothing
    for key in (("context", "k"), ("context", "v"), "chunk", "noise", "latents", "pending_chunk", "active"):
        assert after.get(key) is before.get(key), key  # carried as stored, not copied
    assert after.get("last_action") is not before.get("last_action")


def test_the_unvalidated_inner_loop_collects_the_same_bits(tiny):
    rollouts = []
    for validate in (True, False):
        mr, env = primed(tiny, validate=validate)
        rollouts.append(env.rollout(STEPS, mr, break_when_any_done=False))
    checked, fast = rollouts
    keys = set(checked.keys(True, True)) - {Keys.INSTRUCTION, ("next", Keys.INSTRUCTION)}
    assert all(torch.equal(checked[k], fast[k]) for k in keys)
