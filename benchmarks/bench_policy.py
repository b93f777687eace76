"""Policy speed: full pass, cached refinement and the control cycle, timed interleaved [issues 5, 20].

    python benchmarks/bench_policy.py                      # small preset, 1 thread, batch 1
    python benchmarks/bench_policy.py --baseline HEAD~1    # the same measurement of another commit, same run
    python benchmarks/bench_policy.py --preset tiny --rounds 20 --train-batches 8

Each round times, one after the other, a full pass, a refinement at every offset (4, 8, 12) and a
control cycle (1 full + 3 refines), so a burst of load on the machine lands on all of them alike;
the table gives the minimum and the median over the rounds, and the 1-minute load average before
and after. Targets (issue 20): cycle <= 160 ms, refine / full <= 0.20 (ratio of medians), on
``small`` at 1 thread. The cached refinement is also checked against an uncached recomputation of
every expert token at every Euler step (max abs difference <= 1e-5).

``--baseline <git ref>`` exports that ref's package and runs this same script against it in
subprocesses, alternating blocks of rounds with the current tree's (``baseline.py``), and prints
both side by side with the ratio after / before. Training-step rows (``--train-batches``)
report the median forward+backward+AdamW step and the peak resident memory growth.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import time

from baseline import alternate, package_path

OFFSETS = (4, 8, 12)  # the refinement offsets of a 16-step chunk


def _ms(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return (time.perf_counter() - t0) * 1e3


def interleaved(preset: str, variant: str, rounds: int, warmup: int = 3) -> dict[str, list[float]]:
    """Per round: ``full``, ``refine`` (the mean of the three offsets) and ``cycle``, in ms."""
    import torch

    from retouch_rl.modules.configuration import PolicyConfig
    from retouch_rl.modules.policy import ReTouchPolicy, example_inputs

    torch.manual_seed(0)
    cfg = PolicyConfig.preset(preset, variant=variant)
    policy = ReTouchPolicy(cfg, deploy=True).eval()
    td = example_inputs(cfg, 1)

    def cycle():
        policy.full_pass(td)
        for o in OFFSETS:
            policy.refine(td, o)

    times = {"full": [], "refine": [], "cycle": []}
    with torch.inference_mode():
        for _ in range(warmup):
            cycle()
        for _ in range(rounds):
            times["full"].append(_ms(lambda: policy.full_pass(td)))
            times["refine"].append(statistics.mean(_ms(lambda: policy.refine(td, o)) for o in OFFSETS))
            times["cycle"].append(_ms(cycle))
    return times


def cache_error(preset: str, variant: str) -> float:
    """Max abs difference of the cached refinement from recomputing every expert token per Euler step."""
    import torch

    from retouch_rl.modules.configuration import PolicyConfig
    from retouch_rl.modules.flow_matching import euler_sample
    from retouch_rl.modules.policy import ReTouchPolicy, example_inputs
    from retouch_rl.modules.refinement import build_queries, offsets_tensor
    from retouch_rl.schema import Keys

    torch.manual_seed(0)
    cfg = PolicyConfig.preset(preset, variant=variant)
    policy = ReTouchPolicy(cfg, deploy=True).eval()
    td = example_inputs(cfg, 1)
    with torch.inference_mode():
        policy.full_pass(td)
        prev = td[Keys.LATENTS].clone()
        fae, state = policy.fae, policy.normalize_state(td[Keys.CHUNK_STATE])
        slots = build_queries(fae.queries, prev, offsets_tensor(8, 1))
        velocity = lambda x, t: fae(td[Keys.CONTEXT], state, td[Keys.TACTILE_WINDOW], slots, x, t).velocity  # noqa: E731
        uncached = policy.denormalize_actions(euler_sample(velocity, td[Keys.NOISE], cfg.flow_steps), td[Keys.CHUNK_STATE])
        cached = policy.refine(td, 8)[Keys.CHUNK]
    return float((cached - uncached).abs().max())


def train_step(preset: str, variant: str, batch: int, repeats: int) -> tuple[float, float]:
    import torch

    from retouch_rl.modules.configuration import PolicyConfig
    from retouch_rl.modules.policy import ReTouchPolicy, example_inputs
    from retouch_rl.objectives.policy_loss import ReTouchLoss

    policy = ReTouchPolicy(PolicyConfig.preset(preset, variant=variant))
    loss_fn = ReTouchLoss(policy, seed=0)
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-4)
    td = example_inputs(policy.cfg, batch)

    def step():
        total = sum(v for k, v in loss_fn(td).items() if k.startswith("loss_"))
        opt.zero_grad(set_to_none=True)
        total.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
        opt.step()

    step()
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    ms = statistics.median(_ms(step) for _ in range(repeats))
    return ms, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 - before


# ---- one tree's figures, in this process or a subprocess -------------------------------------------
def measure(args) -> dict:
    import torch

    torch.set_num_threads(args.threads)
    out = {"package": package_path(), "times": interleaved(args.preset, args.variant, args.rounds),
           "cache_error": cache_error(args.preset, args.variant)}
    out["train"] = {b: train_step(args.preset, args.variant, b, args.train_repeats) for b in args.train_batches}
    return out


def merge(parts: list[dict]) -> dict:
    out = {"times": {k: [v for p in parts for v in p["times"][k]] for k in parts[0]["times"]},
           "cache_error": max(p["cache_error"] for p in parts), "train": {}}
    for b in parts[0]["train"]:
        out["train"][b] = [statistics.median(p["train"][b][i] for p in parts) for i in (0, 1)]
    return out


def side_by_side(args, blocks: int = 4) -> tuple[dict, dict]:
    """The current tree and ``args.baseline``, alternating ``blocks`` subprocess runs of each."""
    flags = ["--json", "--preset", args.preset, "--variant", args.variant, "--threads", str(args.threads),
             "--rounds", str(max(1, args.rounds // blocks)), "--train-batches", *map(str, args.train_batches),
             "--train-repeats", str(args.train_repeats)]
    now, before = alternate(__file__, args.baseline, flags, blocks)
    return merge(now), merge(before)


# ---- the table ----------------------------------------------------------------------------------
ROWS = (("full pass (ms)", "full", ""), ("refine, mean of offsets 4/8/12 (ms)", "refine", ""),
        ("cycle: full + 3 refines (ms)", "cycle", "<= 160"))


def columns(result: dict) -> list[tuple[str, float, float, str]]:
    t = result["times"]
    rows = [(label, min(t[k]), statistics.median(t[k]), target) for label, k, target in ROWS]
    ratio = statistics.median(t["refine"]) / statistics.median(t["full"])
    rows.append(("refine / full (medians)", ratio, ratio, "<= 0.20"))
    rows.append(("cached vs uncached refine, max abs diff", result["cache_error"], result["cache_error"], "<= 1e-5"))
    for b, (ms, mem) in result["train"].items():
        rows.append((f"train step batch {b} (ms, median)", ms, ms, ""))
        rows.append((f"train peak RSS growth batch {b} (MB)", mem, mem, ""))
    return rows


def fmt(x: float) -> str:
    if x == 0:
        return "0"
    return f"{x:.2e}" if abs(x) < 1e-3 else f"{x:.3f}" if abs(x) < 10 else f"{x:.1f}"


def print_table(args, now: dict, before: dict | None, load: tuple[float, float]) -> None:
    n = len(now["times"]["full"])
    print(f"preset={args.preset} variant={args.variant} threads={args.threads} batch=1 rounds={n} "
          f"load_avg_1min before={load[0]:.2f} after={load[1]:.2f}")
    if before is None:
        print("| measure | min | median | target |\n|---|---|---|---|")
        for label, lo, med, target in columns(now):
            print(f"| {label} | {fmt(lo)} | {fmt(med)} | {target} |")
        return
    print(f"| measure | {args.baseline} min | median | this tree min | median | after / before (median) | target |")
    print("|---|---|---|---|---|---|---|")
    for (label, lo, med, target), (_, blo, bmed, _) in zip(columns(now), columns(before)):
        ratio = f"{med / bmed:.3f}" if bmed else ""
        print(f"| {label} | {fmt(blo)} | {fmt(bmed)} | {fmt(lo)} | {fmt(med)} | {ratio} | {target} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="small")
    ap.add_argument("--variant", default="full")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--rounds", type=int, default=40)
    ap.add_argument("--baseline", default=None, help="a git ref to measure side by side, in the same run")
    ap.add_argument("--train-batches", type=int, nargs="*", default=[8, 32])
    ap.add_argument("--train-repeats", type=int, default=3)
    ap.add_argument("--json", action="store_true", help=argparse.SUPPRESS)  # one tree's raw figures
    args = ap.parse_args()
    if args.json:
        print(json.dumps(measure(args)))
        return
    load0 = os.getloadavg()[0]
    if args.baseline:
        now, before = side_by_side(args)
    else:
        now, before = measure(args), None
    print_table(args, now, before, (load0, os.getloadavg()[0]))


if __name__ == "__main__":
    main()
