"""MultiRatePolicy on the real `tiny` ReTouchPolicy: which envs get which call, and state hygiene."""
import pytest
import torch

from retouch_rl.collectors.latency import LatencyConfig
from retouch_rl.collectors.multirate_policy import MultiRatePolicy
from retouch_rl.modules.configuration import PolicyConfig
from retouch_rl.modules.policy import ReTouchPolicy
from retouch_rl.schema import VIEWS, Keys

ZERO = LatencyConfig.preset("zero")


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    return ReTouchPolicy(PolicyConfig.preset("tiny")).eval()


def observation(mr, batch, seed=0):
    """A primed step TensorDict with random observations for ``batch`` envs."""
    g = torch.Generator().manual_seed(seed)
    td = mr.state_spec().expand(batch).zero()
    td.set(Keys.PROPRIO, torch.randn(batch, 18, generator=g))
    td.set(Keys.TACTILE_WINDOW, torch.rand(batch, 10, 5, 120, 3, generator=g))
    td.set(Keys.TASK_ID, torch.zeros(batch, dtype=torch.long))
    for v in VIEWS:
        td.set((Keys.IMAGES, v), torch.randint(0, 255, (batch, 32, 32, 3), dtype=torch.uint8, generator=g))
    td.set(Keys.INSTRUCTION, ["press the button"] * batch)
    return td


def new_obs(td, seed):
    """Same state, fresh tactile window (what the next env step would bring)."""
    g = torch.Generator().manual_seed(seed)
    return td.set(Keys.TACTILE_WINDOW, torch.rand(td.batch_size[0], 10, 5, 120, 3, generator=g))


def reset_rows(td, mask):
    """What the TensorDictPrimer does on a partial reset: zero the carried state of ``mask`` envs."""
    state = td.get(Keys.POLICY)
    zero = state.apply(lambda x: torch.where(mask.view(-1, *[1] * (x.ndim - 1)), torch.zeros_like(x), x))
    return td.set(Keys.POLICY, zero)


def test_full_pass_runs_only_on_envs_that_start_a_chunk_and_matches_a_direct_call(tiny):
    mr = MultiRatePolicy(tiny, "blocking", latency=ZERO)
    td = observation(mr, 3)
    for t in range(6):
        td = mr(new_obs(td, t))
    before = td.get(Keys.POLICY).clone()
    td = mr(reset_rows(new_obs(td, 99), torch.tensor([False, True, False])))
    after = td.get(Keys.POLICY)
    for i in (0, 2):  # still mid-chunk: chunk and its noise untouched
        assert torch.equal(after["chunk"][i], before["chunk"][i])
        assert torch.equal(after["noise"][i], before["noise"][i])
    assert not torch.equal(after["noise"][1], before["noise"][1])  # a new chunk, new noise
    assert after["phase"].tolist() == [7, 1, 7]
    direct = td[1:2].exclude(Keys.POLICY).set(Keys.NOISE, after["noise"][1:2].clone())
    direct = tiny.full_pass(direct)
    torch.testing.assert_close(after["chunk"][1:2], direct.get(Keys.CHUNK), rtol=1e-5, atol=1e-5)


def test_refine_runs_at_each_offset_and_its_chunk_is_the_one_executed(tiny):
    mr = MultiRatePolicy(tiny, "blocking", latency=ZERO)
    td = observation(mr, 2)
    for t in range(4):
        td = mr(new_obs(td, t))
    state = td.get(Keys.POLICY).clone()
    td = mr(new_obs(td, 50))  # phase 4: refine
    direct = td.exclude(Keys.POLICY).set(Keys.POLICY, state.clone())
    direct = tiny.refine(direct, 4)
    torch.testing.assert_close(td.get(Keys.CHUNK), direct.get(Keys.CHUNK), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(td.get(Keys.ACTION), direct.get(Keys.CHUNK)[:, 4], rtol=1e-5, atol=1e-5)
    assert not torch.equal(td.get(Keys.LATENTS), state["latents"])


def test_fixed_latents_keeps_the_offset_zero_latents(tiny):
    mr = MultiRatePolicy(tiny, "fixed_latents", latency=ZERO)
    td = mr(observation(mr, 2))
    latents = td.get(Keys.LATENTS).clone()
    chunk = td.get(Keys.CHUNK).clone()
    for t in range(12):
        td = mr(new_obs(td, t))
    assert torch.equal(td.get(Keys.LATENTS), latents)
    assert not torch.equal(td.get(Keys.CHUNK), chunk)  # actions were regenerated


def test_state_is_written_out_of_place(tiny):
    mr = MultiRatePolicy(tiny, "nonblocking", latency=LatencyConfig.preset("paper"))
    td = observation(mr, 2)
    steps = []
    for t in range(20):
        td = mr(new_obs(td, t))
        steps.append((td.get(Keys.POLICY), td.get(Keys.POLICY).clone()))
        td = td.clone(recurse=False)  # a new step td sharing tensors, as step_mdp makes one
    for live, snapshot in steps:
        assert (live == snapshot).all()


def test_unbatched_tensordict_gets_one_env(tiny):
    mr = MultiRatePolicy(tiny, "blocking", latency=ZERO)
    td = observation(mr, 1)[0]
    td = mr(td)
    assert td.get(Keys.ACTION).shape == (18,) and int(td.get(Keys.PHASE)) == 1


def test_variant_without_latents_cannot_run_fixed_latents():
    policy = ReTouchPolicy(PolicyConfig.preset("tiny", variant="no_future_tactile"))
    with pytest.raises(ValueError, match="no_future_tactile"):
        MultiRatePolicy(policy, "fixed_latents")
    MultiRatePolicy(policy, "blocking")


def test_same_seed_gives_the_same_actions(tiny):
    def run(seed):
        mr = MultiRatePolicy(tiny, "blocking", latency=LatencyConfig.preset("paper"), seed=seed)
        td, actions = observation(mr, 2), []
        for t in range(24):
            td = mr(new_obs(td, t))
            actions.append(td.get(Keys.ACTION))
        return torch.stack(actions)

    assert torch.equal(run(3), run(3))
    assert not torch.equal(run(3), run(4))
