"""ViTacFormer through the train recipe (``retouch-rl train policy=vitacformer model=<tiny|small|paper>``).

- **config**: ``ViTacFormerConfig.preset(model.name)``; of the ``model`` group (ReTouch's preset
  node) only the shared vision fields apply (``SHARED_MODEL_FIELDS``), where they are given, i.e.
  differ from ReTouch's preset; the task embedding is sized by the dataset's task list.
- **normalization**: the dataset's ``action_*``/``proprio_*`` statistics and ``touch_stats`` of the
  train split.
- **batches** (``HistoryLoader``): the windows the ReTouch loader's seeded ``WindowSampler`` draws
  for batch ``k``, read as ``HistoryWindows``, with the same image augmentation stream: batch ``k``
  is a pure function of (seed, rank, k), so a resume continues exactly.
- **held-out evaluation**: ``ViTacFormerLoss.validation_loss`` on fixed test-split batches (of the
  selected tasks) with fixed style noise -> ``eval/loss_*`` and their sum ``eval/loss``.
- **best checkpoint**: the lowest ``eval/loss`` (``eval/ema_loss`` with EMA) is ``best.pt``
  (``BEST_METRIC``; the config's ``best_metric`` is ReTouch's), and the deployable export written
  at the end, ``policy.safetensors/``, holds best.pt's weights.
"""
from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import torch
from omegaconf import DictConfig

from retouch_rl.data.augment import augment_images
from retouch_rl.data.history_windows import HistoryWindows, touch_stats
from retouch_rl.data.window_sampler import WindowIndex, WindowLoader, WindowSampler
from retouch_rl.modules.vitacformer import VITAC_PRESETS, ViTacFormerConfig, ViTacFormerPolicy
from retouch_rl.objectives.vitacformer_loss import ViTacFormerLoss
from retouch_rl.schema import Keys
from retouch_rl.training import distributed as D
from retouch_rl.training.checkpoint import load_checkpoint, plain
from retouch_rl.training.data import train_loader
from retouch_rl.training.ema import EMA
from retouch_rl.training.family import (
    PolicyFamily,
    baseline_identity,
    baseline_model_overrides,
    baseline_run_name,
    check_baseline_config,
    loop_config,
)
from retouch_rl.training.optim import build_optimizer
from retouch_rl.training.plots import plot_loss_curves
from retouch_rl.training.snapshots import keep_snapshot
from retouch_rl.training.trainer import Trainer

BEST_METRIC = "eval/loss"


# --- config and policy -----------------------------------------------------------------------
def vitac_config(cfg: DictConfig, dataset=None) -> ViTacFormerConfig:
    """``cfg.model``'s preset with the shared vision fields given on it; with ``dataset``, its tasks."""
    name, overrides = baseline_model_overrides(cfg, "vitacformer", VITAC_PRESETS, dataset)
    return ViTacFormerConfig.preset(name, **overrides)


def check_config(cfg: DictConfig) -> None:
    """The ViTacFormer run's fields; a ReTouch-only setting that would be ignored is refused."""
    vitac_config(cfg)
    check_baseline_config(cfg, "vitacformer", "touch histories")


def make_policy(cfg: DictConfig, dataset) -> ViTacFormerPolicy:
    policy = ViTacFormerPolicy(vitac_config(cfg, dataset), layout=dataset.layout)
    policy.set_normalization(dataset.stats, touch_stats(HistoryWindows(dataset)))
    return policy


# --- batches ---------------------------------------------------------------------------------
class HistoryLoader:
    """ViTacFormer's training batches over a ``WindowLoader``'s sampler and image augmentation."""

    def __init__(self, loader: WindowLoader, windows: HistoryWindows) -> None:
        self.loader, self.windows = loader, windows

    def get_batch(self, k: int):
        """Batch ``k``: the windows ``loader`` draws for its batch ``k``, the same colour/crop draws."""
        td = self.windows.batch(self.loader.sampler, k)
        if self.loader.augment is not None:
            views = self.windows.dataset.meta.views
            images = augment_images({v: td[Keys.IMAGES, v] for v in views}, self.loader.augment,
                                    self.loader._generator(k, 1))
            for v, x in images.items():
                td[Keys.IMAGES, v] = x
        return td

    def batches(self, start: int = 0) -> Iterator:
        """``Trainer.make_batches``: batches ``start, start + 1, ...``."""
        k = int(start)
        while True:
            yield self.get_batch(k)
            k += 1


def heldout_batches(windows: HistoryWindows, batch_size: int, max_batches: int, tasks) -> list:
    """Up to ``max_batches`` fixed batches of the test split's windows (of ``tasks``; None: all),
    unaugmented, in one fixed shuffle (as ``training.data.heldout_batches``)."""
    ds = windows.dataset
    ids = [i for i in ds.split.test if tasks is None or ds.episodes[i].task in tasks]
    if not ids:
        raise ValueError(f"tasks: {list(tasks)} have no episode in the test split of {ds.root}")
    n_windows = sum(ds.episodes[i].length for i in ids)
    sampler = WindowSampler(WindowIndex.build(ds, ids), batch_size=max(1, min(batch_size, n_windows)), seed=0,
                            mode="epoch", shuffle=True)
    return [windows.batch(sampler, k) for k in range(min(max_batches, sampler.batches_per_epoch))]


def make_evaluate(loss: ViTacFormerLoss, batches: list, seed: int, device: torch.device):
    """Held-out ``validation_loss`` terms, their sum ``eval/loss``, with style noise seeded by
    ``seed`` at every evaluation (comparable across steps; the training stream is restored)."""
    batches = [b.to(device) for b in batches]

    def evaluate(step: int) -> dict[str, float]:
        state = loss.generator.get_state()
        loss.generator.manual_seed(seed)
        sums: dict[str, float] = {}
        for b in batches:
            for k, v in loss.validation_loss(b).items():
                if k.startswith("loss_"):
                    sums[f"eval/{k}"] = sums.get(f"eval/{k}", 0.0) + v.item() / len(batches)
        loss.generator.set_state(state)
        sums["eval/loss"] = sum(sums.values())
        return sums

    return evaluate


# --- trainer ---------------------------------------------------------------------------------
def best_metric(cfg: DictConfig) -> str:
    """The validation loss best.pt is chosen by: of the exported weights (the EMA's when on)."""
    return BEST_METRIC.replace("eval/", "eval/ema_", 1) if cfg.ema.enabled else BEST_METRIC


def make_trainer(cfg: DictConfig, ctx: D.DistContext, dataset, policy: ViTacFormerPolicy, run_dir, logger,
                 resolved: dict) -> Trainer:
    """ACT's loss (style noise seeded per rank), AdamW over ``parameter_groups``, the history loader."""
    loss = ViTacFormerLoss(policy, seed=cfg.seed + 1_000_003 * ctx.rank).to(ctx.device)
    optimizer, scheduler = build_optimizer(policy.parameter_groups(), cfg.optim, cfg.steps)
    windows = HistoryWindows(dataset)
    base = train_loader(cfg.data, dataset, batch_size=cfg.batch_size, seed=cfg.seed, tasks=cfg.tasks,
                        rank=ctx.rank, world_size=ctx.world_size)
    loader = HistoryLoader(base, windows)
    ema = EMA(policy, cfg.ema.decay) if cfg.ema.enabled else None
    tasks = list(cfg.tasks) if cfg.tasks is not None else None
    return Trainer(
        loop_config(cfg, best_metric(cfg)),
        model=policy, loss=loss, optimizer=optimizer, scheduler=scheduler, make_batches=loader.batches,
        ctx=ctx, run_dir=run_dir, logger=logger, batch_size=cfg.batch_size, identity=baseline_identity(policy, dataset),
        ema=ema, generators={"loss": loss.generator},
        evaluate=make_evaluate(loss, heldout_batches(windows, cfg.batch_size, cfg.eval_batches, tasks), cfg.seed,
                               ctx.device),
        extra_state=lambda: {"config": plain(resolved)},
        snapshot=lambda step, minutes: keep_snapshot(lambda path: export(policy, ema, path), run_dir, step, minutes),
    )


def export(policy: ViTacFormerPolicy, ema: EMA | None, path) -> Path:
    """The deployable export of the current weights (the EMA's when on), for snapshots."""
    import contextlib

    with ema.swapped_into(policy) if ema is not None else contextlib.nullcontext():
        return policy.export_deployable(path)


def best_weights(path: Path) -> tuple[dict, int]:
    """``(weights, step)`` of a training checkpoint: its EMA shadow when it has one."""
    ckpt = load_checkpoint(path)
    ema = ckpt.get("ema") or {}
    return (ema["shadow"] if isinstance(ema, dict) and ema.get("shadow") else ckpt["model"]), int(ckpt["step"])


def finish(trainer: Trainer, policy: ViTacFormerPolicy, run_dir) -> None:
    """The loss plot and the deployable export of best.pt's weights (the lowest validation loss)."""
    from retouch_rl.integrity import load_state_checked

    run_dir = Path(run_dir)
    plot_loss_curves(trainer.logger.history, run_dir / "loss_curves.png")
    best = run_dir / "checkpoints" / "best.pt"
    weights, step = best_weights(best)
    load_state_checked(policy, weights, best)
    policy.export_deployable(run_dir / "policy.safetensors")
    print(f"export: {run_dir / 'policy.safetensors'} holds the weights of checkpoints/best.pt (step {step}, the "
          f"lowest {trainer.cfg.best_metric} = {trainer.best_value():.4g})")


VITACFORMER = PolicyFamily(check_config=check_config, make_policy=make_policy, identity=baseline_identity,
                           make_trainer=make_trainer, finish=finish, run_name=baseline_run_name)
