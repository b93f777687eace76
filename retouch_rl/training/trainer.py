"""The training loop both recipes share: batches -> loss terms -> guarded AdamW step -> logs/checkpoints.

The recipe builds the pieces (model, loss, optimizer, loader) and a :class:`Trainer` runs them.
One step:

1. draw a batch (the count of batches drawn is the data iterator's position);
2. ``loss(batch)`` under bf16 autocast where the device has it (float32 on CPU);
3. stop on a NaN/inf term before any update (all ranks agree);
4. backward (DDP averages gradients), clip, check the gradient norm, AdamW step, schedule, EMA;
5. log every ``log_every``, evaluate every ``eval_every``, checkpoint every ``ckpt_every`` (rank 0);
   an evaluation that lowers ``best_metric`` writes ``best.pt`` (for evaluation; resume uses
   ``last.pt``); ``snapshot(step, minutes)`` every ``snapshot_every`` steps and at the end (the
   recipe keeps a deployable policy there, for learning curves).

``minutes`` is the run's wall-clock time so far, evaluations and checkpoints included (a resumed run
adds the time before its checkpoint): what a learning curve puts on its x axis.

Resume restores every state, opens a fresh iterator at the stored position (the data loader's
batch ``k`` is a pure function of its seed and ``k``), then restores all RNGs, so the continued
loss curve equals an uninterrupted run's step for step. The recipes first check, with
:func:`load_for_resume` and before writing anything, that the run's config is the checkpoint's
(``checkpoint.check_resume_config``): a resume reproduces the interrupted run or is refused.

``extend=True`` continues a run (finished or not) to a new ``total_steps``. Schedule rule: the
warmup + cosine is re-stretched to the new total, i.e. from the checkpoint's step on, the lr is the
one a run planned with the new total from the start would have there (a finished run at lr_final,
extended to twice its steps, continues at the cosine's midpoint and decays to lr_final again at
the new end). Everything else (weights, optimizer moments, RNG streams, data position) carries
on as in a plain resume, so an extended run is as deterministic as any other.
"""
from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from retouch_rl.integrity import load_state_checked
from retouch_rl.training import distributed as D
from retouch_rl.training.checkpoint import (
    CheckpointMismatchError,
    capture_rng,
    check_resume_config,
    load_checkpoint,
    restore_rng,
    save_checkpoint,
)
from retouch_rl.training.ema import EMA
from retouch_rl.training.logging import RunLogger, progress
from retouch_rl.training.nan_guard import NonFiniteLossError, check_finite


@dataclass
class LoopConfig:
    total_steps: int
    log_every: int = 10
    ckpt_every: int = 500
    eval_every: int = 0  # 0: only at the end
    grad_clip: float = 1.0
    precision: str = "auto"  # auto | bf16 | fp32
    find_unused_parameters: bool = False
    check_ranks_every: int = 0  # DDP: verify every N steps that all ranks hold identical weights
    progress: bool = True
    best_metric: str | None = None  # an evaluation metric, lower is better: its best step is kept as best.pt
    snapshot_every: int = 0  # 0: no snapshots

    def __post_init__(self) -> None:
        if self.total_steps < 1:
            raise ValueError(f"total_steps: expected >= 1, got {self.total_steps}")
        if self.log_every < 1:
            raise ValueError(f"log_every: expected >= 1, got {self.log_every}")
        if not self.grad_clip > 0 or self.grad_clip == float("inf"):  # NaN fails both; <= 0 would ascend or stall
            raise ValueError(f"grad_clip: expected a finite number > 0, got {self.grad_clip}")
        if self.ckpt_every < 0 or self.eval_every < 0 or self.check_ranks_every < 0:
            raise ValueError(f"ckpt_every, eval_every, check_ranks_every: expected >= 0 (0: off), got "
                             f"{self.ckpt_every}, {self.eval_every}, {self.check_ranks_every}")
        if self.ckpt_every and self.ckpt_every % self.log_every:
            # a resume starts at a checkpoint; it must also start a fresh logging window
            raise ValueError(f"ckpt_every ({self.ckpt_every}) must be a multiple of log_every ({self.log_every})")
        if self.snapshot_every < 0:
            raise ValueError(f"snapshot_every: expected >= 0 (0: off), got {self.snapshot_every}")
        if self.precision not in ("auto", "bf16", "fp32"):
            raise ValueError(f"precision: expected auto, bf16 or fp32, got {self.precision!r}")


def autocast_dtype(precision: str, device: torch.device) -> torch.dtype | None:
    """bf16 where the device supports it (CUDA with bf16), else None (= float32)."""
    has_bf16 = device.type == "cuda" and torch.cuda.is_bf16_supported()
    if precision == "bf16" and not has_bf16:
        raise ValueError(f"precision: bf16 requested but device {device} has no bf16 support; use precision=fp32")
    return torch.bfloat16 if precision in ("auto", "bf16") and has_bf16 else None


@contextlib.contextmanager
def preserved_rng() -> Iterator[None]:
    """Run evaluation without moving the training RNG streams (so cadence never changes the run)."""
    state = capture_rng()
    try:
        yield
    finally:
        restore_rng(state)


def load_for_resume(path: str | Path, identity: Mapping[str, Any], world_size: int, config: Mapping[str, Any],
                    extend: bool = False) -> dict:
    """Load and check the checkpoint a recipe resumes from, before the run writes anything: its
    digest, model config, layout, data split, world size and run config must all fit (see module doc)."""
    ckpt = load_checkpoint(path, **{k: identity.get(k) for k in ("model_config", "layout", "split_id")})
    if ckpt.get("world_size", 1) != world_size:
        # each rank's shard and noise stream depend on the world size: the run would not continue
        raise CheckpointMismatchError(f"resume: checkpoint {path} was written with world_size {ckpt.get('world_size')}, "
                                      f"this run has {world_size}; resume with the same number of ranks")
    check_resume_config(ckpt, path, config, extend)
    return ckpt


class _LossTerms(nn.Module):
    """DDP wants a module whose forward computes the loss; return plain tensors, not a TensorDict."""

    def __init__(self, loss: nn.Module):
        super().__init__()
        self.loss = loss

    def forward(self, batch: Any) -> dict[str, torch.Tensor]:
        out = self.loss(batch)
        return {k: out[k] for k in out.keys() if isinstance(k, str) and isinstance(out[k], torch.Tensor)}


class Trainer:
    """Runs ``cfg.total_steps`` optimizer steps of ``loss`` over batches from ``make_batches()``.

    Args:
        model: the module whose weights are trained and checkpointed (``loss`` calls it).
        loss: module mapping a batch to a dict/TensorDict with scalar ``loss_*`` terms (summed) and
            optionally other scalars (logged).
        make_batches: ``fn(start) -> iterator`` of batches ``start, start + 1, ...`` of a seeded
            stream (``start`` > 0 on resume).
        identity: ``model_config`` (dict), ``layout`` (fingerprint) and ``split_id``, stored in and
            checked against every checkpoint.
        generators: named ``torch.Generator``s outside the global RNG (the sampler's).
        evaluate: ``fn(step) -> {name: float}`` run on rank 0 every ``eval_every`` steps and at the end.
        extra_state: ``fn() -> dict`` of more things to checkpoint (the resolved config).
        snapshot: ``fn(step, minutes)`` run on rank 0 every ``snapshot_every`` steps and at the end.
    """

    def __init__(self, cfg: LoopConfig, *, model: nn.Module, loss: nn.Module, optimizer: torch.optim.Optimizer,
                 scheduler: torch.optim.lr_scheduler.LRScheduler, make_batches: Callable[[int], Iterator],
                 ctx: D.DistContext, run_dir: Path, logger: RunLogger, identity: Mapping[str, Any],
                 ema: EMA | None = None, generators: Mapping[str, torch.Generator] | None = None,
                 evaluate: Callable[[int], Mapping[str, float]] | None = None,
                 extra_state: Callable[[], dict] | None = None, batch_size: int = 1,
                 snapshot: Callable[[int, float], None] | None = None):
        self.cfg, self.model, self.optimizer, self.scheduler = cfg, model, optimizer, scheduler
        self.make_batches, self.ctx, self.logger, self.ema = make_batches, ctx, logger, ema
        self.identity, self.generators = dict(identity), dict(generators or {})
        self.evaluate, self.extra_state, self.batch_size = evaluate, extra_state, batch_size
        self.snapshot = snapshot
        self.run_dir = Path(run_dir)
        self.ckpt_dir = self.run_dir / "checkpoints"
        self.loss = D.wrap_ddp(_LossTerms(loss), ctx, cfg.find_unused_parameters)
        self.amp = autocast_dtype(cfg.precision, ctx.device)
        self.step = 0  # optimizer steps done
        self.batches = 0  # batches drawn from the iterator
        self._iter: Iterator | None = None
        self._clock = time.perf_counter()  # minutes() counts from here (moved back on resume)
        self._good: Path | None = None  # a checkpoint known to hold a finite, trainable state
        self._resumed_from: Path | None = None

    def minutes(self) -> float:
        """Wall-clock minutes of this run so far, the time before a resume included."""
        return (time.perf_counter() - self._clock) / 60.0

    # ---- checkpoints ----------------------------------------------------------------------------
    @property
    def last_path(self) -> Path:
        return self.ckpt_dir / "last.pt"

    def state(self, rng: list[dict]) -> dict:
        return {
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "ema": self.ema.state_dict() if self.ema else None,
            "rng": rng,  # one entry per rank: each rank draws its own noise
            "step": self.step,
            "batches": self.batches,
            "minutes": self.minutes(),
            "world_size": self.ctx.world_size,
            "history": self.logger.history.state_dict(),
            "extra": self.extra_state() if self.extra_state else {},
            "logger": self.logger.run_ids(),  # a resume logs into the same wandb run
            **{k: self.identity.get(k) for k in ("model_config", "layout", "split_id")},
            "layout_spec": self.identity.get("layout_spec"),  # the hand, so the policy rebuilds without its dataset
        }

    def save(self, name: str = "last.pt") -> Path | None:
        rng = D.gather_objects(capture_rng(self.generators), self.ctx)  # every rank takes part
        written = save_checkpoint(self.ckpt_dir / name, self.state(rng)) if self.ctx.is_main else None
        if name == "last.pt":  # rank 0 wrote it; the others hold identical weights
            self._good = self.last_path  # saved after a finite step: the guard runs before every update
        return written

    def resume(self, path: str | Path | None = None, *, checkpoint: Mapping[str, Any] | None = None,
               extend: bool = False) -> None:
        """Restore everything from ``path`` (default: this run's ``last.pt``); ``checkpoint`` is
        that file already loaded by :func:`load_for_resume`. ``extend``: see the module doc."""
        path = Path(path or self.last_path)
        ckpt = checkpoint if checkpoint is not None else load_checkpoint(
            path, **{k: self.identity.get(k) for k in ("model_config", "layout", "split_id")})
        if ckpt.get("world_size", 1) != self.ctx.world_size:
            raise CheckpointMismatchError(f"resume: checkpoint {path} was written with world_size "
                                          f"{ckpt.get('world_size')}, this run has {self.ctx.world_size}")
        load_state_checked(self.model, ckpt["model"], path)
        self.optimizer.load_state_dict(ckpt["optimizer"])
        self.scheduler.load_state_dict(ckpt["scheduler"])
        self._fit_schedule(path, int(ckpt["step"]), extend)
        if self.ema is not None:
            if ckpt["ema"] is None:
                raise ValueError(f"resume: {path} has no EMA state but this run has ema.enabled=true")
            self.ema.load_state_dict(ckpt["ema"])
        self.step, self.batches = int(ckpt["step"]), int(ckpt["batches"])
        self._clock = time.perf_counter() - 60.0 * float(ckpt.get("minutes", 0.0))  # older checkpoints: from now
        self.logger.history.load_state_dict(ckpt["history"], upto_step=self.step)
        if self.ctx.is_main:
            self.logger.rewind(self.step)
        self._iter = self.make_batches(self.batches)  # the iterator position
        restore_rng(ckpt["rng"][self.ctx.rank], self.generators)  # after opening the iterator, which may draw
        self._resumed_from, self._good = path, None

    def _fit_schedule(self, path: Path, step: int, extend: bool) -> None:
        """The loaded schedule must be planned for ``total_steps``; ``extend`` re-stretches it to it."""
        sched, total = self.scheduler, self.cfg.total_steps
        planned = {getattr(f, "total_steps", total) for f in getattr(sched, "lr_lambdas", [])}
        if not extend:
            if planned - {total}:
                raise CheckpointMismatchError(f"resume: checkpoint {path} plans its lr schedule over "
                                              f"{sorted(planned)} steps, this run over {total}; pass extend=true")
            return
        if total <= step:
            raise CheckpointMismatchError(f"extend=true: total steps {total} must exceed the checkpoint's step {step} ({path})")
        for f in sched.lr_lambdas:
            f.total_steps = total
        for group, base, f in zip(self.optimizer.param_groups, sched.base_lrs, sched.lr_lambdas):
            group["lr"] = base * f(sched.last_epoch)  # the lr of the coming step, as LambdaLR.step sets it
        sched._last_lr = [g["lr"] for g in self.optimizer.param_groups]

    # ---- one step -------------------------------------------------------------------------------
    def _next_batch(self) -> Any:
        if self._iter is None:
            self._iter = self.make_batches(self.batches)
        batch = next(self._iter)
        self.batches += 1
        return batch.to(self.ctx.device) if hasattr(batch, "to") else batch

    def _stop_if_nonfinite(self, terms: Mapping[str, torch.Tensor]) -> None:
        note = ""
        if self._good is None and self._resumed_from is not None:  # the resumed state itself gave it
            note = f"; this is the first step after resuming from {self._resumed_from}, which holds that state"
        try:
            check_finite(terms, self.step, str(self._good) if self._good is not None else None, note)
            local = None
        except NonFiniteLossError as e:
            local = e
        if D.any_across_ranks(local is not None, self.ctx):
            raise local or NonFiniteLossError(self.step, "a loss term on another rank", float("nan"))

    def train_step(self) -> dict[str, float]:
        self.model.train()
        t0 = time.perf_counter()
        batch = self._next_batch()
        t_data = time.perf_counter() - t0
        with torch.autocast(self.ctx.device.type, dtype=self.amp or torch.float32, enabled=self.amp is not None):
            out = self.loss(batch)
        terms = {k: v.float() for k, v in out.items() if k.startswith("loss_")}
        if not terms:
            raise ValueError(f"loss: returned no 'loss_*' terms, got keys {sorted(out)}")
        self._stop_if_nonfinite(terms)
        total = sum(terms.values())
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        params = [p for g in self.optimizer.param_groups for p in g["params"]]
        gnorm = torch.nn.utils.clip_grad_norm_(params, self.cfg.grad_clip)
        self._stop_if_nonfinite({"grad_norm": gnorm})
        if self._good is None:
            self._good = self._resumed_from  # it gave a finite step: it is a good checkpoint
        self.optimizer.step()
        self.scheduler.step()
        if self.ema is not None:
            self.ema.update(self.model)
        self.step += 1
        dt = time.perf_counter() - t0
        metrics = {k: v.item() for k, v in terms.items()}
        metrics.update({k: v.item() for k, v in out.items() if not k.startswith("loss_") and v.numel() == 1})
        metrics.update({"loss": total.item(), "grad_norm": gnorm.item(), "time/step_s": dt, "time/data_s": t_data})
        for g in self.optimizer.param_groups:
            metrics[f"lr/{g.get('name', 'main')}"] = g["lr"]
        return metrics

    # ---- the loop -------------------------------------------------------------------------------
    def _log(self, window: list[dict[str, float]], step: int) -> dict[str, float]:
        keys = window[-1].keys()
        mean = {k: sum(m[k] for m in window) / len(window) for k in keys}
        mean = D.mean_across_ranks(mean, self.ctx)
        step_s, data_s = mean.pop("time/step_s"), mean.pop("time/data_s")
        mean["time/steps_per_s"] = 1.0 / max(step_s, 1e-9)
        mean["time/samples_per_s"] = self.batch_size * self.ctx.world_size / max(step_s, 1e-9)
        mean["time/data_share"] = data_s / max(step_s, 1e-9)
        mean["time/minutes"] = self.minutes()
        self.logger.log(mean, step)
        return mean

    def _check_ranks(self) -> None:
        spread = D.weights_spread(self.model, self.ctx)
        if spread != 0.0:
            raise RuntimeError(f"DDP: ranks' weights differ by up to {spread:.3g} at step {self.step}")
        self.logger.log({"ddp/weights_spread": spread}, self.step)

    def _run_eval(self) -> None:
        if self.evaluate is not None and self.ctx.is_main:
            with preserved_rng(), torch.no_grad():
                self.model.eval()
                metrics = dict(self.evaluate(self.step))
                if self.ema is not None:  # the averaged weights too, side by side (eval/ema_<name>)
                    with self.ema.swapped_into(self.model):
                        metrics.update({k.replace("eval/", "eval/ema_", 1): v for k, v in self.evaluate(self.step).items()})
            best = self.best_value()
            self.logger.log(metrics, self.step)
            key = self.cfg.best_metric
            if key is not None and key in metrics and (best is None or metrics[key] < best):
                save_checkpoint(self.ckpt_dir / "best.pt", self.state([capture_rng(self.generators)]))
        D.barrier(self.ctx)

    def _snapshot(self) -> None:
        if self.snapshot is not None and self.ctx.is_main:
            self.snapshot(self.step, self.minutes())
        D.barrier(self.ctx)

    def best_value(self) -> float | None:
        """The lowest ``best_metric`` logged so far (a resumed run keeps its history)."""
        _, values = self.logger.history.series(self.cfg.best_metric) if self.cfg.best_metric else ([], [])
        return min(values) if values else None

    def run(self) -> dict[str, float]:
        cfg, window, last = self.cfg, [], {}
        if self.step == 0:
            self._clock = time.perf_counter()
        bar = progress(cfg.total_steps, self.step, desc="train", enabled=cfg.progress and self.ctx.is_main)
        try:
            while self.step < cfg.total_steps:
                window.append(self.train_step())
                bar.update(1)
                if self.step % cfg.log_every == 0 or self.step == cfg.total_steps:
                    last = self._log(window, self.step)
                    window = []
                    bar.set_postfix(loss=f"{last['loss']:.4g}", refresh=False)
                if cfg.check_ranks_every and self.step % cfg.check_ranks_every == 0:
                    self._check_ranks()
                if cfg.eval_every and self.step % cfg.eval_every == 0 and self.step < cfg.total_steps:
                    self._run_eval()
                if cfg.snapshot_every and self.step % cfg.snapshot_every == 0 and self.step < cfg.total_steps:
                    self._snapshot()
                if cfg.ckpt_every and self.step % cfg.ckpt_every == 0:
                    self.save()
        finally:
            bar.close()
        self._run_eval()
        if cfg.snapshot_every:
            self._snapshot()
        self.save()
        self.save("final.pt")
        return last
