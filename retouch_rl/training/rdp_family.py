"""RDP through the train recipe (``retouch-rl train policy=rdp model=<tiny|small|paper>``) [paper App. B].

One run of ``steps`` updates trains both of App. B's stages around the shared ``Trainer``:

| steps | stage | loss (``objectives/rdp_loss.RDPLoss``) | learns |
|---|---|---|---|
| ``0 .. T-1`` | 1: Asymmetric Tokenizer | L1 + 1e-6 KL (``rdp.kl_weight``) | ``tokenizer`` group |
| ``T .. steps-1`` | 2: Latent Diffusion Policy | noise MSE on the frozen AT's latents | ``diffusion`` group |

``T`` is ``rdp.tokenizer_steps`` (null: half of ``steps``, rounded down to a multiple of
``log_every``, so no logging window mixes the stages' terms).

- **config**: ``RDPConfig.preset(model.name)``; of the ``model`` group only the shared vision fields
  apply (``SHARED_MODEL_FIELDS``, as for ViTacFormer), any other ``RDPConfig`` field is
  ``rdp.<field>``; the task embedding is sized by the dataset's task list.
- **normalization**: the dataset's ``action_*``/``proprio_*`` statistics; the tactile PCA is fitted
  once, before training, on every frame of the train split, all tasks pooled [App. B] (a resume
  refits it and then loads the checkpoint's, the same numbers).
- **the stage boundary** (``RDPTrainer.enter_diffusion_stage``, at step ``T``): the per-channel
  latent statistics of the trained AT over the train windows of the selected tasks, ``stage`` = 2,
  and the EMA restarted from the current weights: from then on it averages the LDP alone (the AT
  is frozen, so its average is its final weights). The stage, the PCA and the latent statistics are
  buffers of the policy, so checkpoints carry them and a resume continues exactly.
- **optimizer**: AdamW over ``parameter_groups``; each group has its own warmup + cosine over its
  stage (``StageSchedule``) and lr 0 outside it (its gradients are None there anyway).
- **batches**: the windows the ReTouch loader's seeded ``WindowSampler`` draws for batch ``k``,
  read as ``RDPWindows`` with the same image augmentation (``HistoryLoader``): a pure function of
  (seed, rank, k).
- **held-out evaluation**: the current stage's loss on fixed test-split batches of the selected
  tasks with fixed noise -> ``eval/loss_*`` and their sum ``eval/loss`` (the AT's terms up to
  step ``T``, the LDP's after: the two are not comparable, so there is no best.pt).
- **export**: the EMA weights at the end (App. B deploys the LDP with EMA weights; RDP always
  keeps the EMA, at ``ema.decay``), ``policy.safetensors/`` in the family format
  (``RDPPolicy.export_deployable``); deployment is ``collectors/rdp_execution.py``.
"""
from __future__ import annotations

import contextlib
import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf

from retouch_rl.data.rdp_windows import RDPWindows, tactile_frames
from retouch_rl.modules.rdp import RDP_PRESETS, RDPConfig, RDPPolicy
from retouch_rl.modules.tactile_pca import fit_tactile_pca
from retouch_rl.objectives.rdp_loss import KL_WEIGHT, RDPLoss, latent_stats
from retouch_rl.training import distributed as D
from retouch_rl.training.checkpoint import plain
from retouch_rl.training.data import train_loader
from retouch_rl.training.ema import EMA
from retouch_rl.training.family import (
    SHARED_MODEL_FIELDS,
    PolicyFamily,
    baseline_identity,
    baseline_model_overrides,
    baseline_run_name,
    check_baseline_config,
    loop_config,
)
from retouch_rl.training.plots import plot_loss_curves
from retouch_rl.training.schedule import WarmupCosine, make_scheduler
from retouch_rl.training.snapshots import keep_snapshot
from retouch_rl.training.trainer import Trainer
from retouch_rl.training.vitacformer_family import HistoryLoader, heldout_batches

# ``rdp.<field>``: the run's own fields with their defaults; every other RDPConfig field but the
# ones the model group or the dataset sets may be given there too.
TRAIN_FIELDS = {"tokenizer_steps": None, "kl_weight": KL_WEIGHT}
MODEL_FIELDS = tuple(f.name for f in dataclasses.fields(RDPConfig)
                     if f.name not in {"name", "tasks", "num_tasks", *SHARED_MODEL_FIELDS})


# --- config and policy -----------------------------------------------------------------------
def rdp_node(cfg: DictConfig) -> dict:
    """``cfg.rdp`` (absent: all defaults), every key checked against the known fields."""
    node = cfg.get("rdp")
    node = OmegaConf.to_container(node, resolve=True) if node is not None else {}
    if not isinstance(node, dict):
        raise ValueError(f"rdp: expected a mapping of fields, got {node!r}")
    unknown = sorted(set(node) - set(TRAIN_FIELDS) - set(MODEL_FIELDS))
    if unknown:
        raise ValueError(f"rdp.{unknown[0]}: not an RDP field; expected one of {', '.join(TRAIN_FIELDS)} or an "
                         f"RDPConfig field ({', '.join(MODEL_FIELDS)})")
    return node


def rdp_config(cfg: DictConfig, dataset=None) -> RDPConfig:
    """``cfg.model``'s preset with the shared vision fields given on it and ``rdp.<field>``
    overrides; with ``dataset``, its tasks."""
    name, overrides = baseline_model_overrides(cfg, "rdp", RDP_PRESETS, dataset, also=" and rdp.<field>")
    overrides.update({k: tuple(v) if isinstance(v, list) else v for k, v in rdp_node(cfg).items() if k in MODEL_FIELDS})
    try:
        return RDPConfig.preset(name, **overrides)
    except TypeError as e:  # a wrongly typed value reaches a comparison in validate()
        raise ValueError(f"rdp: a field has the wrong type ({e})") from e


def tokenizer_steps(cfg: DictConfig) -> int:
    """Stage 1's updates ``T``: ``rdp.tokenizer_steps``, or half of ``steps`` rounded down to a
    multiple of ``log_every``; ``1 <= T < steps`` and a multiple of ``log_every``."""
    value = rdp_node(cfg).get("tokenizer_steps")
    steps, every = int(cfg.steps), int(cfg.log_every)
    if value is None:
        value = steps // 2 // every * every
        if value < 1:
            raise ValueError(f"rdp.tokenizer_steps: the default (half of steps={steps}, a multiple of "
                             f"log_every={every}) is 0; set rdp.tokenizer_steps or steps >= {2 * every}")
    if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value < steps or value % every:
        raise ValueError(f"rdp.tokenizer_steps: expected an integer in [1, steps={steps}) that is a multiple of "
                         f"log_every={every} (no logging window mixes the two stages), got {value!r}")
    return value


def kl_weight(cfg: DictConfig) -> float:
    value = rdp_node(cfg).get("kl_weight", KL_WEIGHT)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
        raise ValueError(f"rdp.kl_weight: expected a finite number >= 0 (App. B: 1e-6), got {value!r}")
    return float(value)


def check_config(cfg: DictConfig) -> None:
    """The RDP run's fields; a ReTouch-only setting that would be ignored is refused."""
    rdp_config(cfg)
    tokenizer_steps(cfg)
    kl_weight(cfg)
    if cfg.get("extend") and rdp_node(cfg).get("tokenizer_steps") is None:
        raise ValueError("rdp.tokenizer_steps: extend=true would move the default stage boundary (half of steps); "
                         "set rdp.tokenizer_steps to the run's boundary")
    check_baseline_config(cfg, "rdp", "raw frames through its PCA")


def make_policy(cfg: DictConfig, dataset) -> RDPPolicy:
    """The policy with the dataset's statistics and the PCA fitted on its pooled train split."""
    policy = RDPPolicy(rdp_config(cfg, dataset), layout=dataset.layout, seed=int(cfg.seed))
    policy.set_normalization(dataset.stats)
    pca = fit_tactile_pca(tactile_frames(dataset, "train"), policy.cfg.tactile_dim)
    policy.set_pca(pca)
    print(pca.report())
    return policy


# --- optimizer -------------------------------------------------------------------------------
@dataclass
class StageSchedule:
    """A group's lr factor (a picklable ``LambdaLR`` lambda of plain numbers): 0 before ``start``
    and from ``end`` on (``None``: the run's end, ``total_steps``), warmup + cosine in between.
    ``total_steps`` is the run's, as ``Trainer`` checks and ``extend=true`` re-stretches it."""

    start: int
    end: int | None
    warmup_steps: int
    total_steps: int
    lr_peak: float
    lr_final: float

    def lr(self, step: int) -> float:
        end = self.total_steps if self.end is None else self.end
        if step < self.start or step >= end:
            return 0.0
        stage = WarmupCosine(self.warmup_steps, max(1, end - self.start), self.lr_peak, self.lr_final)
        return stage.lr(step - self.start)

    def __call__(self, step: int) -> float:
        return self.lr(step) / self.lr_peak if self.lr_peak > 0 else 0.0


def build_stage_optimizer(policy: RDPPolicy, optim: DictConfig, steps: int, boundary: int):
    """AdamW over the ``tokenizer`` (steps ``0 .. boundary-1``) and ``diffusion`` (the rest) groups."""
    groups = policy.parameter_groups()
    spans = {"tokenizer": (0, boundary), "diffusion": (boundary, None)}
    opt = torch.optim.AdamW([{"params": groups[n], "name": n} for n in spans], lr=float(optim.lr),
                            betas=tuple(float(b) for b in optim.betas), eps=float(optim.eps),
                            weight_decay=float(optim.weight_decay))
    schedules = [StageSchedule(start, end, int(optim.warmup_steps), int(steps), float(optim.lr), float(optim.lr_final))
                 for start, end in spans.values()]
    return opt, make_scheduler(opt, schedules)


# --- the trainer -----------------------------------------------------------------------------
def restart_ema(ema: EMA, model: torch.nn.Module) -> None:
    """The average restarts from ``model``'s weights, warm start included."""
    for k, v in model.state_dict().items():
        ema.shadow[k].copy_(v)
    ema.num_updates = 0


class RDPTrainer(Trainer):
    """The shared ``Trainer`` with RDP's stage boundary before the update of step ``boundary``."""

    def __init__(self, *args, boundary: int, windows: RDPWindows, tasks, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.boundary, self.windows, self.tasks = boundary, windows, tasks

    def enter_diffusion_stage(self) -> None:
        policy = self.model
        chunks = self.windows.action_chunk_batches("train", tasks=self.tasks)
        was_training = policy.training
        policy.eval()
        policy.enter_diffusion_stage(latent_stats(policy, chunks))
        policy.train(was_training)
        if self.ema is not None:
            restart_ema(self.ema, policy)
        if self.ctx.is_main:
            print(f"rdp: stage 2 (latent diffusion) from step {self.step}: latent std "
                  f"[{', '.join(f'{v:.3g}' for v in policy.diffusion.latent_std.tolist())}] of the frozen tokenizer")

    def train_step(self) -> dict[str, float]:
        if self.step >= self.boundary and int(self.model.stage) == RDPPolicy.TOKENIZER_STAGE:
            self.enter_diffusion_stage()
        return super().train_step()


def make_evaluate(loss: RDPLoss, batches: list, seed: int, device: torch.device):
    """The current stage's held-out loss terms and their sum ``eval/loss``, with the noise of both
    streams seeded by ``seed`` at every evaluation (the training streams are restored)."""
    batches = [b.to(device) for b in batches]
    generators = list(loss.generators.values())

    def evaluate(step: int) -> dict[str, float]:
        states = [g.get_state() for g in generators]
        for g in generators:
            g.manual_seed(seed)
        sums: dict[str, float] = {}
        for b in batches:
            for k, v in loss(b).items():
                if k.startswith("loss_"):
                    sums[f"eval/{k}"] = sums.get(f"eval/{k}", 0.0) + v.item() / len(batches)
        for g, state in zip(generators, states):
            g.set_state(state)
        sums["eval/loss"] = sum(sums.values())
        return sums

    return evaluate


def make_trainer(cfg: DictConfig, ctx: D.DistContext, dataset, policy: RDPPolicy, run_dir, logger,
                 resolved: dict) -> RDPTrainer:
    """RDP's two-stage loss (noise seeded per rank), the stage optimizer, the window loader, an EMA."""
    boundary = tokenizer_steps(cfg)
    loss = RDPLoss(policy, kl_weight=kl_weight(cfg), seed=cfg.seed + 1_000_003 * ctx.rank).to(ctx.device)
    optimizer, scheduler = build_stage_optimizer(policy, cfg.optim, cfg.steps, boundary)
    windows = RDPWindows(dataset)
    base = train_loader(cfg.data, dataset, batch_size=cfg.batch_size, seed=cfg.seed, tasks=cfg.tasks,
                        rank=ctx.rank, world_size=ctx.world_size)
    ema = EMA(policy, cfg.ema.decay)  # App. B deploys EMA weights: always kept
    tasks = list(cfg.tasks) if cfg.tasks is not None else None
    return RDPTrainer(
        loop_config(cfg, None),
        model=policy, loss=loss, optimizer=optimizer, scheduler=scheduler,
        make_batches=HistoryLoader(base, windows).batches,
        ctx=ctx, run_dir=run_dir, logger=logger, batch_size=cfg.batch_size, identity=baseline_identity(policy, dataset),
        ema=ema, generators=loss.generators,
        evaluate=make_evaluate(loss, heldout_batches(windows, cfg.batch_size, cfg.eval_batches, tasks), cfg.seed,
                               ctx.device),
        extra_state=lambda: {"config": plain(resolved)},
        snapshot=lambda step, minutes: keep_snapshot(lambda path: export(policy, ema, path), run_dir, step, minutes),
        boundary=boundary, windows=windows, tasks=tasks,
    )


def export(policy: RDPPolicy, ema: EMA | None, path) -> Path:
    """The deployable export of the EMA weights (the current ones without an EMA)."""
    with ema.swapped_into(policy) if ema is not None else contextlib.nullcontext():
        return policy.export_deployable(path)


def finish(trainer: Trainer, policy: RDPPolicy, run_dir) -> None:
    """The loss plot and the deployable export of the final EMA weights."""
    run_dir = Path(run_dir)
    plot_loss_curves(trainer.logger.history, run_dir / "loss_curves.png")
    export(policy, trainer.ema, run_dir / "policy.safetensors")
    print(f"export: {run_dir / 'policy.safetensors'} holds the EMA weights at step {trainer.step} "
          f"(the tokenizer's from step {getattr(trainer, 'boundary', '?')} on, frozen)")


# --- model-info ------------------------------------------------------------------------------
def describe_rdp(cfg: RDPConfig) -> str:
    """``retouch-rl model-info policy=rdp``: parameters of each level, built on the ``meta`` device."""
    def count(*modules: torch.nn.Module) -> int:
        return sum(p.numel() for m in modules for p in m.parameters())

    with torch.device("meta"):
        policy = RDPPolicy(cfg)
    at, ldp = policy.tokenizer, policy.diffusion
    parts = {
        "tactile pca (fitted, no weights)": count(policy.pca),
        "AT encoder (training)": count(at.encoder, at.quant),
        "AT decoder (fast level)": count(at.post_quant, at.gru, at.action_out),
        "LDP image tokenizer": count(ldp.images),
        "LDP task embedding": count(ldp.task),
        "LDP UNet": count(ldp.unet),
    }
    lines = [f"model rdp {cfg.name}  latent {cfg.latent_steps} x {cfg.latent_channels}  touch {policy.touch_dim} "
             f"(PCA {cfg.tactile_dim} per finger)  UNet {list(cfg.down_dims)}  {cfg.sampler} {cfg.inference_steps} "
             f"steps  slow level every {cfg.slow_every} control steps",
             f"{'component':<36}{'parameters':>14}"]
    lines += [f"{k:<36}{v:>14,}" for k, v in parts.items()]
    lines += [f"{'total (training)':<36}{count(policy):>14,}",
              f"{'used deployed (no AT encoder)':<36}{count(policy) - parts['AT encoder (training)']:>14,}"]
    return "\n".join(lines)


RDP = PolicyFamily(check_config=check_config, make_policy=make_policy, identity=baseline_identity,
                   make_trainer=make_trainer, finish=finish, run_name=baseline_run_name)
