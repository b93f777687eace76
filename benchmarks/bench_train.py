"""Training throughput of `retouch-rl train` (stage 2) and `pretrain_tpe` (stage 1) on CPU.

For each preset: optimizer steps/s, samples/s, the share of step time spent loading data (must
stay under 10%), and the peak RSS of the process, from the real recipe on a generated dataset.

    python benchmarks/bench_train.py                 # small and tiny, 1 thread
    python benchmarks/bench_train.py --threads 2 --steps 30
    python benchmarks/bench_train.py --presets small --model image_size=64 patch_size=16   # the quickstart's shape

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
import yaml
from omegaconf import OmegaConf

from retouch_rl.data.synthetic import write_synthetic_dataset
from retouch_rl.modules.configuration import PolicyConfig


def recipe_cfg(recipe: str, model: dict, data_dir: Path, out_dir: Path, steps: int, batch_size: int):
    """The recipe's own Hydra config (so a new key never breaks the benchmark), sized for timing:
    no augmentation change, no evaluation, no checkpoint but the final one, no logger."""
    from hydra import compose, initialize_config_module

    with initialize_config_module("retouch_rl.configs", version_base="1.3"):
        cfg = compose(recipe, overrides=[f"data.dir={data_dir}", f"out_dir={out_dir}", f"steps={steps}",
                                         f"batch_size={batch_size}", "device=cpu", "logger=none", "progress=false",
                                         "optim=small", f"log_every={max(1, steps // 2)}", "ckpt_every=0",
                                         "eval_every=0", "eval_batches=1", "seed=0"])
    cfg.model = OmegaConf.create(model)
    return cfg


def model_config(preset: str, overrides: list[str]) -> dict:
    """The preset's PolicyConfig fields with ``KEY=VALUE`` overrides (YAML values)."""
    model = PolicyConfig.preset(preset).to_dict()
    for item in overrides:
        key, _, value = item.partition("=")
        if key not in model:
            raise ValueError(f"--model: {key!r} is not a PolicyConfig field; valid: {sorted(model)}")
        model[key] = yaml.safe_load(value)
    return PolicyConfig.from_dict(model).to_dict()


def run_train(model: dict, data_dir: Path, out: Path, steps: int, batch_size: int) -> dict:
    from retouch_rl.recipes import train

    cfg = recipe_cfg("train", model, data_dir, out, steps, batch_size)
    cfg.tpe_init, cfg.freeze_tpe_steps = None, 0
    train.main(cfg)
    return final_metrics(out)


def run_pretrain(model: dict, data_dir: Path, out: Path, steps: int, batch_size: int) -> dict:
    from retouch_rl.recipes import pretrain_tpe

    pretrain_tpe.main(recipe_cfg("pretrain_tpe", model, data_dir, out, steps, batch_size))
    return final_metrics(out)


def final_metrics(out: Path) -> dict:
    ckpt = torch.load(out / "checkpoints" / "final.pt", weights_only=True)
    return {k: float(v[-1, 1]) for k, v in ckpt["history"].items() if k.startswith("time/")}


def one(stage: str, preset: str, steps: int, batch_size: int, threads: int, tmp: Path, overrides: list[str]) -> dict:
    """One (stage, preset) measurement in this process; peak RSS is this process's own."""
    torch.set_num_threads(threads)
    model = model_config(preset, overrides)
    size = model["image_size"]
    data_dir = tmp / f"demos_{size}"
    if not data_dir.exists():
        write_synthetic_dataset(data_dir, num_episodes=12, min_length=60, max_length=120, image_size=size, seed=0)
    fn = run_train if stage == "train" else run_pretrain
    t0 = time.perf_counter()
    m = fn(model, data_dir, tmp / f"{stage}_{preset}", steps, batch_size)
    m["wall_s"] = time.perf_counter() - t0
    m["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux
    return m


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", nargs="+", default=["small", "tiny"])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--batch-size", type=int, default=8, help="stage 2 (paper: 8); stage 1 uses 32")
    ap.add_argument("--model", nargs="*", default=[], metavar="KEY=VALUE", help="PolicyConfig overrides, e.g. patch_size=16")
    ap.add_argument("--one", nargs=3, metavar=("STAGE", "PRESET", "DIR"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:  # child process: print one JSON line
        stage, preset, tmp = args.one
        bs = args.batch_size if stage == "train" else 32
        print("RESULT " + json.dumps(one(stage, preset, args.steps, bs, args.threads, Path(tmp), args.model)))
        return
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for preset in args.presets:
            for stage in ("train", "pretrain_tpe"):
                cmd = [sys.executable, __file__, "--one", stage, preset, tmp, "--threads", str(args.threads),
                       "--steps", str(args.steps), "--batch-size", str(args.batch_size), "--model", *args.model]
                out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
                m = json.loads(out.split("RESULT ", 1)[1])
                rows.append((stage, preset, args.batch_size if stage == "train" else 32, m))
    load = os.getloadavg()[0]
    print(f"\nthreads={args.threads}, steps={args.steps}, model overrides {args.model or 'none'} (metrics: mean of the second half), load average {load:.1f}")
    print(f"{'stage':<13} {'preset':<6} {'batch':>5} {'steps/s':>8} {'samples/s':>10} {'data %':>7} {'peak RSS MiB':>13} {'wall s':>7}")
    for stage, preset, bs, m in rows:
        print(f"{stage:<13} {preset:<6} {bs:>5} {m['time/steps_per_s']:>8.2f} {m['time/samples_per_s']:>10.1f} "
              f"{100 * m['time/data_share']:>7.2f} {m['peak_rss_mib']:>13.0f} {m['wall_s']:>7.1f}")


if __name__ == "__main__":
    main()
