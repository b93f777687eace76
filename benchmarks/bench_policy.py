"""Policy speed: full pass vs cached refinement latency, control-cycle time, training step [issue 5].

    python benchmarks/bench_policy.py                  # small preset, 1 thread, batch 1
    python benchmarks/bench_policy.py --preset tiny --repeats 5 --train-batches 8

Prints one table. The ratio refine/full comes from the same run (target <= 0.30); a control cycle
is one full pass + three refinements (target <= 160 ms). Training-step rows report the median time
of a forward+backward+AdamW step and the peak resident memory growth during those steps. The
machine's 1-minute load average is printed: other processes on the cores inflate absolute times
(the ratio, measured in one run, is far less sensitive).
"""
from __future__ import annotations

import argparse
import os
import resource
import statistics
import time

import torch

from retouch_rl.modules.configuration import PolicyConfig
from retouch_rl.modules.policy import ReTouchPolicy, example_inputs
from retouch_rl.objectives.policy_loss import ReTouchLoss
from retouch_rl.modules.flow_matching import euler_sample
from retouch_rl.modules.refinement import build_queries, offsets_tensor
from retouch_rl.schema import REFINE_OFFSETS, Keys


def median_ms(fn, repeats: int, warmup: int = 3) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def refine_without_cache(policy: ReTouchPolicy, td, offset: int):
    """The same refinement, recomputing every expert token at every Euler step (the baseline)."""
    fae = policy.fae
    state = policy.normalize_state(td[Keys.CHUNK_STATE])
    slots = build_queries(fae.queries, td[Keys.LATENTS], offsets_tensor(offset, 1))
    step = lambda x, t: fae(td[Keys.CONTEXT], state, td[Keys.TACTILE_WINDOW], slots, x, t).velocity  # noqa: E731
    return euler_sample(step, td[Keys.NOISE], policy.cfg.flow_steps)


def bench_inference(cfg: PolicyConfig, repeats: int) -> dict[str, float]:
    policy = ReTouchPolicy(cfg, deploy=True).eval()
    td = example_inputs(cfg, 1)
    with torch.inference_mode():
        policy.full_pass(td)
        full = median_ms(lambda: policy.full_pass(td), repeats)
        refine = median_ms(lambda: policy.refine(td, 8), repeats)
        uncached = median_ms(lambda: refine_without_cache(policy, td, 8), repeats)

        def cycle():
            policy.full_pass(td)
            for o in REFINE_OFFSETS:
                policy.refine(td, o)

        cyc = median_ms(cycle, max(repeats // 2, 3))
    return {"full": full, "refine": refine, "uncached": uncached, "cycle": cyc}


def bench_train(cfg: PolicyConfig, batch: int, repeats: int) -> tuple[float, float]:
    policy = ReTouchPolicy(cfg)
    loss_fn = ReTouchLoss(policy, seed=0)
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-4)
    td = example_inputs(cfg, batch)

    def step():
        losses = loss_fn(td)
        total = sum(v for k, v in losses.items() if k.startswith("loss_"))
        opt.zero_grad(set_to_none=True)
        total.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
        opt.step()

    before = peak_rss_mb()
    ms = median_ms(step, repeats, warmup=1)
    return ms, peak_rss_mb() - before


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="small")
    ap.add_argument("--variant", default="full")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--train-batches", type=int, nargs="*", default=[8, 32])
    ap.add_argument("--train-repeats", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    cfg = PolicyConfig.preset(args.preset, variant=args.variant)
    policy = ReTouchPolicy(cfg)
    n_deploy = sum(p.numel() for k, p in policy.named_parameters() if not k.startswith(("hae.", "projector.")))
    inf = bench_inference(cfg, args.repeats)
    load = os.getloadavg()[0]
    print(f"preset={args.preset} variant={args.variant} threads={args.threads} batch=1 load_avg_1min={load:.1f} "
          f"params(train)={sum(p.numel() for p in policy.parameters()) / 1e6:.2f}M params(deploy)={n_deploy / 1e6:.2f}M")
    print(f"{'measure':<34}{'value':>12}  target")
    print(f"{'full_pass median (ms)':<34}{inf['full']:>12.2f}")
    print(f"{'refine median (ms)':<34}{inf['refine']:>12.2f}")
    print(f"{'refine without prefix cache (ms)':<34}{inf['uncached']:>12.2f}")
    print(f"{'cached / uncached refine':<34}{inf['refine'] / inf['uncached']:>12.3f}")
    print(f"{'refine / full':<34}{inf['refine'] / inf['full']:>12.3f}  <= 0.30")
    print(f"{'cycle: full + 3 refines (ms)':<34}{inf['cycle']:>12.2f}  <= 160")
    for b in args.train_batches:
        ms, mem = bench_train(cfg, b, args.train_repeats)
        print(f"{f'train step batch {b} (ms)':<34}{ms:>12.1f}")
        print(f"{f'train peak RSS growth batch {b} (MB)':<34}{mem:>12.1f}")


if __name__ == "__main__":
    main()
