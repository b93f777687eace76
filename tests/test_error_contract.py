"""The error contract, in one place: every bad input a user can hand the CLI ends in exit status 2,
one stderr line naming the field or file, no traceback, and no file of the user's changed.

The cases are the ones a fuzzing pass of the landed code found as tracebacks, silent acceptance or
state that blocked the correct rerun (issue 19). Each runs the real recipe in-process through
``retouch_rl.cli.main`` against real files: a small generated dataset, a tiny trained run, and
damaged copies of both.
"""
from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_module

from retouch_rl.cli import main
from retouch_rl.data.synthetic import write_synthetic_dataset
from retouch_rl.recipes import train
from retouch_rl.training.checkpoint import load_checkpoint, save_checkpoint

TRAIN = ["model=tiny", "optim=tiny", "logger=csv", "device=cpu", "num_threads=1", "batch_size=4", "log_every=1",
         "ckpt_every=2", "eval_every=0", "eval_batches=1", "freeze_tpe_steps=0", "progress=false"]


def _tiny_run(data: Path, out: Path) -> None:
    with initialize_config_module("retouch_rl.configs", version_base="1.3"):
        cfg = compose("train", overrides=[*TRAIN, f"data.dir={data}", f"out_dir={out}", "steps=4"])
    train.main(cfg)


def _damaged_checkpoints(world: Path, last: Path) -> None:
    blob = last.read_bytes()
    (world / "truncated.pt").write_bytes(blob[: len(blob) // 2])
    (world / "flipped.pt").write_bytes(blob[:-64] + bytes(b ^ 0x5A for b in blob[-64:]))
    torch.save({"version": 1, "model": _Payload()}, world / "pickle.pt")
    ckpt = load_checkpoint(last)
    first = next(iter(ckpt["model"]))
    ckpt["model"]["no_such.weight"] = ckpt["model"].pop(first)
    save_checkpoint(world / "mismatch.pt", {k: v for k, v in ckpt.items() if k not in ("version", "sha256")})


def _damaged_exports(world: Path, export: Path) -> None:
    bad = world / "bad_export"
    shutil.copytree(export, bad)
    weights = bad / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:100])
    bad_cfg = world / "bad_config_export"
    shutil.copytree(export, bad_cfg)
    (bad_cfg / "config.json").write_text("{not json")


def _damaged_datasets(world: Path, data: Path) -> None:
    no_key = world / "stats_missing_key"
    shutil.copytree(data, no_key)
    stats = json.loads((no_key / "stats.json").read_text())
    stats.pop("sha256")
    stats.pop("taxel_mean")
    (no_key / "stats.json").write_text(json.dumps(stats))
    zero = world / "stats_zero_std"
    shutil.copytree(data, zero)
    stats = json.loads((zero / "stats.json").read_text())
    stats.pop("sha256")  # as a hand edit would: the std check itself must catch it
    stats["taxel_std"] = [0.0 for _ in stats["taxel_std"]]
    (zero / "stats.json").write_text(json.dumps(stats))
    flipped = world / "edited_meta"
    shutil.copytree(data, flipped)
    meta = json.loads((flipped / "meta.json").read_text())
    meta["fps"] = meta["fps"] + 1  # parses, plausible, wrong
    (flipped / "meta.json").write_text(json.dumps(meta))
    extra = world / "extra_file"
    shutil.copytree(data, extra)
    (extra / "episodes" / "ep_000000" / "pickle.pkl").write_bytes(b"\x80\x04K\x01.")


class _Payload:
    """A pickle whose load would create a file: a checkpoint must never run it."""

    def __reduce__(self):
        return (Path.touch, (Path("PICKLE_RAN"),))


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    world = tmp_path_factory.mktemp("world")
    data = world / "demos"
    write_synthetic_dataset(data, num_episodes=9, min_length=20, max_length=30, image_size=32, seed=0)
    _tiny_run(data, world / "run")
    _damaged_checkpoints(world, world / "run" / "checkpoints" / "last.pt")
    _damaged_exports(world, world / "run" / "policy.safetensors")
    _damaged_datasets(world, data)
    (world / "afile.txt").write_text("not a folder\n")
    (world / "bad.yaml").write_text("name: [unclosed\n  fingers: {")
    (world / "bad.json").write_text('{"name": "x", "fingers": ')
    return world


def _digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def _train(*args: str) -> list[str]:
    return ["train", *TRAIN, "data.dir={world}/demos", "steps=4", *args]


def _dagger(*args: str) -> list[str]:
    return ["dagger", "checkpoint={world}/run", "data.dir={world}/demos", "tasks=[BottleGrasp]", "settings=[pull]",
            "out_dir={world}/fresh", *args]


# (case id, argv with {world} for the fixture folder, text the one line must contain)
CASES = [
    ("collect-one-episode", ["collect", "task=ButtonPress", "episodes=1", "out_dir={world}/new_demos"], "episodes: expected >= 2"),
    ("collect-image-size", ["collect", "task=ButtonPress", "episodes=2", "image_size=7", "out_dir={world}/new_demos"],
     "image_size"),
    ("collect-out-is-a-file", ["collect", "task=ButtonPress", "episodes=2", "out_dir={world}/afile.txt"], "afile.txt"),
    ("collect-frames-per-batch", ["collect", "task=ButtonPress", "episodes=2", "frames_per_batch=0",
                                  "out_dir={world}/new_demos"], "frames_per_batch"),
    ("train-existing-out-dir", _train("out_dir={world}/run"), "resume=true"),
    ("train-resume-new-steps", _train("out_dir={world}/run", "resume=true", "steps=6"), "steps"),
    ("train-resume-new-batch-size", _train("out_dir={world}/run", "resume=true", "batch_size=2"), "batch_size"),
    ("train-resume-new-seed", _train("out_dir={world}/run", "resume=true", "seed=3"), "seed"),
    ("train-resume-new-lr", _train("out_dir={world}/run", "resume=true", "optim.lr=0.5"), "optim.lr"),
    ("train-grad-clip", _train("out_dir={world}/fresh", "optim.grad_clip=-1"), "grad_clip"),
    ("train-eval-batches", _train("out_dir={world}/fresh", "eval_batches=0"), "eval_batches"),
    ("train-log-every", _train("out_dir={world}/fresh", "log_every=0"), "log_every"),
    ("train-steps", _train("out_dir={world}/fresh", "steps=0"), "steps"),
    ("train-seed", _train("out_dir={world}/fresh", "seed=-1"), "seed"),
    ("train-data-dir-is-a-file", ["train", *TRAIN, "data.dir={world}/afile.txt", "out_dir={world}/fresh"],
     "data.dir"),
    ("train-tpe-init", _train("out_dir={world}/fresh", "tpe_init={world}/afile.txt"), "afile.txt"),
    ("train-extend-without-resume", _train("out_dir={world}/fresh", "extend=true"), "extend=true"),
    ("train-resume-other-model", _train("out_dir={world}/run", "resume=true", "model=small"), "model config"),
    ("pretrain-grad-clip", ["pretrain_tpe", "model=tiny", "logger=csv", "data.dir={world}/demos",
                            "out_dir={world}/fresh", "optim.grad_clip=-1"], "grad_clip"),
    ("train-stats-missing-key", ["train", *TRAIN, "data.dir={world}/stats_missing_key", "out_dir={world}/fresh"],
     "stats.json"),
    ("train-stats-zero-std", ["train", *TRAIN, "data.dir={world}/stats_zero_std", "out_dir={world}/fresh"],
     "stats.json"),
    ("evaluate-truncated-checkpoint", ["evaluate", "checkpoint={world}/truncated.pt", "tasks=ButtonPress",
                                       "rollouts=1"], "truncated.pt"),
    ("evaluate-flipped-checkpoint", ["evaluate", "checkpoint={world}/flipped.pt", "tasks=ButtonPress",
                                     "rollouts=1"], "flipped.pt"),
    ("evaluate-pickle-checkpoint", ["evaluate", "checkpoint={world}/pickle.pt", "tasks=ButtonPress", "rollouts=1"],
     "pickle.pt"),
    ("evaluate-state-dict-mismatch", ["evaluate", "checkpoint={world}/mismatch.pt", "tasks=ButtonPress",
                                      "rollouts=1"], "mismatch.pt"),
    ("evaluate-bad-safetensors", ["evaluate", "checkpoint={world}/bad_export", "tasks=ButtonPress", "rollouts=1"],
     "model.safetensors"),
    ("evaluate-bad-config-json", ["evaluate", "checkpoint={world}/bad_config_export", "tasks=ButtonPress",
                                  "rollouts=1"], "config.json"),
    ("evaluate-max-steps", ["evaluate", "policy=expert", "tasks=ButtonPress", "rollouts=1", "max_steps=-5"],
     "max_steps"),
    ("quickstart-stage-value", ["quickstart", "train_steps=0", "out_dir={world}/fresh"], "stage train: steps"),
    ("quickstart-rollouts", ["quickstart", "rollouts=0", "out_dir={world}/fresh"], "rollouts"),
    ("layout-malformed-yaml", ["layout-info", "layout={world}/bad.yaml"], "bad.yaml"),
    ("layout-malformed-json", ["layout-info", "layout={world}/bad.json"], "bad.json"),
    ("dataset-edited-meta", ["dataset-info", "data.dir={world}/edited_meta"], "meta.json"),
    ("collect-unknown-setting-param", ["collect", "task=ButtonPress", "episodes=2", "setting_params={{heigth:0.06}}",
                                       "out_dir={world}/new_demos"], "heigth"),
    ("export-lerobot-existing-out", ["export-lerobot", "data.dir={world}/demos", "out_dir={world}/demos"], "already exists"),
    ("import-lerobot-missing-src", ["import-lerobot", "src={world}/no_such", "out_dir={world}/new_demos"], "no_such"),
    ("dataset-unknown-file", ["dataset-info", "data.dir={world}/extra_file", "verify=true"], "pickle.pkl"),
    ("collect-unknown-collector", ["collect", "task=ButtonPress", "episodes=2", "collector=threads",
                                   "out_dir={world}/new_demos"], "collector"),
    ("collect-workers", ["collect", "task=ButtonPress", "episodes=2", "workers=0", "out_dir={world}/new_demos"], "workers"),
    ("collect-single-two-workers", ["collect", "task=ButtonPress", "episodes=2", "collector=single", "workers=2",
                                    "out_dir={world}/new_demos"], "collector=single"),
    ("collect-unused-config-group", ["collect", "model=tiny", "out_dir={world}/new_demos"], "no config group 'model'"),
    ("collect-missing-task-file", ["collect", "task=GentlePress", "task_modules=[{world}/nothere.py]", "episodes=2",
                                   "out_dir={world}/new_demos"], "nothere.py"),
    ("train-missing-task-file", _train("out_dir={world}/fresh", "task_modules=[{world}/nothere.py]"), "nothere.py"),
    ("evaluate-unknown-collector", ["evaluate", "policy=expert", "tasks=ButtonPress", "collector=threads"],
     "collector"),
    ("evaluate-unknown-task", ["evaluate", "policy=expert", "tasks=GentlePress", "rollouts=1"], "GentlePress"),
    ("train-unknown-preset", _train("out_dir={world}/fresh", "model=huge"), "options in 'model': paper, small, tiny"),
    ("train-unknown-key-names", _train("out_dir={world}/fresh", "data.key_names=lerobot"),
     "data.key_names: expected one of ['ours', 'torchrl']"),
    ("run-robot-execution-baseline", ["run-robot", "checkpoint={world}/no_export", "task=ButtonPress", "schedule=rtc",
                                      "seconds=1"], "wall-clock runtime supports"),
    ("evaluate-schedule-option-range", ["evaluate", "checkpoint={world}/no_export", "schedule=rtc", "tasks=ButtonPress",
                                        "schedule_options={{guidance_beta: -1}}"], "schedule_options.guidance_beta"),
    ("evaluate-schedule-option-unknown", ["evaluate", "checkpoint={world}/no_export", "schedule=async_blend",
                                          "tasks=ButtonPress", "schedule_options={{nope: 1}}"], "unknown ['nope']"),
    ("dagger-no-checkpoint", ["dagger", "data.dir={world}/demos", "out_dir={world}/fresh"], "checkpoint"),
    ("dagger-export-not-training", _dagger("checkpoint={world}/run/policy.safetensors"), "training checkpoint"),
    ("dagger-truncated-checkpoint", _dagger("checkpoint={world}/truncated.pt"), "truncated.pt"),
    ("dagger-beta-schedule", _dagger("beta.schedule=cosine"), "beta.schedule"),
    ("dagger-beta-range", _dagger("beta.start=1.5"), "beta.start"),
    ("dagger-bad-push", _dagger("curriculum=[{{setting_params: null, disturbance: {{push_prob: 2}}}}]"), "push_prob"),
    ("dagger-setting-of-no-task", _dagger("tasks=[PipettePress]"), "settings"),
    ("dagger-no-data", _dagger("data.dir=null"), "data.dir"),
    ("train-unknown-variant", _train("out_dir={world}/fresh", "variant=nope"), "fixed_latents, full, no_future_tactile"),
    ("evaluate-unknown-probe", ["evaluate", "policy=expert", "tasks=ButtonPress", "probes=[zero_taxels,blind]"],
     "probes: unknown probe(s) ['blind']"),
    ("evaluate-probes-of-the-experts", ["evaluate", "policy=expert", "tasks=ButtonPress", "probes=[zero_taxels]"],
     "probes: need policy=retouch"),
    ("evaluate-unknown-probe-finger", ["evaluate", "checkpoint={world}/run/policy.safetensors", "tasks=BottleGrasp",
                                       "probes=[mask_finger]", "probe_finger=pinky", "out_dir={world}/fresh"],
     "valid: thumb, index, middle, ring, little"),
    ("evaluate-compile-mode", ["evaluate", "checkpoint={world}/no_export", "compile=max-autotune"], "compile: expected one of"),
    ("evaluate-precision", ["evaluate", "checkpoint={world}/no_export", "precision=fp16"], "precision: expected one of"),
    ("serve-compile-mode", ["serve", "checkpoint={world}/no_export", "compile=yes"], "compile: expected one of"),
    ("serve-precision", ["serve", "checkpoint={world}/no_export", "precision=fp16"], "precision: expected one of"),
    ("benchmark-max-steps", ["benchmark", "suite=smoke", "suite.max_steps={{Nope: 3}}", "work_dir={world}/fresh"],
     "suite.max_steps: expected null"),
    ("benchmark-stage-config", ["benchmark", "suite=smoke", "suite.model=huge", "work_dir={world}/fresh"],
     "the tpe stage refuses its config: In 'pretrain_tpe': Could not find 'model/huge'"),
    ("benchmark-ema-not-bool", ["benchmark", "suite=smoke", "suite.ema=3", "work_dir={world}/fresh"], "suite.ema"),
    ("benchmark-probe-settings", ["benchmark", "suite=smoke", "suite.probe_settings=[pull]", "work_dir={world}/fresh"],
     "suite.probe_settings"),
]


@pytest.mark.parametrize("argv, named", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_is_one_line_with_exit_2_naming_it_and_changes_nothing(world, argv, named, capsys, tmp_path,
                                                                        monkeypatch):
    monkeypatch.chdir(tmp_path)  # Hydra's run folder lands here, outside the world
    before = _digest(world)
    code = main([a.format(world=world) for a in argv])
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert code == 2, err
    assert len(err) == 1, err
    assert named in err[0] and "Traceback" not in err[0], err[0]
    assert _digest(world) == before, "a refused run changed the user's files"
    assert not (world / "new_demos").exists() and not (world / "fresh").exists(), "a refused run left a folder"
    assert not (tmp_path / "PICKLE_RAN").exists() and not (world / "PICKLE_RAN").exists()
