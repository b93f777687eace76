"""Stage 1: pretrain the Tactile-Patch Encoder with its patch heads on demonstration touch [SPEC 2].

``retouch-rl pretrain_tpe data.dir=<dir> model=<preset> [pretrain_tpe_loss=single_head steps=N]``

Each example is two history and two future frames of a sampled window; the loss is the balanced
three-head objective (or the single-head ablation). The six diagnostics of SPEC 2 run on the
held-out split every ``eval_every`` steps and at the end. Outputs in the run folder:
``encoder.safetensors`` (heads dropped; pass it to ``retouch-rl train tpe_init=...``),
``diagnostics.json``, ``loss_curves.png``, ``patch_reconstruction.png`` (Fig. 5), checkpoints, logs.
``resume=true``/``extend=true`` follow the train recipe's contract: the whole config is checked
and a resume accepted before anything is written.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf

from retouch_rl.atomic import write_text_atomic
from retouch_rl.modules.action_expert import tpe_config
from retouch_rl.modules.configuration import PolicyConfig
from retouch_rl.objectives.tpe_pretraining import TPEPretrainConfig, TPEPretrainLoss
from retouch_rl.schema import Keys
from retouch_rl.training import distributed as D
from retouch_rl.training.checkpoint import plain
from retouch_rl.training.data import open_dataset, task_selection
from retouch_rl.training.logging import RunLogger, check_backends
from retouch_rl.training.optim import build_optimizer
from retouch_rl.training.plots import plot_loss_curves, plot_patch_reconstruction
from retouch_rl.training.runtime import (
    check_int,
    check_loop_config,
    check_run_dir,
    resolve_run_dir,
    save_config,
    seed_everything,
    set_threads,
)
from retouch_rl.training.tpe_frames import TPEFrameLoader
from retouch_rl.training.trainer import LoopConfig, Trainer, load_for_resume


def make_loss(cfg: DictConfig, dataset) -> TPEPretrainLoss:
    """Encoder widths from the policy preset (so stage 2 can load it) + the loss config group."""
    tpe_cfg = tpe_config(PolicyConfig.from_dict(cfg.model))
    loss_cfg = TPEPretrainConfig(**OmegaConf.to_container(cfg.pretrain_tpe_loss, resolve=True))
    loss = TPEPretrainLoss.build(tpe_cfg, loss_cfg, layout=dataset.layout)
    stats = dataset.stats
    loss.encoder.set_normalization(stats.taxel_mean, stats.taxel_std.clamp_min(1e-6))
    return loss


def heldout_frames(dataset, cfg: DictConfig) -> torch.Tensor:
    """Fixed held-out frames ``(M, 5, 120, 3)``: the first ``eval_batches`` in-order test batches."""
    n = sum(dataset.episodes[i].length for i in dataset.split.test)
    loader = TPEFrameLoader(dataset, "test", batch_size=max(1, min(cfg.batch_size, n)), seed=cfg.seed,
                            history_frames=cfg.frames.history, future_frames=cfg.frames.future, mode="epoch")
    batches = min(cfg.eval_batches, loader.sampler.batches_per_epoch)
    return torch.cat([loader.get_batch(k)[Keys.TACTILE].flatten(0, 1) for k in range(batches)])


def check_config(cfg: DictConfig) -> None:
    """Every field, before anything is read or written (one-line errors naming the field)."""
    TPEPretrainConfig(**OmegaConf.to_container(cfg.pretrain_tpe_loss, resolve=True))  # bad loss config fails first
    PolicyConfig.from_dict(cfg.model)
    check_loop_config(cfg)
    check_int(cfg, "frames.history", 1)
    check_int(cfg, "frames.future", 1)
    check_backends(cfg.logger)


def main(cfg: DictConfig) -> Path:
    check_config(cfg)
    set_threads(cfg.get("num_threads"))
    ctx = D.init_distributed(cfg.device)
    run_dir = resolve_run_dir(cfg, "pretrain_tpe", ctx)
    resume_from = check_run_dir(run_dir, bool(cfg.resume))
    dataset = open_dataset(cfg.data)
    seed_everything(cfg.seed)
    loss = make_loss(cfg, dataset).to(ctx.device)
    heldout = heldout_frames(dataset, cfg).to(ctx.device)
    resolved = OmegaConf.to_container(cfg, resolve=True)
    ckpt, extend = None, bool(cfg.get("extend"))
    if resume_from is not None:  # accepted or refused before the run record is touched
        ckpt = load_for_resume(resume_from, identity(loss, dataset), ctx.world_size, resolved, extend)
    if ctx.is_main:
        save_config(cfg, run_dir)
    logger = RunLogger(cfg.logger, run_dir, f"pretrain_tpe-{loss.cfg.heads}", enabled=ctx.is_main, config=resolved,
                       run_ids=ckpt.get("logger") if ckpt else None)
    try:
        trainer = make_trainer(cfg, ctx, dataset, loss, heldout, run_dir, logger, resolved)
        if ckpt is not None:
            trainer.resume(resume_from, checkpoint=ckpt, extend=extend)
        trainer.run()
        if ctx.is_main:
            finish(trainer, loss, heldout, dataset, run_dir)
        D.barrier(ctx)  # ranks leave together (see D.shutdown)
    finally:
        logger.close()
        D.shutdown(ctx, clean=False)
    return run_dir


def identity(loss: TPEPretrainLoss, dataset) -> dict:
    """What a checkpoint must match to be resumed by this run (see ``load_checkpoint``)."""
    return {"model_config": plain({"encoder": loss.encoder.cfg.__dict__, "loss": loss.cfg.__dict__}),
            "layout": dataset.layout.fingerprint(), "split_id": dataset.split_id}


def make_trainer(cfg: DictConfig, ctx: D.DistContext, dataset, loss: TPEPretrainLoss, heldout: torch.Tensor,
                 run_dir, logger: RunLogger, resolved: dict) -> Trainer:
    """AdamW over encoder + heads, the frame loader (disjoint shards), held-out diagnostics."""
    optimizer, scheduler = build_optimizer({"tpe": list(loss.parameters())}, cfg.optim, cfg.steps)
    loader = TPEFrameLoader(dataset, "train", batch_size=cfg.batch_size, seed=cfg.seed,
                            history_frames=cfg.frames.history, future_frames=cfg.frames.future,
                            task_weights=task_selection(dataset, cfg.tasks), rank=ctx.rank, world_size=ctx.world_size)
    return Trainer(
        LoopConfig(total_steps=cfg.steps, log_every=cfg.log_every, ckpt_every=cfg.ckpt_every, eval_every=cfg.eval_every,
                   grad_clip=cfg.optim.grad_clip, precision=cfg.precision, progress=cfg.progress,
                   check_ranks_every=cfg.check_ranks_every),
        model=loss, loss=loss, optimizer=optimizer, scheduler=scheduler, make_batches=loader.batches, ctx=ctx,
        run_dir=run_dir, logger=logger, batch_size=cfg.batch_size,
        identity=identity(loss, dataset),
        evaluate=lambda step: {f"diag/{k}": v for k, v in loss.diagnostics(heldout).items()},
        extra_state=lambda: {"config": plain(resolved)},
    )


@torch.no_grad()
def finish(trainer: Trainer, loss: TPEPretrainLoss, heldout: torch.Tensor, dataset, run_dir) -> None:
    """Encoder export (heads dropped), final diagnostics, loss curves and the Fig. 5 panel."""
    loss.export_encoder(run_dir / "encoder.safetensors")
    diag = {k[5:]: v for k, v in trainer.logger.history.points.items() if k.startswith("diag/")}
    # NaN (e.g. no active patch in the held-out frames) becomes null: diagnostics.json stays strict JSON
    final = {k: (None if math.isnan(v[-1][1]) else v[-1][1]) for k, v in diag.items()}
    write_text_atomic(run_dir / "diagnostics.json", json.dumps({"step": trainer.step, "heads": loss.cfg.heads, **final},
                                                               indent=2))
    plot_loss_curves(trainer.logger.history, run_dir / "loss_curves.png")
    loss.eval()
    pred, targets = loss.predict(heldout)
    frame = int(targets.force.norm(dim=-1).sum((-1, -2)).argmax())  # the held-out frame with most contact
    plot_patch_reconstruction(targets.force[frame].norm(dim=-1), pred.force[frame].norm(dim=-1),
                              run_dir / "patch_reconstruction.png", dataset.layout.fingers, dataset.layout.patches)
