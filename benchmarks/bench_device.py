"""Device speed: full pass, refinement, cycle and a training step, eager against compiled, in one run [issue 18].

    python benchmarks/bench_device.py --preset paper --device cuda            # H100: bf16, CUDA-graph capture
    python benchmarks/bench_device.py --preset small --device cpu --repeats 10   # CPU smoke run: inductor, no capture
    python benchmarks/bench_device.py --preset tiny --device cpu --repeats 5

Two deploy policies with the same weights run side by side: ``eager`` (``compile=none``) and
``compiled`` (``compile=reduce-overhead`` on CUDA, i.e. CUDA graphs of the FAE's passes; inductor's
``default`` on CPU, where there is no capture), both at ``--precision`` (``policy_compile.py``).
Each round times, for each of them in turn, a full pass, a refinement at every offset (4, 8, 12)
and a control cycle (1 full + 3 refines), so load lands on both alike; the table gives medians.
The compiled policy is warmed up first (compile, then the CUDA-graph recording); its time is a
row of its own. ``max abs diff`` compares the two policies' chunks of a full pass and of a
refinement at each offset (the same noise), and with bf16 also eager bf16 against eager fp32.
The training step is ``ReTouchLoss`` + AdamW at batch 8 under the trainer's autocast
(``training/trainer.py``; bf16 on CUDA, float32 on CPU). Peak memory: CUDA's max allocated, else
the process's peak RSS. Targets (issue 18, ``paper`` on an H100/H200): refine / full <= 0.25,
cycle <= 111 ms.
"""
from __future__ import annotations

import argparse
import copy
import os
import resource
import statistics
import time

import torch
from bench_policy import OFFSETS, fmt
from torch._dynamo.utils import counters


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _ms(fn, device: torch.device) -> float:
    sync(device)
    t0 = time.perf_counter()
    fn()
    sync(device)
    return (time.perf_counter() - t0) * 1e3


def peak_mib(device: torch.device) -> float:
    """CUDA's max allocated since the last reset, else the process's peak RSS (KiB on Linux)."""
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**20
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def inputs(cfg, device: torch.device):
    from retouch_rl.modules.policy import example_inputs
    from retouch_rl.schema import HORIZON, STATE_DIM, Keys

    td = example_inputs(cfg, 1)
    td[Keys.NOISE] = torch.randn(1, HORIZON, STATE_DIM, generator=torch.Generator().manual_seed(1))
    return td.to(device)


def policies(preset: str, device: torch.device, precision: str):
    """The eager deploy policy and its compiled copy (same weights) and the compile mode used."""
    from retouch_rl.modules.configuration import PolicyConfig
    from retouch_rl.modules.policy import ReTouchPolicy

    torch.manual_seed(0)
    eager = ReTouchPolicy(PolicyConfig.preset(preset), deploy=True).to(device).eval().set_inference(precision)
    mode = "reduce-overhead" if device.type == "cuda" else "default"
    return eager, copy.deepcopy(eager).set_inference(precision, mode), mode


def cycle(policy, td) -> None:
    policy.full_pass(td)
    for o in OFFSETS:
        policy.refine(td, o)


def chunks(policy, td) -> list[torch.Tensor]:
    """The chunks of a full pass and of a refinement at each offset, from the same inputs."""
    from retouch_rl.schema import Keys

    full = policy.full_pass(td.clone())
    return [full[Keys.CHUNK].clone()] + [policy.refine(full.clone(), o)[Keys.CHUNK].clone() for o in OFFSETS]


def max_diff(a: list[torch.Tensor], b: list[torch.Tensor]) -> float:
    return max(float((x - y).abs().max()) for x, y in zip(a, b))


def interleaved(named: dict, td, rounds: int, device: torch.device) -> dict[str, dict[str, list[float]]]:
    """Per policy, per round: ``full``, ``refine`` (mean of the offsets) and ``cycle``, in ms."""
    tds = {name: td.clone() for name in named}
    times = {name: {"full": [], "refine": [], "cycle": []} for name in named}
    for name, policy in named.items():
        cycle(policy, tds[name])  # the carried state refine reads
    for _ in range(rounds):
        for name, policy in named.items():
            t, x = times[name], tds[name]
            t["full"].append(_ms(lambda: policy.full_pass(x), device))
            t["refine"].append(statistics.mean(_ms(lambda: policy.refine(x, o), device) for o in OFFSETS))
            t["cycle"].append(_ms(lambda: cycle(policy, x), device))
    return times


def train_step(preset: str, device: torch.device, precision: str, batch: int, repeats: int) -> tuple[float, float, str]:
    """Median ms of a ReTouchLoss + AdamW step under the trainer's autocast, the peak memory, the dtype."""
    from retouch_rl.modules.configuration import PolicyConfig
    from retouch_rl.modules.policy import ReTouchPolicy, example_inputs
    from retouch_rl.objectives.policy_loss import ReTouchLoss
    from retouch_rl.training.trainer import autocast_dtype

    amp = autocast_dtype(precision if device.type == "cuda" else "fp32", device)  # the trainer has no CPU bf16
    torch.manual_seed(0)
    policy = ReTouchPolicy(PolicyConfig.preset(preset)).to(device).train()
    loss_fn = ReTouchLoss(policy, seed=0)
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-4)
    td = example_inputs(policy.cfg, batch).to(device)

    def step():
        with torch.autocast(device.type, dtype=amp or torch.float32, enabled=amp is not None):
            out = loss_fn(td)
        total = sum(v.float() for k, v in out.items() if k.startswith("loss_"))
        opt.zero_grad(set_to_none=True)
        total.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
        opt.step()

    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    step()  # the optimizer's state is allocated here
    ms = statistics.median(_ms(step, device) for _ in range(repeats))
    return ms, peak_mib(device), "bf16" if amp is not None else "fp32"


def measure(args) -> dict:
    device = torch.device(args.device)
    out = inference(args, device)  # its policies are freed before the training step's model is built
    if device.type == "cuda":
        torch.cuda.empty_cache()
    out["train"] = train_step(args.preset, device, args.precision, args.train_batch, max(1, args.repeats // 2))
    return out


def inference(args, device: torch.device) -> dict:
    """The eager and compiled policies' timings, warm-up, differences and peak memory."""
    eager, compiled, mode = policies(args.preset, device, args.precision)
    td = inputs(eager.cfg, device)
    out = {"mode": mode, "dtype": "bf16" if _bf16(args.precision, device) else "fp32"}
    with torch.no_grad():  # as the server and the collectors call it
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)
        skips = counters["inductor"]["cudagraph_skips"]
        out["warmup_s"] = _ms(lambda: [cycle(compiled, td.clone()) for _ in range(3)], device) / 1e3
        out["cudagraph_skips"] = counters["inductor"]["cudagraph_skips"] - skips
        out["times"] = interleaved({"eager": eager, "compiled": compiled}, td, args.repeats, device)
        out["inference_peak_mib"] = peak_mib(device)
        reference = chunks(eager, td)
        out["compiled_diff"] = max_diff(chunks(compiled, td), reference)
        if out["dtype"] == "bf16":
            out["bf16_diff"] = max_diff(reference, chunks(eager.set_inference("fp32"), td))
    return out


def _bf16(precision: str, device: torch.device) -> bool:
    from retouch_rl.modules.policy_compile import inference_dtype

    return inference_dtype(precision, device) is not None


def print_table(args, r: dict, load: tuple[float, float]) -> None:
    e, c = r["times"]["eager"], r["times"]["compiled"]
    paper = args.preset == "paper"
    print(f"preset={args.preset} device={args.device} ({device_name(args.device)}) precision={args.precision} "
          f"(inference {r['dtype']}) compiled={r['mode']} threads={torch.get_num_threads()} batch=1 "
          f"rounds={len(e['full'])} load_avg_1min before={load[0]:.2f} after={load[1]:.2f}")
    print("| measure | eager | compiled | compiled / eager | target |\n|---|---|---|---|---|")
    rows = [("full pass (ms, median)", "full", ""), ("refine, mean of offsets 4/8/12 (ms, median)", "refine", ""),
            ("cycle: full + 3 refines (ms, median)", "cycle", "<= 111" if paper else "")]
    for label, key, target in rows:
        a, b = statistics.median(e[key]), statistics.median(c[key])
        print(f"| {label} | {fmt(a)} | {fmt(b)} | {b / a:.3f} | {target} |")
    ratio = lambda t: statistics.median(t["refine"]) / statistics.median(t["full"])  # noqa: E731
    print(f"| refine / full (medians) | {ratio(e):.3f} | {ratio(c):.3f} | | {'<= 0.25' if paper else ''} |")
    print(f"| compile + capture warm-up, 3 cycles (s) | | {r['warmup_s']:.1f} | | |")
    if r["mode"] == "reduce-overhead":
        print(f"| compiled graphs not captured (inductor's cudagraph_skips; 0: all captured) | | {r['cudagraph_skips']} | | 0 |")
    print(f"| max abs diff, compiled vs eager chunk (rad) | | {fmt(r['compiled_diff'])} | | |")
    if "bf16_diff" in r:
        print(f"| max abs diff, eager bf16 vs fp32 chunk (rad) | {fmt(r['bf16_diff'])} | | | |")
    peak = "CUDA max allocated" if args.device.startswith("cuda") else "peak RSS"
    print(f"| inference peak memory, both policies ({peak}, MiB) | {r['inference_peak_mib']:.0f} | | | |")
    ms, mib, dtype = r["train"]
    print(f"| train step batch {args.train_batch}, {dtype} (ms, median) | {fmt(ms)} | | | |")
    print(f"| train peak memory ({peak}, MiB) | {mib:.0f} | | | |")


def device_name(device: str) -> str:
    return torch.cuda.get_device_name(torch.device(device)) if device.startswith("cuda") else "cpu"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="small", choices=("paper", "small", "tiny"))
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--precision", default="auto", choices=("auto", "bf16", "fp32"))
    ap.add_argument("--repeats", type=int, default=20, help="rounds of the inference timing (train steps: half)")
    ap.add_argument("--train-batch", type=int, default=8)
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    load0 = os.getloadavg()[0]
    result = measure(args)
    print_table(args, result, (load0, os.getloadavg()[0]))


if __name__ == "__main__":
    main()
