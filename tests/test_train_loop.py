"""The shared training loop on a small real model: schedule, EMA, NaN guard, resume equivalence."""
from __future__ import annotations

import itertools
import math
import random

import numpy as np
import pytest
import torch
from torch import nn

from retouch_rl.training.distributed import DistContext
from retouch_rl.training.ema import EMA
from retouch_rl.training.logging import RunLogger
from retouch_rl.training.nan_guard import NonFiniteLossError
from retouch_rl.training.optim import build_optimizer
from retouch_rl.training.schedule import WarmupCosine
from retouch_rl.training.trainer import LoopConfig, Trainer

OPTIM = {"lr": 3e-2, "lr_final": 3e-3, "warmup_steps": 3, "weight_decay": 0.01, "betas": [0.9, 0.999], "eps": 1e-8}


class Regressor(nn.Module):
    """Uses dropout (global torch RNG) so a resume must restore the global state too."""

    def __init__(self):
        super().__init__()
        self.encoder = nn.Sequential(nn.Linear(6, 32), nn.SiLU())
        self.head = nn.Sequential(nn.Dropout(0.2), nn.Linear(32, 2))

    def forward(self, x):
        return self.head(self.encoder(x))


class RegressionLoss(nn.Module):
    def __init__(self, model, nan_at: int | None = None):
        super().__init__()
        self.model, self.nan_at, self.calls = model, nan_at, 0

    def forward(self, batch):
        pred = self.model(batch["x"])
        self.calls += 1
        mse = (pred - batch["y"]).pow(2).mean()
        if self.nan_at is not None and self.calls > self.nan_at:
            mse = mse * float("nan")
        return {"loss_mse": mse, "loss_l1": 0.1 * (pred - batch["y"]).abs().mean()}


def batches(seed: int, start: int = 0, batch_size: int = 16):
    """An endless seeded stream from batch ``start``; numpy and python noise exercise their RNGs."""
    w = torch.randn(6, 2, generator=torch.Generator().manual_seed(seed))
    for k in itertools.count(start):
        x = torch.randn(batch_size, 6, generator=torch.Generator().manual_seed(seed * 100_003 + k))
        jitter = torch.from_numpy(np.random.normal(0, 0.01, size=(batch_size, 2))).float()
        yield {"x": x, "y": x @ w + jitter + random.gauss(0, 0.01)}


def make_trainer(tmp_path, total=12, ckpt_every=4, nan_at=None, ema=False, seed=0, init_seed=0):
    torch.manual_seed(init_seed)
    np.random.seed(init_seed)
    random.seed(init_seed)
    model = Regressor()
    opt, sched = build_optimizer({"encoder": list(model.encoder.parameters()), "head": list(model.head.parameters())},
                                 OPTIM, total_steps=total, frozen_steps={"encoder": 4})
    logger = RunLogger({"backends": ["csv"]}, tmp_path, "toy")
    return Trainer(
        LoopConfig(total_steps=total, log_every=1, ckpt_every=ckpt_every, progress=False),
        model=model, loss=RegressionLoss(model, nan_at), optimizer=opt, scheduler=sched,
        make_batches=lambda start: batches(seed, start), ctx=DistContext(), run_dir=tmp_path, logger=logger,
        identity={"model_config": {"width": 32}, "layout": "toy-layout", "split_id": "split-a"},
        ema=EMA(model, 0.9) if ema else None, batch_size=16,
    )


def test_schedule_warms_up_then_decays_to_final():
    s = WarmupCosine(warmup_steps=10, total_steps=110, lr_peak=2.5e-5, lr_final=2.5e-6)
    assert s.lr(0) == pytest.approx(2.5e-6) and s.lr(9) == pytest.approx(2.5e-5)
    assert s.lr(60) == pytest.approx(2.5e-6 + 0.5 * (2.5e-5 - 2.5e-6))
    assert s.lr(110) == pytest.approx(2.5e-6) and s.lr(10_000) == pytest.approx(2.5e-6)
    lrs = [s.lr(k) for k in range(10, 111)]
    assert all(a >= b for a, b in zip(lrs, lrs[1:]))
    assert WarmupCosine(10, 110, 1.0, 0.1, frozen_steps=5).lr(4) == 0.0


def test_schedule_rejects_bad_numbers():
    with pytest.raises(ValueError, match="lr_final"):
        WarmupCosine(1, 10, lr_peak=1e-5, lr_final=1e-4)
    with pytest.raises(ValueError, match="total_steps"):
        WarmupCosine(1, 0, 1.0, 0.1)


def test_frozen_group_keeps_its_weights_exactly(tmp_path):
    t = make_trainer(tmp_path, total=6, ckpt_every=0)
    enc0 = [p.detach().clone() for p in t.model.encoder.parameters()]
    head0 = [p.detach().clone() for p in t.model.head.parameters()]
    for _ in range(4):
        t.train_step()
    assert all(torch.equal(a, b) for a, b in zip(enc0, t.model.encoder.parameters()))
    assert not all(torch.equal(a, b) for a, b in zip(head0, t.model.head.parameters()))
    t.train_step()
    assert not all(torch.equal(a, b) for a, b in zip(enc0, t.model.encoder.parameters()))


def test_ema_tracks_an_average_of_the_weights():
    model = nn.Linear(3, 1)
    ema = EMA(model, decay=0.5, warm_start=False)
    w0 = model.weight.detach().clone()
    with torch.no_grad():
        model.weight.add_(1.0)
    ema.update(model)
    assert torch.allclose(ema.shadow["weight"], w0 + 0.5)
    with ema.swapped_into(model):
        assert torch.allclose(model.weight, w0 + 0.5)
    assert torch.allclose(model.weight, w0 + 1.0)


def test_loss_falls_on_a_small_real_model(tmp_path):
    t = make_trainer(tmp_path, total=40, ckpt_every=0)
    t.run()
    _, losses = t.logger.history.series("loss_mse")
    assert sum(losses[-5:]) / 5 < 0.5 * sum(losses[:5]) / 5
    assert (tmp_path / "checkpoints" / "final.pt").is_file()
    assert (tmp_path / "csv" / "toy" / "scalars" / "loss_mse.csv").is_file()


def test_resume_matches_uninterrupted_run(tmp_path):
    full = make_trainer(tmp_path / "full", ema=True)
    full.run()
    # "killed" after the step-8 checkpoint: run to 8, then a fresh process resumes from disk
    part = make_trainer(tmp_path / "part", ema=True)
    part.cfg.total_steps = 8
    part.run()
    resumed = make_trainer(tmp_path / "part", ema=True, init_seed=123)  # other init and RNG: all restored
    resumed.resume()
    assert resumed.step == 8 and resumed.batches == 8
    resumed.run()
    for term in ("loss_mse", "loss_l1", "grad_norm", "lr/encoder"):
        assert full.logger.history.series(term) == resumed.logger.history.series(term), term
    for a, b in zip(full.model.state_dict().values(), resumed.model.state_dict().values()):
        assert torch.equal(a, b)
    for k, v in full.ema.shadow.items():
        assert torch.equal(v, resumed.ema.shadow[k])


def test_nan_loss_stops_with_step_and_term_and_keeps_last_checkpoint(tmp_path):
    t = make_trainer(tmp_path, total=12, ckpt_every=4, nan_at=6)
    with pytest.raises(NonFiniteLossError, match=r"loss_mse is nan at step 6.*last\.pt") as err:
        t.run()
    assert err.value.step == 6 and err.value.term == "loss_mse"
    kept = torch.load(tmp_path / "checkpoints" / "last.pt", weights_only=True)
    assert kept["step"] == 4
    assert all(torch.isfinite(v).all() for v in kept["model"].values())
    assert not math.isnan(t.model.head[1].weight.sum().item())


def test_precision_is_float32_on_cpu_and_bf16_is_refused_there():
    from retouch_rl.training.trainer import autocast_dtype

    cpu = torch.device("cpu")
    assert autocast_dtype("auto", cpu) is None and autocast_dtype("fp32", cpu) is None
    with pytest.raises(ValueError, match="bf16"):
        autocast_dtype("bf16", cpu)
    with pytest.raises(ValueError, match="precision"):
        LoopConfig(total_steps=1, precision="fp16")


def test_checkpoint_cadence_must_align_with_logging():
    with pytest.raises(ValueError, match="multiple of log_every"):
        LoopConfig(total_steps=10, log_every=3, ckpt_every=4)


def test_the_lowest_evaluation_of_best_metric_is_kept_as_best_pt(tmp_path):
    trainer = make_trainer(tmp_path, total=12, ckpt_every=4)
    scores = {3: 2.0, 6: 1.0, 9: 1.5, 12: 3.0}  # the best is step 6's
    trainer.evaluate = lambda step: {"eval/fae_mse": scores[step]}
    trainer.cfg.eval_every, trainer.cfg.best_metric = 3, "eval/fae_mse"
    trainer.run()
    best = torch.load(tmp_path / "checkpoints" / "best.pt", weights_only=True)
    assert best["step"] == 6 and trainer.best_value() == 1.0


def test_with_ema_the_held_out_metrics_are_logged_for_the_averaged_weights_too(tmp_path):
    t = make_trainer(tmp_path, total=6, ckpt_every=0, ema=True)
    t.evaluate = lambda step: {"eval/weight_sum": float(sum(p.detach().sum() for p in t.model.parameters()))}
    t.cfg.eval_every = 3
    t.run()
    _, raw = t.logger.history.series("eval/weight_sum")
    _, averaged = t.logger.history.series("eval/ema_weight_sum")
    assert len(raw) == len(averaged) == 2
    shadow = sum(v.sum() for k, v in t.ema.shadow.items() if k in dict(t.model.named_parameters()))
    assert averaged[-1] == pytest.approx(float(shadow)) and averaged[-1] != pytest.approx(raw[-1])
    assert raw[-1] == pytest.approx(float(sum(p.detach().sum() for p in t.model.parameters())))  # weights swapped back


def test_snapshots_every_n_steps_and_at_the_end_and_minutes_carry_over_a_resume(tmp_path):
    from retouch_rl.training.checkpoint import load_checkpoint, save_checkpoint

    seen = []
    part = make_trainer(tmp_path, total=8, ckpt_every=4)
    part.cfg.snapshot_every, part.snapshot = 3, lambda step, minutes: seen.append((step, minutes))
    part.run()
    assert [s for s, _ in seen] == [3, 6, 8]  # every 3 steps, and the last one
    assert all(0 <= a <= b for (_, a), (_, b) in zip(seen, seen[1:]))
    last = part.last_path
    ckpt = load_checkpoint(last)
    assert ckpt["minutes"] >= seen[-1][1]
    save_checkpoint(last, {**ckpt, "minutes": 5.0})  # as if the first part had run five minutes
    resumed = make_trainer(tmp_path, total=10, ckpt_every=4)
    resumed.cfg.snapshot_every, resumed.snapshot = 3, lambda step, minutes: seen.append((step, minutes))
    resumed.resume(extend=True)  # 8 -> 10 steps
    assert 5.0 <= resumed.minutes() < 5.5
    resumed.run()
    assert seen[3][0] == 9 and seen[4][0] == 10 and seen[3][1] >= 5.0  # the resumed clock goes on from 5 min
    with pytest.raises(ValueError, match="snapshot_every"):
        LoopConfig(total_steps=4, snapshot_every=-1)
