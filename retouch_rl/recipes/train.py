"""Stage 2: train one ReTouch policy (or a variant/baseline) on demonstrations [SPEC 3-6].

``retouch-rl train data.dir=<dir> model=<tiny|small|paper> variant=<name> [steps=N tasks=[...]]``

Both experts' Tactile-Patch Encoders start from stage 1 (``tpe_init=<run>/encoder.safetensors``)
and stay frozen for ``freeze_tpe_steps`` (*paper* 5k); AdamW + warmup + cosine; bf16 autocast on
GPUs that have it, float32 on CPU; optional EMA; ``resume=true out_dir=<run>`` continues a killed
run step for step (or refuses, naming the config fields that differ from the checkpoint's), and
``extend=true`` with it continues to a new ``steps`` budget (``Trainer``'s schedule rule); under
``torchrun`` it trains with DDP. The whole config is checked and the resume accepted before
anything is written: a refused run leaves the run folder as it was. Outputs in the run folder: ``config.yaml``,
``checkpoints/{last,final}.pt``, ``policy.safetensors`` (deployable FAE), ``loss_curves.png``, logs,
and with ``snapshot_every`` the deployable policy along the way (``snapshots/``, for learning curves).

``policy=<family>`` picks what is trained around the same ``Trainer`` (``FAMILIES``; each entry a
``training/family.PolicyFamily``): ``retouch`` (default); ``vitacformer``, the ACT-style baseline
(``training/vitacformer_family.py``: its own windows, loss and held-out loss; its export is from
``checkpoints/best.pt``, the lowest validation loss); ``rdp``, Reactive Diffusion Policy
(``training/rdp_family.py``: the Asymmetric Tokenizer for ``rdp.tokenizer_steps``, then the latent
diffusion, EMA weights exported). Per-task training is ``tasks=[...]``.
"""
from __future__ import annotations

import contextlib
import dataclasses
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf

from retouch_rl.modules.configuration import PolicyConfig
from retouch_rl.modules.policy import ReTouchPolicy
from retouch_rl.objectives.policy_loss import ReTouchLoss
from retouch_rl.training import distributed as D
from retouch_rl.training.checkpoint import plain
from retouch_rl.training.data import batches_from, heldout_batches, heldout_starts, open_dataset, train_loader
from retouch_rl.training.ema import EMA
from retouch_rl.training.family import PolicyFamily, check_run_config, loop_config
from retouch_rl.training.logging import RunLogger
from retouch_rl.training.optim import build_optimizer
from retouch_rl.training.plots import plot_loss_curves, plot_validation
from retouch_rl.training.rdp_family import RDP
from retouch_rl.training.runtime import (
    check_float,
    check_int,
    check_run_dir,
    resolve_run_dir,
    save_config,
    seed_everything,
    set_threads,
)
from retouch_rl.training.snapshots import keep_snapshot
from retouch_rl.training.trainer import Trainer, load_for_resume
from retouch_rl.training.validation import start_metrics, validation_metrics
from retouch_rl.training.vitacformer_family import VITACFORMER


def make_policy(cfg: DictConfig, dataset) -> ReTouchPolicy:
    """The policy for ``cfg.model``/``cfg.variant`` with the dataset's layout, task list and statistics."""
    policy = ReTouchPolicy(dataset_policy_config(cfg, dataset), layout=dataset.layout)
    if cfg.tpe_init:
        policy.load_pretrained_tpe(cfg.tpe_init)  # stage-1 weights into both experts' TPE copies
    policy.set_normalization(dataset.stats)  # this dataset's train-split statistics
    return policy


def dataset_policy_config(cfg: DictConfig, dataset) -> PolicyConfig:
    """``cfg.model``/``cfg.variant`` with the task embedding sized by the dataset's task list, whose
    positions are the task ids the data carries. The names are stored with the policy (and so in
    its checkpoints and export) unless they are the built-in list, the default of a config without
    names, which keeps a run from before stored names resumable."""
    from retouch_rl.envs.task import TASKS

    tasks = tuple(dataset.meta.tasks)
    return dataclasses.replace(PolicyConfig.from_dict(cfg.model, cfg.variant), num_tasks=len(tasks),
                               tasks=() if tasks == TASKS else tasks)


def param_groups(policy: ReTouchPolicy) -> dict[str, list[torch.nn.Parameter]]:
    """``tpe``: the experts' tactile encoders (frozen first); ``policy``: everything else."""
    tpe = {id(p) for enc in policy.tactile_encoders() for p in enc.parameters()}
    return {"tpe": [p for p in policy.parameters() if id(p) in tpe],
            "policy": [p for p in policy.parameters() if id(p) not in tpe]}


def make_evaluate(loss: ReTouchLoss, batches: list, seed: int, device: torch.device, starts):
    """Held-out loss terms and the deployed FAE's validation metrics (``validation_metrics``) on
    fixed test batches with fixed noise (comparable across steps), and ``start_metrics`` on the
    test episodes' first windows ``starts``."""
    batches = [b.to(device) for b in batches]
    starts = starts.to(device)

    def evaluate(step: int) -> dict[str, float]:
        state = loss.generator.get_state()
        loss.generator.manual_seed(seed)
        sums: dict[str, float] = {}
        for b in batches:
            for k, v in loss(b).items():
                if k.startswith("loss_"):
                    sums[f"eval/{k}"] = sums.get(f"eval/{k}", 0.0) + v.item() / len(batches)
        loss.generator.set_state(state)
        sums["eval/loss"] = sum(sums.values())
        return {**sums, **validation_metrics(loss.policy, batches, seed), **start_metrics(loss.policy, starts, seed)}

    return evaluate


def check_retouch_config(cfg: DictConfig) -> None:
    """ReTouch's own fields, then the shared ones."""
    PolicyConfig.from_dict(cfg.model, cfg.variant)  # an unknown variant or field fails first
    check_run_config(cfg)
    check_int(cfg, "freeze_tpe_steps", 0)
    check_float(cfg, "state_noise", 0.0)


def family(cfg: DictConfig) -> PolicyFamily:
    """``FAMILIES[cfg.policy]``; another name is a one-line error listing the valid ones."""
    name = cfg.get("policy", RETOUCH_NAME)
    if name not in FAMILIES:
        raise ValueError(f"policy: expected one of {', '.join(FAMILIES)}, got {name!r}")
    return FAMILIES[name]


def check_config(cfg: DictConfig) -> None:
    """Every field, before anything is read or written (one-line errors naming the field)."""
    family(cfg).check_config(cfg)


def run_record(cfg: DictConfig) -> dict:
    """The resolved config stored in checkpoints, which a resume compares with its own. A ReTouch
    run's has no ``policy`` entry, as before families existed, and only an RDP run's has the ``rdp``
    node, so checkpoints written before either existed resume."""
    resolved = OmegaConf.to_container(cfg, resolve=True)
    if resolved.get("policy") != "rdp":
        resolved.pop("rdp", None)
    if resolved.get("policy") == RETOUCH_NAME:
        resolved.pop("policy")
    return resolved


def main(cfg: DictConfig) -> Path:
    check_config(cfg)
    fam = family(cfg)
    set_threads(cfg.get("num_threads"))
    ctx = D.init_distributed(cfg.device)
    run_dir = resolve_run_dir(cfg, "train", ctx)
    resume_from = check_run_dir(run_dir, bool(cfg.resume))
    dataset = open_dataset(cfg.data)
    seed_everything(cfg.seed)
    policy = fam.make_policy(cfg, dataset).to(ctx.device)
    resolved = run_record(cfg)
    ckpt = None
    if resume_from is not None:  # accepted or refused before the run record is touched
        ckpt = load_for_resume(resume_from, fam.identity(policy, dataset), ctx.world_size, resolved,
                               bool(cfg.get("extend")))
    if ctx.is_main:
        save_config(cfg, run_dir)
    logger = RunLogger(cfg.logger, run_dir, fam.run_name(policy), enabled=ctx.is_main,
                       config=resolved, run_ids=ckpt.get("logger") if ckpt else None)
    try:
        trainer = fam.make_trainer(cfg, ctx, dataset, policy, run_dir, logger, resolved)
        if ckpt is not None:
            trainer.resume(resume_from, checkpoint=ckpt, extend=bool(cfg.get("extend")))
        trainer.run()
        if ctx.is_main:
            fam.finish(trainer, policy, run_dir)
        D.barrier(ctx)  # ranks leave together (see D.shutdown)
    finally:
        logger.close()
        D.shutdown(ctx, clean=False)
    return run_dir


def identity(policy: ReTouchPolicy, dataset) -> dict:
    """What a checkpoint must match to be resumed by this run (see ``load_checkpoint``)."""
    return {"model_config": plain(policy.cfg.to_dict()), "layout": dataset.layout.fingerprint(),
            "split_id": dataset.split_id, "layout_spec": dataset.layout.to_dict()}


def make_trainer(cfg: DictConfig, ctx: D.DistContext, dataset, policy: ReTouchPolicy, run_dir, logger: RunLogger,
                 resolved: dict) -> Trainer:
    """Loss (noise seeded per rank), AdamW with the ``tpe``/``policy`` groups, loader, EMA, eval."""
    loss = ReTouchLoss(policy, seed=cfg.seed + 1_000_003 * ctx.rank, state_noise=cfg.state_noise).to(ctx.device)
    groups = param_groups(policy)
    optimizer, scheduler = build_optimizer(groups, cfg.optim, cfg.steps,
                                           frozen_steps={"tpe": cfg.freeze_tpe_steps} if groups["tpe"] else None)
    loader = train_loader(cfg.data, dataset, batch_size=cfg.batch_size, seed=cfg.seed, tasks=cfg.tasks,
                          rank=ctx.rank, world_size=ctx.world_size)
    ema = EMA(policy, cfg.ema.decay) if cfg.ema.enabled else None
    return Trainer(
        loop_config(cfg, cfg.get("best_metric")),
        model=policy, loss=loss, optimizer=optimizer, scheduler=scheduler, make_batches=batches_from(loader),
        ctx=ctx, run_dir=run_dir, logger=logger, batch_size=cfg.batch_size,
        identity=identity(policy, dataset),
        ema=ema,
        generators={"loss": loss.generator, **({"state_noise": loss.state_generator} if cfg.state_noise else {})},
        evaluate=make_evaluate(loss, heldout_batches(dataset, cfg.batch_size, cfg.eval_batches), cfg.seed, ctx.device,
                               heldout_starts(dataset)),
        extra_state=lambda: {"config": plain(resolved)},
        snapshot=lambda step, minutes: keep_snapshot(lambda path: export(policy, ema, path), run_dir, step, minutes),
    )


def export(policy: ReTouchPolicy, ema: EMA | None, path) -> Path:
    """The deployable export at ``path``: the EMA weights when EMA is on."""
    with ema.swapped_into(policy) if ema is not None else contextlib.nullcontext():
        return policy.export_deployable(path)


def finish(trainer: Trainer, policy: ReTouchPolicy, run_dir) -> None:
    """Plots and the deployable export."""
    plot_loss_curves(trainer.logger.history, run_dir / "loss_curves.png")
    plot_validation(trainer.logger.history, run_dir / "validation.png")
    export(policy, trainer.ema, run_dir / "policy.safetensors")


def run_name(policy: ReTouchPolicy) -> str:
    return f"train-{policy.cfg.name}-{policy.cfg.variant}"


RETOUCH_NAME = "retouch"
RETOUCH = PolicyFamily(check_config=check_retouch_config, make_policy=make_policy, identity=identity,
                       make_trainer=make_trainer, finish=finish, run_name=run_name)
# ``policy=<name>``: every family the recipe trains; a new one is a module and an entry here.
FAMILIES: dict[str, PolicyFamily] = {RETOUCH_NAME: RETOUCH, "vitacformer": VITACFORMER, "rdp": RDP}
