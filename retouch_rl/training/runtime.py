"""Run set-up shared by the recipes: run folder, resolved config, seeding, early input checks.

Everything here runs before any compute is spent, so bad input (a missing dataset, an existing run
without ``resume=true``, a resume without a checkpoint) fails in the first second.
"""
from __future__ import annotations

import random
import time
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from retouch_rl.atomic import write_text_atomic


def resolve_run_dir(cfg: DictConfig, recipe: str) -> Path:
    """``out_dir`` if set, else Hydra's run folder (``hydra.run.dir``), else ``runs/<recipe>/<time>``."""
    if cfg.get("out_dir"):
        return Path(cfg.out_dir)
    try:
        from hydra.core.hydra_config import HydraConfig

        return Path(HydraConfig.get().runtime.output_dir)
    except ValueError:  # composed outside hydra.main (tests, notebooks)
        return Path("runs") / recipe / time.strftime("%Y-%m-%d_%H-%M-%S")


def setting_params(cfg: DictConfig) -> dict | None:
    """``cfg.setting_params`` (overrides of a setting's parameters) as a plain dict, or None."""
    given = cfg.get("setting_params")
    return OmegaConf.to_container(given) if given else None


def check_run_dir(run_dir: Path, resume: bool) -> Path | None:
    """The checkpoint to resume from (None for a fresh run); refuse to silently overwrite a run."""
    last = run_dir / "checkpoints" / "last.pt"
    if resume and not last.is_file():
        raise FileNotFoundError(f"resume=true: no checkpoint at {last}; point out_dir at the run to continue")
    if not resume and last.is_file():
        raise FileExistsError(
            f"out_dir {run_dir} already holds a run ({last}); pass resume=true to continue it or choose another out_dir"
        )
    return last if resume else None


def save_config(cfg: DictConfig, run_dir: Path) -> Path:
    """Store the resolved config with the run (``config.yaml``), atomically."""
    return write_text_atomic(run_dir / "config.yaml", OmegaConf.to_yaml(cfg, resolve=True))


def set_threads(num_threads: int | None) -> None:
    """``num_threads`` from the config (None keeps torch's default)."""
    if num_threads:
        if num_threads < 1:
            raise ValueError(f"num_threads: expected >= 1 or null, got {num_threads}")
        torch.set_num_threads(int(num_threads))


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def check_data_dir(path: str | None) -> Path:
    if not path:
        raise ValueError("data.dir: no dataset given; pass data.dir=<folder written by `retouch-rl collect`>")
    p = Path(path)
    if not p.is_dir():
        raise FileNotFoundError(f"data.dir: dataset folder {p} does not exist")
    return p
