"""Training throughput of `retouch-rl train` (stage 2) and `pretrain_tpe` (stage 1) on CPU.

For each preset: optimizer steps/s, samples/s, the share of step time spent loading data (must
stay under 10%), and the peak RSS of the process, from the real recipe on a generated dataset.

    python benchmarks/bench_train.py                 # small and tiny, 1 thread
    python benchmarks/bench_train.py --threads 2 --steps 30

Each measurement runs in its own process, so its peak RSS is its own.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch
from omegaconf import OmegaConf

from retouch_rl.data.synthetic import write_synthetic_dataset
from retouch_rl.modules.configuration import PolicyConfig

ROOT = Path(__file__).resolve().parents[1]


def base_cfg(data_dir: Path, out_dir: Path, steps: int, batch_size: int) -> dict:
    return dict(data={"dir": str(data_dir), "augment": OmegaConf.to_container(OmegaConf.load(ROOT / "configs/data/default.yaml").augment)},
                optim=OmegaConf.to_container(OmegaConf.load(ROOT / "configs/optim/small.yaml")), logger={"backends": []},
                seed=0, device="cpu", precision="auto", steps=steps, batch_size=batch_size, tasks=None,
                log_every=max(1, steps // 2), ckpt_every=0, eval_every=0, eval_batches=1, progress=False, resume=False,
                out_dir=str(out_dir))


def run_train(preset: str, data_dir: Path, out: Path, steps: int, batch_size: int) -> dict:
    from retouch_rl.recipes import train

    model = PolicyConfig.preset(preset).to_dict()
    cfg = OmegaConf.create({**base_cfg(data_dir, out, steps, batch_size), "model": model, "variant": {"name": "full"},
                            "tpe_init": None, "freeze_tpe_steps": 0, "ema": {"enabled": False, "decay": 0.999},
                            "find_unused_parameters": False, "check_ranks_every": 0})
    train.main(cfg)
    return final_metrics(out)


def run_pretrain(preset: str, data_dir: Path, out: Path, steps: int, batch_size: int) -> dict:
    from retouch_rl.recipes import pretrain_tpe

    cfg = OmegaConf.create({**base_cfg(data_dir, out, steps, batch_size), "model": PolicyConfig.preset(preset).to_dict(), "check_ranks_every": 0,
                            "pretrain_tpe_loss": OmegaConf.to_container(OmegaConf.load(ROOT / "configs/pretrain_tpe_loss/three_head.yaml")),
                            "frames": {"history": 2, "future": 2}})
    pretrain_tpe.main(cfg)
    return final_metrics(out)


def final_metrics(out: Path) -> dict:
    ckpt = torch.load(out / "checkpoints" / "final.pt", weights_only=True)
    return {k: float(v[-1, 1]) for k, v in ckpt["history"].items() if k.startswith("time/")}


def one(stage: str, preset: str, steps: int, batch_size: int, threads: int, tmp: Path) -> dict:
    """One (stage, preset) measurement in this process; peak RSS is this process's own."""
    torch.set_num_threads(threads)
    size = PolicyConfig.preset(preset).image_size
    data_dir = tmp / f"demos_{size}"
    if not data_dir.exists():
        write_synthetic_dataset(data_dir, num_episodes=12, min_length=60, max_length=120, image_size=size, seed=0)
    fn = run_train if stage == "train" else run_pretrain
    t0 = time.perf_counter()
    m = fn(preset, data_dir, tmp / f"{stage}_{preset}", steps, batch_size)
    m["wall_s"] = time.perf_counter() - t0
    m["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux
    return m


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", nargs="+", default=["small", "tiny"])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--batch-size", type=int, default=8, help="stage 2 (paper: 8); stage 1 uses 32")
    ap.add_argument("--one", nargs=3, metavar=("STAGE", "PRESET", "DIR"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:  # child process: print one JSON line
        stage, preset, tmp = args.one
        bs = args.batch_size if stage == "train" else 32
        print("RESULT " + json.dumps(one(stage, preset, args.steps, bs, args.threads, Path(tmp))))
        return
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for preset in args.presets:
            for stage in ("train", "pretrain_tpe"):
                cmd = [sys.executable, __file__, "--one", stage, preset, tmp, "--threads", str(args.threads),
                       "--steps", str(args.steps), "--batch-size", str(args.batch_size)]
                out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
                m = json.loads(out.split("RESULT ", 1)[1])
                rows.append((stage, preset, args.batch_size if stage == "train" else 32, m))
    load = os.getloadavg()[0]
    print(f"\nthreads={args.threads}, steps={args.steps} (metrics: mean of the second half), load average {load:.1f}")
    print(f"{'stage':<13} {'preset':<6} {'batch':>5} {'steps/s':>8} {'samples/s':>10} {'data %':>7} {'peak RSS MiB':>13} {'wall s':>7}")
    for stage, preset, bs, m in rows:
        print(f"{stage:<13} {preset:<6} {bs:>5} {m['time/steps_per_s']:>8.2f} {m['time/samples_per_s']:>10.1f} "
              f"{100 * m['time/data_share']:>7.2f} {m['peak_rss_mib']:>13.0f} {m['wall_s']:>7.1f}")


if __name__ == "__main__":
    main()
