"""The resume contract of `retouch-rl train`: a resume reproduces the interrupted run or is refused
before it writes anything, naming each differing field; `extend=true` continues to a new step budget
on a re-stretched schedule; bad values are refused before any work; a SIGKILL during a checkpoint
save loses nothing and leaves nothing behind after the rerun."""
from __future__ import annotations

import hashlib
import math
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_module

from retouch_rl.collectors.policy_loading import load_policy
from retouch_rl.data.synthetic import write_synthetic_dataset
from retouch_rl.recipes import train
from retouch_rl.training.checkpoint import CheckpointMismatchError, load_checkpoint, save_checkpoint
from retouch_rl.training.nan_guard import NonFiniteLossError
from retouch_rl.training.schedule import WarmupCosine

BASE = ["model=tiny", "optim=tiny", "logger=csv", "device=cpu", "num_threads=1", "batch_size=4", "steps=8",
        "log_every=1", "ckpt_every=4", "eval_every=0", "eval_batches=1", "freeze_tpe_steps=0", "progress=false"]


def config(data_dir, out_dir, *overrides):
    with initialize_config_module("retouch_rl.configs", version_base="1.3"):
        return compose("train", overrides=[*BASE, f"data.dir={data_dir}", f"out_dir={out_dir}", *overrides])


def digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def history(run: Path, name: str = "final.pt") -> dict:
    ckpt = load_checkpoint(run / "checkpoints" / name)
    return {k: v.tolist() for k, v in ckpt["history"].items() if not k.startswith("time/")}


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("demos")
    write_synthetic_dataset(root, num_episodes=8, min_length=20, max_length=30, image_size=32, seed=0)
    return root


@pytest.fixture(scope="module")
def finished(data_dir, tmp_path_factory):
    """A finished 8-step run (copy it before changing it)."""
    run = tmp_path_factory.mktemp("finished") / "run"
    train.main(config(data_dir, run))
    return run


def copy_of(run: Path, tmp_path: Path) -> Path:
    out = tmp_path / "run"
    shutil.copytree(run, out)
    return out


# ---- refused resumes ------------------------------------------------------------------------------
@pytest.mark.parametrize("override, message", [
    ("steps=12", r"steps: checkpoint 8 vs this run 12.*extend=true"),
    ("batch_size=2", r"batch_size: checkpoint 4 vs this run 2"),
    ("seed=3", r"seed: checkpoint 0 vs this run 3"),
    ("optim.lr=0.5", r"optim\.lr: checkpoint 0\.003 vs this run 0\.5"),
    ("state_noise=0.1", r"state_noise: checkpoint 0\.0 vs this run 0\.1"),
    ("num_threads=2", r"num_threads: checkpoint 1 vs this run 2"),  # threads split float sums differently
])
def test_resume_with_a_changed_field_is_refused_naming_both_values_and_writes_nothing(
        data_dir, finished, tmp_path, override, message):
    run = copy_of(finished, tmp_path)
    before = digest(run)
    with pytest.raises(CheckpointMismatchError, match=message) as err:
        train.main(config(data_dir, run, "resume=true", "logger=wandb", override))  # wandb: a folder it must not make
    assert "\n" not in str(err.value)
    assert digest(run) == before  # config.yaml not rewritten, no logger folder, no checkpoint touched


def test_every_differing_field_is_named_in_one_line(data_dir, finished, tmp_path):
    run = copy_of(finished, tmp_path)
    with pytest.raises(CheckpointMismatchError) as err:
        train.main(config(data_dir, run, "resume=true", "batch_size=2", "seed=3"))
    assert "batch_size: checkpoint 4 vs this run 2" in str(err.value) and "seed: checkpoint 0 vs this run 3" in str(err.value)


def test_a_refused_model_change_leaves_the_run_record_as_it_was(data_dir, finished, tmp_path):
    run = copy_of(finished, tmp_path)
    before = digest(run)
    with pytest.raises(CheckpointMismatchError, match="model config"):
        train.main(config(data_dir, run, "resume=true", "model=small"))
    assert digest(run) == before


def test_resume_may_change_how_the_run_is_executed_and_reported(data_dir, tmp_path, interrupt_at):
    train.main(config(data_dir, tmp_path / "full"))
    interrupt_at(6)
    with pytest.raises(KeyboardInterrupt):
        train.main(config(data_dir, tmp_path / "part"))
    interrupt_at(None)
    moved = tmp_path / "moved_demos"
    shutil.copytree(data_dir, moved)  # the same dataset at another path: its split id is what counts
    train.main(config(moved, tmp_path / "part", "resume=true", "progress=true", "ckpt_every=2",
                      "logger=none"))
    assert history(tmp_path / "full") == history(tmp_path / "part")


# ---- extend ---------------------------------------------------------------------------------------
def test_extend_continues_on_the_restretched_schedule_not_stuck_at_lr_final(data_dir, finished, tmp_path):
    run = copy_of(finished, tmp_path)
    assert history(run)["lr/policy"][-1][1] == pytest.approx(3e-4)  # the finished run ends at lr_final
    train.main(config(data_dir, run, "resume=true", "extend=true", "steps=16"))
    lrs = dict((int(s), v) for s, v in history(run)["lr/policy"])
    stretched = WarmupCosine(warmup_steps=5, total_steps=16, lr_peak=3e-3, lr_final=3e-4)
    for s in range(8, 17):  # logged after step s: the lr of the next update, index s
        assert lrs[s] == pytest.approx(stretched.lr(s) if s > 8 else 3e-4), s
    assert lrs[9] > 2 * 3e-4 and lrs[16] == pytest.approx(3e-4)
    assert load_checkpoint(run / "checkpoints" / "final.pt")["step"] == 16


def test_an_extended_run_is_deterministic(data_dir, finished, tmp_path):
    a, b = copy_of(finished, tmp_path / "a"), copy_of(finished, tmp_path / "b")
    for run in (a, b):
        train.main(config(data_dir, run, "resume=true", "extend=true", "steps=12"))
    assert history(a) == history(b)
    wa, wb = (load_checkpoint(r / "checkpoints" / "final.pt")["model"] for r in (a, b))
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


def test_a_killed_extended_run_resumes_exactly(data_dir, finished, tmp_path, interrupt_at):
    full, part = copy_of(finished, tmp_path / "full"), copy_of(finished, tmp_path / "part")
    train.main(config(data_dir, full, "resume=true", "extend=true", "steps=16"))
    interrupt_at(14)
    with pytest.raises(KeyboardInterrupt):
        train.main(config(data_dir, part, "resume=true", "extend=true", "steps=16"))
    interrupt_at(None)
    train.main(config(data_dir, part, "resume=true", "steps=16"))  # its checkpoint now plans 16 steps
    assert history(full) == history(part)


@pytest.mark.parametrize("overrides, message", [
    (("extend=true", "steps=12"), r"extend=true: .*needs resume=true"),
    (("resume=true", "extend=true", "steps=8"), r"extend=true: steps 8 must exceed the checkpoint's step 8"),
])
def test_extend_is_refused_without_resume_or_without_more_steps(data_dir, finished, tmp_path, overrides, message):
    run = copy_of(finished, tmp_path)
    before = digest(run)
    with pytest.raises(ValueError, match=message):
        train.main(config(data_dir, run, *overrides))
    assert digest(run) == before


# ---- bad values before any work -------------------------------------------------------------------
@pytest.mark.parametrize("override, message", [
    ("optim.grad_clip=-1", r"optim\.grad_clip: expected a finite number in \(0\.0, inf\), got -1"),
    ("optim.grad_clip=0", r"optim\.grad_clip"),
    ("optim.grad_clip=nan", r"optim\.grad_clip: .* got nan"),
    ("eval_batches=0", r"eval_batches: expected an integer >= 1, got 0"),
    ("log_every=0", r"log_every: expected an integer >= 1, got 0"),
    ("steps=-3", r"steps: expected an integer >= 1, got -3"),
    ("seed=-1", r"seed: expected an integer >= 0, got -1"),
    ("batch_size=0", r"batch_size: expected an integer >= 1"),
    ("optim.lr=-1e-3", r"optim\.lr: "),
    ("optim.lr_final=1.0", r"optim\.lr_final: "),
    ("ema.decay=1.5", r"ema\.decay: "),
    ("ckpt_every=3", r"ckpt_every \(3\) must be a multiple of log_every \(2\)"),
])
def test_a_bad_value_is_refused_before_any_work_naming_the_field(data_dir, tmp_path, override, message):
    extra = ("log_every=2",) if override.startswith("ckpt_every") else ()
    with pytest.raises(ValueError, match=message) as err:
        train.main(config(data_dir, tmp_path / "run", *extra, override))
    assert "\n" not in str(err.value) and not (tmp_path / "run").exists()


def test_data_dir_naming_a_file_is_refused_naming_data_dir(tmp_path):
    (tmp_path / "afile.txt").write_text("not a dataset\n")
    with pytest.raises(ValueError, match=r"data\.dir: .*afile\.txt is a file"):
        train.main(config(tmp_path / "afile.txt", tmp_path / "run"))
    assert not (tmp_path / "run").exists()


def test_a_fresh_run_into_an_existing_run_is_refused_before_any_write(data_dir, finished, tmp_path):
    run = copy_of(finished, tmp_path)
    before = digest(run)
    with pytest.raises(FileExistsError, match="resume=true"):
        train.main(config(data_dir, run, "logger=wandb"))
    assert digest(run) == before


# ---- wandb: one run across a resume ---------------------------------------------------------------
def test_a_resume_logs_into_the_same_wandb_run(data_dir, tmp_path, monkeypatch, interrupt_at):
    monkeypatch.setenv("WANDB_MODE", "offline")
    interrupt_at(6)
    with pytest.raises(KeyboardInterrupt):
        train.main(config(data_dir, tmp_path / "run", "logger=wandb"))
    interrupt_at(None)
    wandb_id = load_checkpoint(tmp_path / "run" / "checkpoints" / "last.pt")["logger"]["wandb"]
    train.main(config(data_dir, tmp_path / "run", "logger=wandb", "resume=true"))
    runs = sorted(p.name for p in (tmp_path / "run" / "wandb").glob("offline-run-*"))
    assert len(runs) == 2 and all(wandb_id in name for name in runs), runs
    assert load_checkpoint(tmp_path / "run" / "checkpoints" / "final.pt")["logger"]["wandb"] == wandb_id


# ---- a checkpoint that gives NaN is not called good -----------------------------------------------
def test_a_resumed_checkpoint_that_gives_nan_is_not_called_the_last_good_one(data_dir, tmp_path, interrupt_at):
    interrupt_at(6)
    with pytest.raises(KeyboardInterrupt):
        train.main(config(data_dir, tmp_path / "run"))
    interrupt_at(None)
    last = tmp_path / "run" / "checkpoints" / "last.pt"
    ckpt = load_checkpoint(last)
    name = next(k for k, v in ckpt["model"].items() if k.startswith("fae.") and v.is_floating_point() and v.dim() == 2)
    ckpt["model"][name] = torch.full_like(ckpt["model"][name], math.nan)
    save_checkpoint(last, ckpt)  # sealed, so its digest is valid: only the values are bad
    with pytest.raises(NonFiniteLossError) as err:
        train.main(config(data_dir, tmp_path / "run", "resume=true"))
    assert "last good checkpoint" not in str(err.value)
    assert f"first step after resuming from {last}" in str(err.value)


# ---- SIGKILL during a save ------------------------------------------------------------------------
KILLED_RUN = textwrap.dedent("""
    import sys
    from hydra import compose, initialize_config_module
    from retouch_rl.recipes import train
    with initialize_config_module("retouch_rl.configs", version_base="1.3"):
        cfg = compose("train", overrides=sys.argv[1:])
    train.main(cfg)
""")


def _kill_during_a_save(argv: list[str], ckpt_dir: Path, timeout: float = 120.0) -> bool:
    """Start a training subprocess; SIGKILL it the moment a temp file of a save after the first
    appears. True when the kill left one behind (the save was cut short)."""
    proc = subprocess.Popen([sys.executable, "-c", KILLED_RUN, *argv], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, env={**os.environ, "OMP_NUM_THREADS": "1"})
    deadline = time.monotonic() + timeout
    try:
        while proc.poll() is None and time.monotonic() < deadline:
            names = os.listdir(ckpt_dir) if ckpt_dir.is_dir() else []
            if "last.pt" in names and any(n.startswith(".last.") for n in names):
                os.kill(proc.pid, signal.SIGKILL)
                break
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    return any(n.startswith(".") for n in os.listdir(ckpt_dir)) if ckpt_dir.is_dir() else False


def test_a_sigkill_during_a_save_loses_nothing_and_the_rerun_cleans_up(data_dir, tmp_path):
    from retouch_rl.collectors.evaluation import EvalPlan, evaluate
    from retouch_rl.collectors.multirate_policy import MultiRatePolicy

    run = tmp_path / "run"
    argv = [*BASE, f"data.dir={data_dir}", f"out_dir={run}", "steps=40", "ckpt_every=1"]
    left_temp = False
    for _ in range(3):  # the temp file lives for milliseconds: try again if the kill came too late
        shutil.rmtree(run, ignore_errors=True)
        left_temp = _kill_during_a_save(argv, run / "checkpoints")
        if left_temp and (run / "checkpoints" / "last.pt").is_file():
            break
    assert left_temp, "never caught a save in progress"
    temps = [p for p in (run / "checkpoints").iterdir() if p.name.startswith(".")]
    assert temps and all(p.name.startswith(".last.") and p.suffix == ".pt" for p in temps)
    kept = load_checkpoint(run / "checkpoints" / "last.pt")  # the last good checkpoint is whole
    assert 1 <= kept["step"] < 40

    policy = load_policy(run)  # never the temp file, though it is the newest
    assert policy.cfg.name == "tiny"
    task = policy.cfg.task_names[0]  # a task of its synthetic training data
    plan = EvalPlan(plan={"standard": [task]}, rollouts=1, image_size=32, videos=0, max_steps=3,
                    out_dir=tmp_path / "eval")
    table = evaluate(lambda: MultiRatePolicy(policy, "blocking"), plan, label="killed")
    assert len(table.scores["standard"][task]) == 1

    train.main(config(data_dir, run, "resume=true", "steps=40", "ckpt_every=1"))
    assert load_checkpoint(run / "checkpoints" / "final.pt")["step"] == 40
    assert not [p for p in (run / "checkpoints").iterdir() if p.name.startswith(".")]
