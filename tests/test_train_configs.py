"""Training configs: found from any working directory, every group option composes, `-m` sweeps
run one job per value with its resolved config stored, and wandb logs offline."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_module

from retouch_rl.data.synthetic import write_synthetic_dataset
from retouch_rl.modules.configuration import VARIANTS, PolicyConfig
from retouch_rl.objectives.tpe_pretraining import TPEPretrainConfig
from retouch_rl.training.optim import build_optimizer

CLI = Path(sys.executable).parent / "retouch-rl"
TINY = ["model=tiny", "optim=tiny", "device=cpu", "num_threads=1", "steps=2", "batch_size=2", "log_every=1", "ckpt_every=2",
        "eval_batches=1", "progress=false"]


@pytest.mark.parametrize("model", ["tiny", "small", "paper"])
@pytest.mark.parametrize("optim", ["tiny", "small", "quickstart", "paper"])
def test_every_group_option_composes_from_another_working_directory(tmp_path, monkeypatch, model, optim):
    monkeypatch.chdir(tmp_path)  # nothing may depend on the checkout being the cwd
    with initialize_config_module("retouch_rl.configs", version_base="1.3"):
        for variant in sorted(VARIANTS):
            cfg = compose("train", overrides=[f"model={model}", f"variant={variant}", f"optim={optim}"])
            assert PolicyConfig.from_dict(cfg.model, cfg.variant).variant == variant
        for logger in ("wandb", "csv", "none"):
            assert "backends" in compose("train", overrides=[f"logger={logger}"]).logger
        for loss in ("three_head", "single_head"):
            cfg = compose("pretrain_tpe", overrides=[f"model={model}", f"pretrain_tpe_loss={loss}", f"optim={optim}"])
            assert TPEPretrainConfig(**cfg.pretrain_tpe_loss).heads == loss
    opt, sched = build_optimizer({"p": [torch.nn.Parameter(torch.zeros(1))]}, cfg.optim, total_steps=10)
    assert opt.param_groups[0]["lr"] == pytest.approx(cfg.optim.lr / max(1, cfg.optim.warmup_steps))


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("demos")
    write_synthetic_dataset(root, num_episodes=6, min_length=10, max_length=20, image_size=32)
    return root


def run_cli(args, cwd):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "WANDB_SILENT": "true"}
    proc = subprocess.run([str(CLI), *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def test_multirun_sweeps_variants_with_one_run_folder_each(data_dir, tmp_path):
    run_cli(["train", "-m", "variant=full,pi0", "logger=csv", f"data.dir={data_dir}", *TINY,
             f"hydra.sweep.dir={tmp_path / 'sweep'}"], cwd=tmp_path)
    for job, variant in (("0", "full"), ("1", "pi0")):
        run = tmp_path / "sweep" / job
        assert f"name: {variant}" in (run / "config.yaml").read_text()
        ckpt = torch.load(run / "checkpoints" / "final.pt", weights_only=True)
        assert ckpt["model_config"]["variant"] == variant
        assert ckpt["extra"]["config"]["variant"]["name"] == variant


def test_wandb_logs_offline_without_network(data_dir, tmp_path):
    run_cli(["train", "logger=wandb", f"data.dir={data_dir}", *TINY, f"out_dir={tmp_path / 'run'}"], cwd=tmp_path)
    offline = list((tmp_path / "run" / "wandb").glob("offline-run-*"))
    assert offline, sorted(p.name for p in (tmp_path / "run").rglob("*"))[:20]
    assert (tmp_path / "run" / "csv").is_dir()  # the wandb group also writes CSV
