"""Training throughput of `retouch-rl train` (stage 2) and `pretrain_tpe` (stage 1) on CPU.

For each preset: optimizer steps/s, samples/s, the share of step time spent loading data (must
stay under 10%), and the peak RSS of the process, from the real recipe on a generated dataset.

    python benchmarks/bench_train.py                 # small and tiny, 1 thread
    python benchmarks/bench_train.py --threads 2 --steps 30
"""
from __future__ import annotations

import argparse
import resource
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

    cfg = OmegaConf.create({**base_cfg(data_dir, out, steps, batch_size), "model": PolicyConfig.preset(preset).to_dict(),
                            "pretrain_tpe_loss": OmegaConf.to_container(OmegaConf.load(ROOT / "configs/pretrain_tpe_loss/three_head.yaml")),
                            "frames": {"history": 2, "future": 2}})
    pretrain_tpe.main(cfg)
    return final_metrics(out)


def final_metrics(out: Path) -> dict:
    ckpt = torch.load(out / "checkpoints" / "final.pt", weights_only=True)
    return {k: float(v[-1, 1]) for k, v in ckpt["history"].items() if k.startswith("time/")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", nargs="+", default=["small", "tiny"])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--batch-size", type=int, default=8, help="stage 2 (paper: 8); stage 1 uses 32")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for preset in args.presets:
            size = PolicyConfig.preset(preset).image_size
            data_dir = tmp / f"demos_{size}"
            if not data_dir.exists():
                write_synthetic_dataset(data_dir, num_episodes=12, min_length=60, max_length=120, image_size=size, seed=0)
            for stage, fn, bs in (("train", run_train, args.batch_size), ("pretrain_tpe", run_pretrain, 32)):
                t0 = time.perf_counter()
                m = fn(preset, data_dir, tmp / f"{stage}_{preset}", args.steps, bs)
                rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB -> MiB (Linux)
                rows.append((stage, preset, bs, m["time/steps_per_s"], m["time/samples_per_s"], 100 * m["time/data_share"],
                             rss, time.perf_counter() - t0))
    print(f"\nthreads={args.threads}, steps={args.steps} (metrics: mean of the second half of the steps), peak RSS is cumulative")
    print(f"{'stage':<13} {'preset':<6} {'batch':>5} {'steps/s':>8} {'samples/s':>10} {'data %':>7} {'peak RSS MiB':>13} {'wall s':>7}")
    for r in rows:
        print(f"{r[0]:<13} {r[1]:<6} {r[2]:>5} {r[3]:>8.2f} {r[4]:>10.1f} {r[5]:>7.2f} {r[6]:>13.0f} {r[7]:>7.1f}")


if __name__ == "__main__":
    main()
