"""Deployment speed: bf16 inference and a compiled (on CUDA: CUDA-graph captured) action expert.

| option | values | what it does |
|---|---|---|
| ``precision`` | ``auto`` \\| ``bf16`` \\| ``fp32`` | ``full_pass``/``refine`` run under bf16 autocast (``inference_dtype``); auto: bf16 on a CUDA device with bf16, else fp32 |
| ``compile`` | ``none`` \\| ``default`` \\| ``reduce-overhead`` | the FAE's two passes go through ``torch.compile`` (``CompiledPasses``); ``reduce-overhead`` also captures them as CUDA graphs on CUDA |

``ReTouchPolicy.set_inference(precision, compile)`` applies them; the outputs stay float32.

What is compiled is each of the FAE's passes of a call (``RefinementOperator.passes``): the prefix
pass (``ActionExpert.encode_prefix``) and one Euler step's velocity over the cached prefix
(``ActionExpert.cached_velocity``). The Euler loop stays the plain ``euler_sample``, so a call is one
prefix graph and ``flow_steps`` replays of the velocity graph, and both the full pass (offset 0)
and the refinements use them. Compiling per pass rather than the unrolled loop keeps each graph one
expert pass long: a quarter of the compile time of the unrolled loop (20 s against 72 s for the
tiny preset on 2 CPU cores), for nearly the same launch savings once captured (a replay per step).

Shapes are static (``dynamic=False``): the offset changes which slots carry latents (a mask over a
fixed ``S`` slots, ``build_queries``), never a token count, so every offset shares one graph. A
graph is specialised per batch size, dtype and ``latents is None`` (the offset-0 pass); torch's
recompile limit (8 per function) bounds how many batch sizes get one before it falls back to eager.

The capture uses ``torch.compile(mode="reduce-overhead")`` (CUDA-graph trees) rather than a hand
made ``torch.cuda.CUDAGraph``: the same code path compiles on CPU (inductor) and is tested there,
the static input buffers, per-shape graphs and the shared memory pool come with it, and inductor
fuses the elementwise ops between the matmuls. One ``cudagraph_mark_step_begin`` per FAE call makes
the prefix graph and its velocity replays one path of the tree; the latents (the one output read
after the next call) are cloned, since a replay overwrites its previous outputs. On CPU the capture
is skipped: ``reduce-overhead`` compiles as ``default``.
"""
from __future__ import annotations

import contextlib
from dataclasses import dataclass
from functools import cache

import torch

PRECISIONS = ("auto", "bf16", "fp32")
COMPILE_MODES = ("none", "default", "reduce-overhead")


@dataclass(frozen=True)
class InferenceOptions:
    """The deployment options of ``full_pass``/``refine`` (module table), checked on construction."""

    precision: str = "fp32"
    compile: str = "none"

    def __post_init__(self) -> None:
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision: expected one of {', '.join(PRECISIONS)}, got {self.precision!r}")
        if self.compile not in COMPILE_MODES:
            raise ValueError(f"compile: expected one of {', '.join(COMPILE_MODES)}, got {self.compile!r}")


def inference_dtype(precision: str, device: torch.device | str) -> torch.dtype | None:
    """The autocast dtype of ``precision`` on ``device``, None for float32.

    ``bf16`` is also honoured on CPU (torch autocasts bf16 there; slower than fp32, for tests);
    ``auto`` picks it only on a CUDA device that has it."""
    device = torch.device(device)
    InferenceOptions(precision=precision)
    if precision == "fp32":
        return None
    has_bf16 = device.type == "cpu" or _cuda_bf16(device.index)
    if precision == "bf16" and not has_bf16:
        raise ValueError(f"precision: bf16 requested but device {device} has no bf16 support; use precision=fp32")
    if precision == "auto" and device.type != "cuda":
        return None
    return torch.bfloat16 if has_bf16 else None


@cache
def _cuda_bf16(index: int | None) -> bool:
    if not torch.cuda.is_available():
        return False
    with torch.cuda.device(index if index is not None else torch.cuda.current_device()):
        return torch.cuda.is_bf16_supported()


def autocast(dtype: torch.dtype | None, device: torch.device):
    """bf16 autocast on ``device`` when ``dtype`` is set; a no-op context otherwise."""
    if dtype is None:
        return contextlib.nullcontext()
    return torch.autocast(device.type, dtype=dtype)


class CompiledPasses:
    """The FAE's ``encode_prefix`` and ``cached_velocity``, compiled with ``torch.compile``.

    A drop-in for the expert in ``RefinementOperator.passes`` (the same two methods). The compiled
    functions are made per device type on first use: on CUDA with ``reduce-overhead`` they are
    captured as CUDA graphs, elsewhere compiled with inductor's default mode. It pickles (and deep
    copies) as its expert and mode, recompiling where it lands (a collector worker)."""

    def __init__(self, fae: torch.nn.Module, mode: str) -> None:
        if mode not in COMPILE_MODES[1:]:
            raise ValueError(f"compile: expected default or reduce-overhead, got {mode!r}")
        self.fae, self.mode = fae, mode
        self._compiled: dict[str, tuple] = {}

    def __getstate__(self) -> dict:
        return {"fae": self.fae, "mode": self.mode}

    def __setstate__(self, state: dict) -> None:
        self.fae, self.mode, self._compiled = state["fae"], state["mode"], {}

    def captures(self, device: torch.device) -> bool:
        """Whether calls on ``device`` run as CUDA-graph replays (CUDA and ``reduce-overhead`` only)."""
        return self.mode == "reduce-overhead" and device.type == "cuda"

    def _functions(self, device: torch.device) -> tuple:
        if device.type not in self._compiled:
            mode = "reduce-overhead" if self.captures(device) else None  # None: inductor's default
            fae = self.fae

            def prefix_pass(k, v, valid, prefix):
                return fae.encode_prefix({"k": k, "v": v, "valid": valid}, prefix)

            compile_ = lambda fn: torch.compile(fn, mode=mode, dynamic=False, fullgraph=True)  # noqa: E731
            self._compiled[device.type] = (compile_(prefix_pass), compile_(fae.cached_velocity))
        return self._compiled[device.type]

    def encode_prefix(self, context, prefix: torch.Tensor):
        """``ActionExpert.encode_prefix``, compiled; the start of one FAE call."""
        prefix_pass, _ = self._functions(prefix.device)
        k, v, device = context["k"], context["v"], prefix.device.type
        if torch.is_autocast_enabled(device):
            # The full pass hands over the backbone's bf16 cache, a refinement the float32 state: in
            # the autocast dtype both share one graph (attention reads it in that dtype either way).
            dtype = torch.get_autocast_dtype(device)
            k, v = k.to(dtype), v.to(dtype)
        if not self.captures(prefix.device):
            return prefix_pass(k, v, context["valid"], prefix)
        # This call's prefix graph and its velocity replays are one generation of the CUDA-graph tree.
        torch.compiler.cudagraph_mark_step_begin()
        latents, cache = prefix_pass(k, v, context["valid"], prefix)
        return latents.clone(), cache  # the next call's replay overwrites the graph's own output

    def cached_velocity(self, cache, valid: torch.Tensor, x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """``ActionExpert.cached_velocity``, compiled (a replay per Euler step when captured)."""
        _, velocity = self._functions(x_t.device)
        return velocity(cache, valid, x_t, t)


def compiled_passes(fae: torch.nn.Module, mode: str) -> CompiledPasses | None:
    """The ``RefinementOperator.passes`` of a ``compile`` option: None (eager) for ``none``."""
    InferenceOptions(compile=mode)
    return None if mode == "none" else CompiledPasses(fae, mode)


def warm_up(policy, device: torch.device | str, batch: int = 1, offsets: tuple[int, ...] = (4,)) -> None:
    """One full pass and refinements on random inputs of ``batch`` envs, so the compile (and the
    CUDA-graph recording) happen before the first real request rather than during it."""
    from retouch_rl.modules.policy import example_inputs

    td = example_inputs(policy.cfg, batch, layout=policy.layout).to(device)
    with torch.no_grad():
        policy.full_pass(td)
        for offset in offsets:
            policy.refine(td, offset)
