"""Run set-up shared by the recipes: run folder, resolved config, seeding, early input checks.

Everything here runs before any compute is spent, so bad input (a missing dataset, an existing run
without ``resume=true``, a resume without a checkpoint) fails in the first second.
"""
from __future__ import annotations

import math
import random
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from retouch_rl.atomic import write_text_atomic


def resolve_run_dir(cfg: DictConfig, recipe: str, ctx=None) -> Path:
    """``out_dir`` if set, else Hydra's run folder (``hydra.run.dir``), else ``runs/<recipe>/<time>``.

    With a distributed ``ctx`` every rank gets rank 0's folder: the CLI creates no run folder for
    the other ranks, and their own clocks could name a different one.
    """
    own = _own_run_dir(cfg, recipe)
    if ctx is None or not ctx.distributed:
        return own
    from retouch_rl.training.distributed import gather_objects

    return Path(gather_objects(str(own), ctx)[0])


def _own_run_dir(cfg: DictConfig, recipe: str) -> Path:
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


def check_data_dir(path: str | None, what: str = "the dataset folder written by `retouch-rl collect`") -> Path:
    """``data.dir``, the dataset every reading recipe takes, as an existing folder."""
    if not path:
        raise ValueError(f"data.dir: no dataset given; pass data.dir=<{what}>")
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise ValueError(f"data.dir: {p} is a file; expected {what}")
    if not p.is_dir():
        raise FileNotFoundError(f"data.dir: dataset folder {p} does not exist")
    return p


# ---- whole-config checks, before a recipe writes anything -----------------------------------------
def _get(cfg: DictConfig, key: str) -> Any:
    return OmegaConf.select(cfg, key, default=None)


def check_int(cfg: DictConfig, key: str, minimum: int, optional: bool = False) -> None:
    """``cfg.<key>`` is an integer >= ``minimum`` (or null when ``optional``)."""
    value = _get(cfg, key)
    if value is None and optional:
        return
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        none = " or null" if optional else ""
        raise ValueError(f"{key}: expected an integer >= {minimum}{none}, got {value!r}")


def check_float(cfg: DictConfig, key: str, low: float, high: float = math.inf, *, low_open: bool = False,
                high_open: bool = False) -> None:
    """``cfg.<key>`` is a finite number in the range (NaN and inf are refused)."""
    value = _get(cfg, key)
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    ok = ok and (value > low if low_open else value >= low) and (value < high if high_open else value <= high)
    if not ok:
        lo, hi = "(" if low_open else "[", ")" if high_open or high == math.inf else "]"
        raise ValueError(f"{key}: expected a finite number in {lo}{low}, {high}{hi}, got {value!r}")


def check_choice(cfg: DictConfig, key: str, choices: tuple) -> None:
    value = _get(cfg, key)
    if value not in choices:
        raise ValueError(f"{key}: expected one of {', '.join(map(str, choices))}, got {value!r}")


def check_optim(cfg: DictConfig) -> None:
    """The ``optim`` group: AdamW's numbers and the schedule's; ``grad_clip`` > 0 (it has no "off":
    0 would zero every update, a negative value ascends the loss)."""
    check_float(cfg, "optim.lr", 0.0, low_open=True)
    check_float(cfg, "optim.lr_final", 0.0, float(_get(cfg, "optim.lr")))
    check_int(cfg, "optim.warmup_steps", 0)
    check_float(cfg, "optim.weight_decay", 0.0)
    check_float(cfg, "optim.eps", 0.0, low_open=True)
    check_float(cfg, "optim.grad_clip", 0.0, low_open=True)
    betas = _get(cfg, "optim.betas")
    if betas is None or len(betas) != 2:
        raise ValueError(f"optim.betas: expected two numbers in [0, 1), got {betas!r}")
    for i in range(2):
        check_float(cfg, f"optim.betas.{i}", 0.0, 1.0, high_open=True)


def check_loop_config(cfg: DictConfig) -> None:
    """What both training recipes share: the step budget, cadences, seed, optimizer, run mode.
    (Input files are checked where they are opened, still before anything is written, so a pipeline
    such as the quickstart can check its later stages before their inputs exist.)

    ``eval_batches`` >= 1: every run evaluates on held-out batches at least at its end (best.pt and
    the plots read it), so 0 would only log a made-up held-out loss.
    """
    for key, minimum in (("steps", 1), ("seed", 0), ("batch_size", 1), ("log_every", 1), ("ckpt_every", 0),
                         ("eval_every", 0), ("eval_batches", 1), ("check_ranks_every", 0)):
        check_int(cfg, key, minimum)
    check_int(cfg, "num_threads", 1, optional=True)
    if cfg.ckpt_every % cfg.log_every:
        raise ValueError(f"ckpt_every ({cfg.ckpt_every}) must be a multiple of log_every ({cfg.log_every}): "
                         "a resume starts at a checkpoint and with a fresh logging window")
    check_choice(cfg, "precision", ("auto", "bf16", "fp32"))
    check_choice(cfg, "resume", (True, False))
    check_choice(cfg, "extend", (True, False, None))
    if _get(cfg, "extend") and not cfg.resume:
        raise ValueError("extend=true: continues a run, so it needs resume=true and out_dir=<that run>")
    check_optim(cfg)
