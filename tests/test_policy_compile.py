"""Deployment speed options (``policy_compile.py``): the compiled FAE equals the eager one, bf16
inference stays close to float32 and returns float32, and bad option values fail in one line."""
import copy

import pytest
import torch
from torch._dynamo.utils import counters

from retouch_rl.collectors.multirate_policy import MultiRatePolicy
from retouch_rl.modules.configuration import PolicyConfig
from retouch_rl.modules.policy import ReTouchPolicy, example_inputs
from retouch_rl.modules.policy_compile import CompiledPasses, InferenceOptions, inference_dtype
from retouch_rl.schema import HORIZON, STATE_DIM, Keys

OFFSETS = (4, 8, 12)


def tiny_policy() -> ReTouchPolicy:
    torch.manual_seed(0)
    return ReTouchPolicy(PolicyConfig.preset("tiny"), deploy=True).eval()


def inputs(policy: ReTouchPolicy, batch: int = 2):
    td = example_inputs(policy.cfg, batch, seed=1)
    td[Keys.NOISE] = torch.randn(batch, HORIZON, STATE_DIM, generator=torch.Generator().manual_seed(2))
    return td


@torch.no_grad()
def cycle(policy: ReTouchPolicy, td) -> list:
    """Chunk, latents (and the full pass's context) of a full pass and a refinement at each offset."""
    full = policy.full_pass(td.clone())
    outs = [full[Keys.CHUNK], full[Keys.LATENTS], full[Keys.CONTEXT]["k"]]
    for offset in OFFSETS:
        refined = policy.refine(full.clone(), offset)
        outs += [refined[Keys.CHUNK], refined[Keys.LATENTS]]
    return outs


@pytest.fixture(scope="module")
def eager_and_compiled():
    """One eager cycle and the same policy's compiled cycle (inductor on CPU: one compile per pass)."""
    policy = tiny_policy()
    td = inputs(policy)
    eager = cycle(policy, td)
    policy.set_inference("fp32", "default")
    before = counters["stats"]["unique_graphs"]
    compiled = cycle(policy, td)
    return policy, eager, compiled, counters["stats"]["unique_graphs"] - before


def test_compiled_refinement_equals_eager_on_cpu(eager_and_compiled):
    policy, eager, compiled, graphs = eager_and_compiled
    assert graphs == 2  # the prefix pass and the velocity: shared by offset 0 and every refinement offset
    passes = policy.refinement_operator().passes
    assert isinstance(passes, CompiledPasses) and "cpu" in passes._compiled  # the compiled functions ran
    assert not passes.captures(torch.device("cpu"))  # no CUDA-graph capture on CPU
    for e, c in zip(eager, compiled):
        assert c.dtype == torch.float32
        torch.testing.assert_close(c, e, rtol=1e-5, atol=1e-5)


def test_compiled_policy_keeps_its_graphs_for_the_same_options_and_copies_without_them(eager_and_compiled):
    policy = eager_and_compiled[0]
    passes = policy.refinement_operator().passes
    policy.set_inference("fp32", "default")
    assert policy.refinement_operator().passes is passes
    policy.set_keys(proprio=Keys.PROPRIO)  # rebuilt steps keep the compiled passes
    assert policy.refinement_operator().passes is passes
    clone = copy.deepcopy(policy)  # as a collector worker gets it: recompiles where it runs
    copied = clone.refinement_operator().passes
    assert isinstance(copied, CompiledPasses) and copied.mode == "default" and copied._compiled == {}
    assert copied.fae is clone.fae


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA-graph capture needs a CUDA device; CPU compiles only")
def test_captured_refinement_equals_eager_within_bf16_on_cuda():
    policy = tiny_policy().cuda().set_inference("bf16")
    td = inputs(policy).to("cuda")
    eager = cycle(policy, td)
    policy.set_inference("bf16", "reduce-overhead")
    assert policy.refinement_operator().passes.captures(torch.device("cuda"))
    skips = counters["inductor"]["cudagraph_skips"]
    for _ in range(3):  # warm-up, recording, then replays
        captured = cycle(policy, td)
    assert counters["inductor"]["cudagraph_skips"] == skips  # every compiled pass was captured
    for e, c in zip(eager, captured):
        assert c.dtype == torch.float32
        torch.testing.assert_close(c, e, rtol=2e-2, atol=2e-2)


def test_bf16_inference_on_cpu_is_close_to_fp32_and_returns_float32():
    policy = tiny_policy()
    td = inputs(policy)
    fp32 = cycle(policy, td)
    bf16 = cycle(policy.set_inference("bf16"), td)
    for a, b in zip(fp32, bf16):
        assert b.dtype == torch.float32
        torch.testing.assert_close(b, a, rtol=0.05, atol=0.05)
    assert any(not torch.equal(a, b) for a, b in zip(fp32, bf16))  # it did run in bf16


def test_auto_precision_is_float32_on_cpu():
    assert inference_dtype("auto", "cpu") is None
    assert inference_dtype("bf16", "cpu") is torch.bfloat16
    assert inference_dtype("fp32", "cpu") is None


def test_multirate_policy_sets_the_wrapped_policys_inference():
    policy = tiny_policy()
    MultiRatePolicy(policy, inference={"precision": "bf16"})
    assert policy.inference == InferenceOptions("bf16", "none")
    with pytest.raises(ValueError, match=r"^inference: unknown fields \['dtype'\]"):
        MultiRatePolicy(policy, inference={"dtype": "bf16"})


@pytest.mark.parametrize("options, field", [({"precision": "fp16"}, "precision"), ({"compile": "max-autotune"}, "compile"),
                                            ({"compile": "yes"}, "compile")])
def test_bad_option_fails_in_one_line_naming_the_field(options, field):
    with pytest.raises(ValueError) as err:
        tiny_policy().set_inference(**options)
    message = str(err.value)
    assert message.startswith(f"{field}: expected one of ") and "\n" not in message
    with pytest.raises(ValueError, match=f"^{field}: "):
        InferenceOptions(**options)


def test_server_sets_the_options_and_compiles_before_serving():
    from retouch_rl.runtime import PolicyServer

    policy = tiny_policy()
    server = PolicyServer(policy, inference=InferenceOptions("fp32", "default"))
    try:
        assert policy.inference.compile == "default"
        assert "cpu" in policy.refinement_operator().passes._compiled  # warmed up, before any request
    finally:
        server.stop()
