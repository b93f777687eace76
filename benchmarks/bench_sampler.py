"""Window-sampler throughput vs what a `small` training step consumes, bytes/step, and peak RSS.

    python benchmarks/bench_sampler.py                  # sampler (1 thread) vs small train step
    python benchmarks/bench_sampler.py --big-gib 4.5    # + a > 4 GiB dataset: peak RSS while sampling

Sampler: windows/s at batch 32 on one core (``torch.set_num_threads(1)``), with and without the
SPEC 6 augmentation, on a generated dataset with 96 px images (the `small` preset's input size).
Training: optimizer steps/s of ``ReTouchLoss`` on the `small` ``ReTouchPolicy`` at the train
recipe's default batch (8) on ``--train-threads`` threads; it consumes ``batch * steps/s``
windows/s. The ratio of the two is printed from the same run (target >= 10x).
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from retouch_rl.data import DemoDataset, make_window_loader, write_synthetic_dataset


def sampler_rate(ds: DemoDataset, augment: bool, batches: int, batch_size: int = 32) -> float:
    torch.set_num_threads(1)
    loader = make_window_loader(ds, batch_size=batch_size, augment=augment, seed=0)
    it = loader.batches(0)
    next(it)  # warm the page cache of the first files and torch's kernels
    t0 = time.perf_counter()
    for _ in range(batches):
        next(it)
    return batches * batch_size / (time.perf_counter() - t0)


def train_rate(ds: DemoDataset, threads: int, steps: int, batch_size: int) -> float | None:
    try:
        from retouch_rl.modules.configuration import PolicyConfig
        from retouch_rl.modules.policy import ReTouchPolicy
        from retouch_rl.objectives.policy_loss import ReTouchLoss
    except ImportError as e:  # the policy issue has not landed in this checkout
        print(f"(no small policy to time: {e})")
        return None
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    policy = ReTouchPolicy(PolicyConfig.preset("small"), layout=ds.layout)
    policy.set_normalization(ds.stats)
    loss = ReTouchLoss(policy)
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-4)
    loader = make_window_loader(ds, batch_size=batch_size, augment=True, seed=1)
    batches = [loader.get_batch(k) for k in range(steps + 1)]  # data time excluded: model time only

    def step(td):
        out = loss(td)
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        opt.zero_grad(set_to_none=True)
        total.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
        opt.step()

    step(batches[0])
    t0 = time.perf_counter()
    for td in batches[1:]:
        step(td)
    return steps / (time.perf_counter() - t0)


def big_rss(gib: float, batches: int) -> None:
    """Write a > ``gib`` GiB dataset, then sample from it in a fresh process and report its RSS."""
    with tempfile.TemporaryDirectory(prefix="bench_sampler_big_") as tmp:
        root = Path(tmp) / "big"
        steps_needed = int(gib * 2**30 / 90_400) + 1  # ~90.4 kB per step at 96 px
        n_eps = steps_needed // 300 + 1
        t0 = time.perf_counter()
        ds = write_synthetic_dataset(root, num_episodes=n_eps, image_size=96, min_length=300, max_length=300)
        print(f"wrote {ds.bytes_on_disk() / 2**30:.2f} GiB ({len(ds)} episodes, {ds.num_steps} steps) in {time.perf_counter() - t0:.0f} s")
        code = (
            "import sys, time, torch; torch.set_num_threads(1)\n"
            "from retouch_rl.data import DemoDataset, make_window_loader\n"
            "ds = DemoDataset(sys.argv[1]); it = make_window_loader(ds, batch_size=32, augment=True).batches(0)\n"
            "t = time.perf_counter()\n"
            "for _ in range(int(sys.argv[2])): next(it)\n"
            "rate = int(sys.argv[2]) * 32 / (time.perf_counter() - t)\n"
            "st = dict(l.split(':', 1) for l in open('/proc/self/status') if l.startswith(('VmHWM', 'RssAnon', 'RssFile')))\n"
            "print(f\"{rate:.0f} windows/s; peak RSS (VmHWM) {st['VmHWM'].strip()}, anon {st['RssAnon'].strip()}, file-backed {st['RssFile'].strip()}\")\n"
        )
        out = subprocess.run([sys.executable, "-c", code, str(root), str(batches)], capture_output=True, text=True, check=True)
        print(f"sampling {batches} batches of 32 from it: {out.stdout.strip()}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batches", type=int, default=40)
    p.add_argument("--train-steps", type=int, default=5)
    p.add_argument("--train-threads", type=int, default=2)
    p.add_argument("--train-batch", type=int, default=8)
    p.add_argument("--big-gib", type=float, default=0.0, help="also build a dataset this large and report peak RSS")
    args = p.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench_sampler_") as tmp:
        ds = write_synthetic_dataset(Path(tmp) / "d", num_episodes=21, image_size=96, min_length=100, max_length=200)
        plain = sampler_rate(ds, False, args.batches)
        aug = sampler_rate(ds, True, args.batches)
        train = train_rate(ds, args.train_threads, args.train_steps, args.train_batch)
        print(f"dataset: {len(ds)} episodes, {ds.num_steps} steps, 96 px x 3 views, {ds.bytes_on_disk() / ds.num_steps:.0f} bytes/step on disk")
        print(f"{'measure':44s} {'value':>12s}")
        print(f"{'sampler windows/s, batch 32, no augmentation':44s} {plain:12.0f}")
        print(f"{'sampler windows/s, batch 32, augmentation':44s} {aug:12.0f}")
        if train is not None:
            used = train * args.train_batch
            print(f"{f'small train steps/s (batch {args.train_batch}, {args.train_threads} threads)':44s} {train:12.2f}")
            print(f"{'windows/s a small train step consumes':44s} {used:12.1f}")
            print(f"{'ratio sampler (augmented) / consumption':44s} {aug / used:11.1f}x")
    if args.big_gib > 0:
        big_rss(args.big_gib, args.batches * 5)


if __name__ == "__main__":
    main()
