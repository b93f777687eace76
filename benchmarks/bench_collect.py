"""Expert-collection throughput: env steps/s through the TorchRL collector with 1 and 2 workers.

    python benchmarks/bench_collect.py [--task ButtonPress] [--frames 600] [--image-size 96]

The same collector ``retouch-rl collect`` builds (``Collector`` for 1 worker, ``MultiSyncCollector``
with one env process per worker otherwise), rendering all three views, playing the scripted
expert. Steps/s exclude the first batch (process start-up and MuJoCo compile); the start-up time
is printed apart, and the rate is taken from the third batch on (over the time since the
second arrived), so a worker running one batch ahead does not inflate it. Also prints the bytes per stored step at this image size.
"""
from __future__ import annotations

import argparse
import time

import torch

from retouch_rl.collectors.builders import CollectorConfig, EnvConfig, make_collector
from retouch_rl.data.format import step_fields
from retouch_rl.recipes.collect import round_seed
from retouch_rl.schema import VIEWS


def rate(task: str, workers: int, frames: int, image_size: int, per_worker_batch: int) -> tuple[float, float]:
    from retouch_rl.envs import expert_policy

    cfg = CollectorConfig(kind="single" if workers == 1 else "multi_sync", num_workers=workers,
                          frames_per_batch=per_worker_batch * workers,
                          worker_seeds=tuple(round_seed(0, 0, "standard", 0, w) for w in range(workers)))
    t0 = time.perf_counter()
    collector = make_collector(cfg, EnvConfig(task=task, render=True, image_size=image_size, expert_labels=True),
                               expert_policy())
    arrivals, sizes = [], []
    for batch in collector:  # arrival time of every batch; the first includes start-up
        arrivals.append(time.perf_counter())
        sizes.append(batch.numel())
        if sum(sizes[1:]) >= frames and len(sizes) >= 3:
            break
    collector.shutdown()
    startup = arrivals[0] - t0
    # steady state: batches 2.. over the time since batch 1 arrived (a worker may run one batch ahead)
    steps_per_s = sum(sizes[2:]) / (arrivals[-1] - arrivals[1])
    return steps_per_s, startup


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="ButtonPress")
    p.add_argument("--frames", type=int, default=600)
    p.add_argument("--image-size", type=int, default=96)
    p.add_argument("--batch", type=int, default=50, help="env steps per worker per collector batch")
    args = p.parse_args()
    torch.set_num_threads(1)
    rows = [(w, *rate(args.task, w, args.frames, args.image_size, args.batch)) for w in (1, 2)]
    per_step = sum(4 * (int(torch.tensor(s).prod()) if s else 1) if d == "float32" else int(torch.tensor(s).prod())
                   for s, d in step_fields(VIEWS, (args.image_size, args.image_size, 3)).values())
    print(f"{args.task}, {args.image_size} px x {len(VIEWS)} views, scripted expert, {args.frames} steps timed")
    print(f"{'workers':>8s} {'steps/s':>10s} {'start-up s':>11s}")
    for w, r, s in rows:
        print(f"{w:8d} {r:10.1f} {s:11.1f}")
    print(f"ratio 2 workers / 1 worker: {rows[1][1] / rows[0][1]:.2f}x")
    print(f"stored bytes per step (arrays only): {per_step}")


if __name__ == "__main__":
    main()
