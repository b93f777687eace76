"""Speed of the Tactile-Patch Encoder on one CPU thread, and (``--diagnostics``) the paper's
single-head vs three-head pretraining comparison on synthetic contacts.

    python benchmarks/bench_tpe.py                       # small preset, batch 1 and 64
    python benchmarks/bench_tpe.py --preset paper --batches 1 8
    python benchmarks/bench_tpe.py --diagnostics --steps 1500

Speed: time of ``observed_tokens`` over a 10-frame window ``(B, 10, 5, 120, 3)`` (what the policy
runs every control call), best of ``--repeats`` rounds, with the cost per frame. Target: batch 1
under 2 ms, a small part of the 20 ms control step.
"""
from __future__ import annotations

import argparse
import os
import statistics
import time

import torch
from tensordict import TensorDict

from retouch_rl.layout import builtin_layout
from retouch_rl.modules.tactile_encoder import TactilePatchEncoder, TPEConfig
from retouch_rl.objectives.tactile_diagnostics import DIAGNOSTICS
from retouch_rl.objectives.tpe_pretraining import TPEPretrainConfig, TPEPretrainLoss, synthetic_contact_frames
from retouch_rl.schema import HISTORY, HORIZON


def time_call(fn, repeats: int, inner: int) -> tuple[float, float]:
    """(best, median) seconds per call over ``repeats`` rounds of ``inner`` calls."""
    for _ in range(3):
        fn()
    rounds = []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(inner):
            fn()
        rounds.append((time.perf_counter() - start) / inner)
    return min(rounds), statistics.median(rounds)


def bench_speed(preset: str, batches: list[int], repeats: int, seed: int) -> None:
    torch.manual_seed(seed)
    layout = builtin_layout()
    encoder = TactilePatchEncoder(TPEConfig.preset(preset), layout).eval()
    params = sum(p.numel() for p in encoder.parameters())
    print(f"TPE preset {preset!r}: descriptor MLP 8->{encoder.cfg.hidden}->{encoder.cfg.dim}, {params:,} parameters, "
          f"{torch.get_num_threads()} thread(s), load average {os.getloadavg()[0]:.2f}")
    print(f"{'mode':<9} {'batch':>5} {'frames':>6} {'best ms':>9} {'median ms':>9} {'us/frame':>9} {'windows/s':>10}")
    for mode, frames in (("observed", HISTORY), ("future", HORIZON)):
        for batch in batches:
            x = synthetic_contact_frames(batch * frames, layout, seed=seed).reshape(batch, frames, *encoder.frame_shape)
            fn = encoder.observed_tokens if mode == "observed" else encoder.future_tokens
            inner = max(1, 200 // batch)
            with torch.inference_mode():
                best, median = time_call(lambda: fn(x), repeats, inner)
            print(f"{mode:<9} {batch:>5} {frames:>6} {best * 1e3:>9.3f} {median * 1e3:>9.3f} "
                  f"{best * 1e6 / (batch * frames):>9.2f} {batch / best:>10.0f}")


def train_and_diagnose(cfg: TPEPretrainConfig, preset: str, steps: int, seed: int) -> dict[str, float]:
    layout = builtin_layout()
    train = synthetic_contact_frames(2048, layout, seed=seed)
    test = synthetic_contact_frames(512, layout, seed=seed + 1)
    torch.manual_seed(seed)
    loss = TPEPretrainLoss.build(TPEConfig.preset(preset), cfg, layout)
    opt = torch.optim.AdamW(loss.parameters(), lr=2e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    g = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        idx = torch.randint(len(train), (32,), generator=g)
        out = loss(TensorDict({"tactile": train[idx]}, batch_size=[32]))
        total = sum(out[k] for k in loss.out_keys)
        opt.zero_grad()
        total.backward()
        torch.nn.utils.clip_grad_norm_(loss.parameters(), 1.0)
        opt.step()
        sched.step()
    return loss.diagnostics(test)


def bench_diagnostics(preset: str, steps: int, seed: int) -> None:
    start = time.perf_counter()
    single = train_and_diagnose(TPEPretrainConfig.single_head(), preset, steps, seed)
    three = train_and_diagnose(TPEPretrainConfig(), preset, steps, seed)
    print(f"\nTPE pretraining diagnostics, synthetic contacts, preset {preset!r}, {steps} steps, batch 32, "
          f"seed {seed} ({time.perf_counter() - start:.0f} s); forces in normalized units")
    print(f"{'metric':<26} {'single-head':>12} {'three-head':>12}")
    for name in DIAGNOSTICS:
        print(f"{name:<26} {single[name]:>12.4f} {three[name]:>12.4f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="small", choices=["tiny", "small", "paper"])
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 64])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--diagnostics", action="store_true", help="also run the single vs three-head comparison")
    parser.add_argument("--steps", type=int, default=1500, help="pretraining steps per configuration")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    bench_speed(args.preset, args.batches, args.repeats, args.seed)
    if args.diagnostics:
        bench_diagnostics(args.preset, args.steps, args.seed)


if __name__ == "__main__":
    main()
