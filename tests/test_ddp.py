"""DDP on 2 CPU ranks over loopback (gloo): disjoint shards, identical weights, rank-0 checkpoints."""
from __future__ import annotations

import os
import socket

import torch
import torch.multiprocessing as mp
from omegaconf import OmegaConf
from torch import nn

from retouch_rl.training.distributed import init_distributed, shutdown
from retouch_rl.training.logging import RunLogger
from retouch_rl.training.optim import build_optimizer
from retouch_rl.training.runtime import resolve_run_dir
from retouch_rl.training.trainer import LoopConfig, Trainer

OPTIM = {"lr": 1e-2, "lr_final": 1e-3, "warmup_steps": 1, "weight_decay": 0.01, "betas": [0.9, 0.999], "eps": 1e-8}
STEPS, PER_RANK = 3, 8


class MSELoss(nn.Module):
    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, batch):
        return {"loss_mse": (self.model(batch["x"]) - batch["y"]).pow(2).mean()}


def sharded_batches(rank: int, world: int, seed: int = 0, global_batch: int = 2 * PER_RANK):
    """Each step draws one global batch from a seeded stream; rank r keeps rows r::world."""
    gen = torch.Generator().manual_seed(seed)
    while True:
        x = torch.randn(global_batch, 5, generator=gen)
        y = x.sum(-1, keepdim=True).sin()
        yield {"x": x[rank::world], "y": y[rank::world], "rows": torch.arange(global_batch)[rank::world]}


def run(rank: int, world: int, port: int, out: str, loop_steps: int = STEPS, resume: bool = False,
        dropout: float = 0.0) -> None:
    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank),
                      MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(1)
    ctx = init_distributed("cpu")
    torch.manual_seed(rank)  # different init per rank: DDP must broadcast rank 0's weights
    model = nn.Sequential(nn.Linear(5, 16), nn.Tanh(), nn.Dropout(dropout), nn.Linear(16, 1))
    opt, sched = build_optimizer({"all": list(model.parameters())}, OPTIM, total_steps=STEPS)
    seen = []

    def batches(start):
        for k, b in enumerate(sharded_batches(ctx.rank, ctx.world_size)):
            if k >= start:
                seen.append(b.pop("rows"))
                yield b

    trainer = Trainer(LoopConfig(total_steps=loop_steps, log_every=1, ckpt_every=1, progress=False), model=model,
                      loss=MSELoss(model), optimizer=opt, scheduler=sched, make_batches=batches, ctx=ctx,
                      run_dir=os.path.join(out, "run"), logger=RunLogger({"backends": ["csv"]}, os.path.join(out, "run"), "ddp", enabled=ctx.is_main),
                      identity={"model_config": {}, "layout": None, "split_id": None}, batch_size=PER_RANK)
    if resume:
        trainer.resume()
    trainer.run()
    run_dir = str(resolve_run_dir(OmegaConf.create({"out_dir": f"dir_of_rank{rank}"}), "ddp", ctx))
    torch.save({"weights": model.state_dict(), "rows": torch.cat(seen), "run_dir": run_dir}, os.path.join(out, f"rank{rank}.pt"))
    shutdown(ctx)


_USED_PORTS: set[int] = set()


def free_port() -> int:
    """A free loopback port never handed out before in this session (a just-closed store's port
    may still be in TIME_WAIT)."""
    while True:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        if port not in _USED_PORTS:
            _USED_PORTS.add(port)
            return port


def test_two_cpu_ranks_end_with_identical_weights(tmp_path):
    mp.spawn(run, args=(2, free_port(), str(tmp_path)), nprocs=2, join=True)
    r0, r1 = (torch.load(tmp_path / f"rank{r}.pt", weights_only=True) for r in (0, 1))
    for k in r0["weights"]:
        assert torch.equal(r0["weights"][k], r1["weights"][k]), k
    assert r0["run_dir"] == r1["run_dir"] == "dir_of_rank0"  # every rank writes where rank 0 does
    # disjoint shards that together cover every sampled window
    assert set(r0["rows"].tolist()).isdisjoint(r1["rows"].tolist())
    assert len(set(r0["rows"].tolist()) | set(r1["rows"].tolist())) == 2 * PER_RANK
    # the averaged gradient equals one process on the whole global batch
    torch.manual_seed(0)
    ref = nn.Sequential(nn.Linear(5, 16), nn.Tanh(), nn.Dropout(0.0), nn.Linear(16, 1))
    opt, sched = build_optimizer({"all": list(ref.parameters())}, OPTIM, total_steps=STEPS)
    data = sharded_batches(0, 1)
    for _ in range(STEPS):
        b = next(data)
        opt.zero_grad()
        loss = (ref(b["x"]) - b["y"]).pow(2).mean()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(ref.parameters(), 1.0)
        opt.step()
        sched.step()
    for k, v in ref.state_dict().items():
        torch.testing.assert_close(r0["weights"][k], v, rtol=1e-5, atol=1e-6)
    # only rank 0 wrote checkpoints and logs
    ckpts = sorted(p.name for p in (tmp_path / "run" / "checkpoints").iterdir())
    assert ckpts == ["final.pt", "last.pt"]


def test_two_rank_resume_matches_uninterrupted_run(tmp_path):
    """Dropout draws from each rank's own RNG: a resume must restore every rank's state."""
    mp.spawn(run, args=(2, free_port(), str(tmp_path / "full"), STEPS, False, 0.3), nprocs=2, join=True)
    mp.spawn(run, args=(2, free_port(), str(tmp_path / "part"), 1, False, 0.3), nprocs=2, join=True)  # "killed"
    mp.spawn(run, args=(2, free_port(), str(tmp_path / "part"), STEPS, True, 0.3), nprocs=2, join=True)
    full, part = (torch.load(tmp_path / r / "run" / "checkpoints" / "final.pt", weights_only=True) for r in ("full", "part"))
    assert len(part["rng"]) == 2 and not torch.equal(part["rng"][0]["torch"], part["rng"][1]["torch"])
    assert torch.equal(full["history"]["loss_mse"], part["history"]["loss_mse"])
    for k, v in full["model"].items():
        assert torch.equal(v, part["model"][k]), k


def test_torchrun_two_cpu_ranks_train_recipe(tmp_path):
    """`torchrun --nproc_per_node=2 --no-python retouch-rl train ...` with gloo on loopback; no
    out_dir, so both ranks must agree on rank 0's run folder, and rank 1 creates none."""
    import subprocess
    import sys
    from pathlib import Path

    from retouch_rl.data.synthetic import write_synthetic_dataset

    write_synthetic_dataset(tmp_path / "demos", num_episodes=6, min_length=10, max_length=20, image_size=32)
    cli = Path(sys.executable).parent / "retouch-rl"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", "--no-python",
           str(cli), "train", "model=tiny", "optim=tiny", "logger=csv", f"data.dir={tmp_path / 'demos'}",
           "device=cpu", "num_threads=1", "steps=3", "batch_size=2", "log_every=1", "ckpt_every=3",
           "check_ranks_every=1", "eval_batches=1", "progress=false"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    runs = [p for p in (tmp_path / "runs" / "train").glob("*/*") if p.is_dir()]
    assert len(runs) == 1, runs  # rank 1 made no folder of its own
    assert sorted(p.name for p in tmp_path.iterdir()) == ["demos", "runs"]  # and nothing in the cwd
    run = runs[0]
    assert (run / ".hydra" / "config.yaml").is_file() and (run / "config.yaml").is_file()
    assert f"retouch-rl train: wrote {run}" in proc.stdout and proc.stdout.count("wrote") == 1
    ckpt = torch.load(run / "checkpoints" / "final.pt", weights_only=True)
    spread = ckpt["history"]["ddp/weights_spread"]
    assert spread[:, 0].tolist() == [1.0, 2.0, 3.0] and spread[:, 1].abs().max() == 0.0
    written = sorted(p.name for p in (run / "checkpoints").iterdir())
    assert written == ["best.pt", "final.pt", "last.pt"]  # rank 0's: best by eval/fae_mse
    assert ckpt["history"]["time/samples_per_s"].shape == (3, 2)  # rank 0 logged each step once
