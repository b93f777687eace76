"""Evaluation by the rubric and the offline refinement diagnostic, on real files at a tiny size."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from retouch_rl.collectors.evaluation import ScoreTable, resolve_settings, resolve_tasks
from retouch_rl.collectors.policy_loading import load_policy
from retouch_rl.modules.configuration import PolicyConfig
from retouch_rl.modules.policy import ReTouchPolicy
from retouch_rl.recipes import diagnose_refinement as diag
from retouch_rl.training.checkpoint import save_checkpoint
from retouch_rl.training.validation import diagnose_batch, suffix_mse, validation_metrics

CONFIGS = str(Path(__file__).resolve().parents[1] / "configs")


def evaluate_cfg():
    """configs/evaluate.yaml composed with its defaults (the sensor group), as the CLI does."""
    with initialize_config_dir(config_dir=CONFIGS, version_base="1.3"):
        return compose("evaluate")


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A synthetic demo dataset and a training checkpoint of the tiny policy normalized on it."""
    from retouch_rl.data import write_synthetic_dataset

    root = tmp_path_factory.mktemp("diag")
    ds = write_synthetic_dataset(root / "demos", num_episodes=9, min_length=20, max_length=40, seed=0, test_fraction=0.3)
    torch.manual_seed(0)
    policy = ReTouchPolicy(PolicyConfig.preset("tiny"))
    policy.set_normalization(ds.stats)
    save_checkpoint(root / "run" / "checkpoints" / "last.pt",
                    {"model": policy.state_dict(), "model_config": policy.cfg.to_dict()})
    return root, ds, policy


def test_contact_onset_is_the_first_frame_above_one_newton():
    tactile = np.zeros((6, 5, 120, 3), dtype=np.float32)
    tactile[4, 2, 7] = (0.0, 0.0, 1.01)
    tactile[5, 0, 0] = (3.0, 0.0, 0.0)
    assert diag.contact_onset(tactile) == 4
    assert diag.contact_onset(np.zeros((3, 5, 120, 3))) is None


def test_suffix_mse_is_in_joint_units_over_the_suffix_and_joint_groups():
    truth = torch.zeros(1, 16, 18)
    chunk = truth.clone()
    chunk[:, :, :6] = 1.0  # arm off by 1 rad everywhere
    chunk[:, :8, 6:] = 5.0  # hand wrong only before offset 8: not part of the suffix
    mse = suffix_mse(chunk, truth, torch.ones(1, 16, dtype=torch.bool), offset=8)
    assert mse["arm"].item() == 1.0 and mse["hand"].item() == 0.0
    assert mse["all"].item() == pytest.approx(6 / 18)


def test_diagnostic_writes_the_table_json_and_plot(trained, tmp_path):
    root, ds, _ = trained
    cfg = OmegaConf.load("configs/diagnose_refinement.yaml")
    cfg.checkpoint, cfg.data.dir, cfg.out_dir, cfg.stride = str(root / "run"), str(root / "demos"), str(tmp_path), 4
    diag.main(cfg)
    results = json.loads((tmp_path / "refinement_diagnostic.json").read_text())
    chunks = sum(len(range(0, ds.episodes[e].length, 4)) for e in ds.split.ids("test"))
    for o in ("4", "8", "12"):
        r = results[o]
        assert r["pre_contact"]["count"] + r["in_contact"]["count"] == chunks
        for phase in diag.PHASES:
            if r[phase]["count"]:
                assert -1.0 <= r[phase]["retouch"]["cos"] <= 1.0 and r[phase]["one_shot"]["mse_all"] >= 0.0
    assert (tmp_path / "refinement_diagnostic.png").stat().st_size > 0
    assert "| in_contact | 12 |" in (tmp_path / "refinement_diagnostic.md").read_text()


def test_one_shot_keeps_the_offset_zero_latents_and_retouch_carries_the_prefix(trained):
    _, ds, policy = trained
    from retouch_rl.data import read_windows

    td = read_windows(ds, list(ds.split.ids("test"))[:2], [0, 0])
    with torch.no_grad():
        out = diagnose_batch(policy.eval(), td, torch.Generator().manual_seed(0), (4, 8))
        again = diagnose_batch(policy, td, torch.Generator().manual_seed(0), (4, 8))
    for o in (4, 8):
        for m in diag.METHODS:
            for k, v in out[o][m].items():
                assert torch.equal(v, again[o][m][k])  # seeded: same numbers
    assert not torch.equal(out[8]["retouch"]["mse_all"], out[8]["one_shot"]["mse_all"])


def test_validation_metrics_are_the_deployed_chunks_error_and_the_refined_latents_cosine(trained):
    _, ds, policy = trained
    from retouch_rl.data import read_windows
    from retouch_rl.schema import HORIZON, STATE_DIM, Keys

    td = read_windows(ds, list(ds.split.ids("test"))[:3], [0, 2, 4])
    policy.eval()
    metrics = validation_metrics(policy, [td], seed=5)
    assert set(metrics) == {f"eval/{m}{at}" for m in ("fae_mse", "latent_cos") for at in ("", "@4", "@8", "@12")}
    noise = torch.randn(3, HORIZON, STATE_DIM, generator=torch.Generator().manual_seed(5))
    with torch.no_grad():
        chunk = policy.full_pass(td.clone(False).set(Keys.NOISE, noise)).get(Keys.CHUNK)
    mask = td.get(Keys.ACTION_MASK).float()
    err = (chunk - td.get(Keys.ACTION_CHUNK)).pow(2).mean(-1)
    assert metrics["eval/fae_mse"] == pytest.approx(float(((err * mask).sum(-1) / mask.sum(-1)).mean()), rel=1e-5)
    assert all(-1.0 <= metrics[f"eval/latent_cos{at}"] <= 1.0 for at in ("", "@4", "@8", "@12"))
    assert validation_metrics(policy, [td], seed=5) == metrics  # fixed noise: comparable across steps


def test_start_metrics_compare_the_first_chunks_with_a_scene_blind_guess(trained):
    _, ds, policy = trained
    from retouch_rl.schema import ARM_DOF, HORIZON, STATE_DIM, Keys
    from retouch_rl.training.data import heldout_starts
    from retouch_rl.training.validation import start_metrics

    starts = heldout_starts(ds)
    assert starts.batch_size[0] == len(ds.split.ids("test"))
    noise = torch.randn(starts.batch_size[0], HORIZON, STATE_DIM, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        chunk = policy.eval().full_pass(starts.clone(False).set(Keys.NOISE, noise)).get(Keys.CHUNK)[..., :ARM_DOF]
    truth = starts.get(Keys.ACTION_CHUNK)[..., :ARM_DOF]
    metrics = start_metrics(policy, starts, seed=3)
    mse = (chunk - truth).pow(2).mean().item()
    assert metrics["eval/start_mse"] == pytest.approx(mse, rel=1e-5)
    blind = (truth - truth.mean(0)).pow(2).mean().item()
    assert metrics["eval/start_blind_ratio"] == pytest.approx(mse / blind, rel=1e-5)
    from retouch_rl.data import read_windows

    first = ds.split.ids("test")[0]
    alike = start_metrics(policy, read_windows(ds, [first, first], [0, 0]), seed=3)  # nothing to tell apart
    assert "eval/start_blind_ratio" not in alike and alike["eval/start_mse"] >= 0.0


def test_diagnostic_refuses_a_deployable_export(trained, tmp_path):
    _, _, policy = trained
    export = policy.export_deployable(tmp_path / "policy.safetensors")
    with pytest.raises(ValueError, match="HAE and projector"):
        load_policy(export, training=True)
    assert isinstance(load_policy(export), ReTouchPolicy)


def test_unknown_task_or_setting_lists_the_valid_ones():
    tasks = ("ButtonPress", "BottleGrasp")
    with pytest.raises(ValueError, match="valid: all, ButtonPress, BottleGrasp"):
        resolve_tasks("ButtonPres", tasks)
    with pytest.raises(ValueError, match="valid: pull, standard"):
        resolve_settings("unseen_heights", tasks, {"ButtonPress": ("standard",), "BottleGrasp": ("standard", "pull")})
    plan = resolve_settings("standard,pull", tasks, {"ButtonPress": ("standard",), "BottleGrasp": ("standard", "pull")})
    assert plan == {"standard": ["ButtonPress", "BottleGrasp"], "pull": ["BottleGrasp"]}


def test_score_table_has_tasks_as_columns_percent_and_macro_average(tmp_path):
    t = ScoreTable("ReTouch")
    t.add("standard", "ButtonPress", [1.0, 0.0])
    t.add("standard", "BottleGrasp", [1.0, 1.0])
    t.add("pull", "BottleGrasp", [0.5, 0.5])
    lines = t.markdown().splitlines()
    assert lines[0] == "| policy | setting | ButtonPress | BottleGrasp | Avg |"
    assert lines[2] == "| ReTouch | standard | 50.0 | 100.0 | 75.0 |"
    assert lines[3] == "| ReTouch | pull | - | 50.0 | 50.0 |"
    md, js = t.save(tmp_path)
    assert json.loads(js.read_text())["macro"]["pull"] == 0.5 and md.read_text().startswith("| policy")


def test_evaluate_policy_expert_scores_rollouts_and_writes_table_and_video(tmp_path, capsys):
    from retouch_rl.recipes import evaluate

    cfg = evaluate_cfg()
    cfg.policy, cfg.tasks, cfg.rollouts, cfg.videos, cfg.image_size = "expert", "ButtonPress", 2, 1, 32
    cfg.out_dir = str(tmp_path)
    evaluate.main(cfg)
    scores = json.loads((tmp_path / "scores.json").read_text())
    values = scores["scores"]["standard"]["ButtonPress"]
    assert len(values) == 2 and all(0.0 <= v <= 1.0 for v in values)
    assert scores["macro"]["standard"] == pytest.approx(sum(values) / 2)
    assert "| expert | standard |" in capsys.readouterr().out
    (video,) = (tmp_path / "videos").glob("*.mp4")
    assert video.stat().st_size > 1000


def test_evaluate_rejects_a_variant_that_cannot_run_the_schedule(tmp_path):
    from retouch_rl.recipes import evaluate

    policy = ReTouchPolicy(PolicyConfig.preset("tiny", variant="no_future_tactile"))
    export = policy.export_deployable(tmp_path / "policy.safetensors")
    cfg = evaluate_cfg()
    cfg.checkpoint, cfg.schedule, cfg.tasks, cfg.out_dir = str(export), "fixed_latents", "ButtonPress", str(tmp_path)
    with pytest.raises(ValueError, match="fixed_latents.*no_future_tactile"):
        evaluate.main(cfg)


def test_evaluate_a_checkpoint_under_two_schedules_repeats_by_seed(tmp_path):
    from retouch_rl.recipes import evaluate

    torch.manual_seed(0)
    export = ReTouchPolicy(PolicyConfig.preset("tiny")).export_deployable(tmp_path / "policy.safetensors")
    means = {}
    for run, schedule in (("a", "blocking"), ("b", "blocking"), ("c", "nonblocking")):
        cfg = evaluate_cfg()
        cfg.checkpoint, cfg.schedule, cfg.tasks, cfg.rollouts = str(export), schedule, "ButtonPress", 2
        cfg.image_size, cfg.videos, cfg.max_steps, cfg.out_dir = 32, 0, 30, str(tmp_path / run)
        evaluate.main(cfg)
        means[run] = json.loads((tmp_path / run / "scores.json").read_text())
    assert means["a"]["scores"] == means["b"]["scores"]  # fixed latency + seeds: the same rollouts
    assert means["c"]["label"] == "full-nonblocking"


def test_quickstart_cli_runs_every_stage_at_tiny_size_into_its_own_run_folder_and_exits(tmp_path):
    """The console script end to end, in its own process: the run writes only under its own run
    folder (a second run gets its own: ``test_cli.py::test_two_runs_in_one_second_get_two_run_folders``),
    and the process exits (a 2-worker collection once left TorchRL's weight-sync queue to hang the
    interpreter's exit)."""
    script = Path(sys.executable).with_name("retouch-rl")
    args = ["preset=tiny", "optim_preset=tiny", "episodes=3", "image_size=32", "tpe_steps=10", "train_steps=10",
            "freeze_tpe_steps=5", "rollouts=2", "max_steps=60", "collect_workers=2", "progress=false"]
    run = subprocess.run([str(script), "quickstart", *args], cwd=tmp_path, capture_output=True, text=True, timeout=240)
    assert run.returncode == 0, run.stderr[-2000:]
    assert "mean score, blocking, 2 rollouts, seed 0:" in run.stdout
    printed = [Path(line.removeprefix("retouch-rl quickstart: wrote ")) for line in run.stdout.splitlines()
               if line.startswith("retouch-rl quickstart: wrote ")]
    assert [p.name for p in tmp_path.iterdir()] == ["runs"]  # nothing in the current directory
    runs = sorted(p.parent for p in tmp_path.glob("runs/quickstart/*/*/quickstart_scores.md"))
    assert len(runs) == 1 and printed == runs
    for folder in runs:
        text = (folder / "quickstart_scores.md").read_text()
        assert "| tiny-blocking | standard |" in text and "| tiny-no_intra_chunk | standard |" in text
        assert (folder / "train" / "policy.safetensors" / "model.safetensors").is_file()

@pytest.mark.parametrize("override, field", [("max_steps=-5", "max_steps"), ("rollouts=0", "rollouts"),
                                             ("videos=-1", "videos"), ("seed=-2", "seed")])
def test_evaluate_refuses_a_bad_number_before_loading_or_writing(tmp_path, override, field):
    from retouch_rl.recipes import evaluate as evaluate_recipe

    with initialize_config_dir(config_dir=CONFIGS, version_base="1.3"):
        cfg = compose("evaluate", overrides=["policy=expert", "tasks=ButtonPress", f"out_dir={tmp_path / 'out'}", override])
    with pytest.raises(ValueError, match=rf"{field}: expected an integer"):
        evaluate_recipe.main(cfg)
    assert not (tmp_path / "out").exists()


def test_a_run_folder_never_yields_a_hidden_temp_file(trained, tmp_path):
    import os
    import shutil
    import time

    root, _, policy = trained
    run = tmp_path / "run"
    shutil.copytree(root / "run", run)
    temp = run / "checkpoints" / ".last.k1ll3d.pt"  # what a SIGKILL during a save leaves
    temp.write_bytes((run / "checkpoints" / "last.pt").read_bytes()[:1000])
    later = time.time() + 10
    os.utime(temp, (later, later))  # the newest file in the folder
    loaded = load_policy(run)
    assert all(torch.equal(v, policy.state_dict()[k]) for k, v in loaded.state_dict().items())


@pytest.mark.parametrize("damage", ["truncated", "pickle", "mismatch"])
def test_evaluate_names_the_checkpoint_it_cannot_load_in_one_line(trained, tmp_path, damage):
    from retouch_rl.training.checkpoint import load_checkpoint

    root, _, _ = trained
    last = root / "run" / "checkpoints" / "last.pt"
    bad = tmp_path / f"{damage}.pt"
    if damage == "truncated":
        bad.write_bytes(last.read_bytes()[: len(last.read_bytes()) // 2])
    elif damage == "pickle":
        torch.save({"version": 2, "model": np.random.default_rng(0)}, bad)  # needs full unpickling
    else:
        ckpt = load_checkpoint(last)
        ckpt["model"]["no_such.weight"] = ckpt["model"].pop(next(iter(ckpt["model"])))
        save_checkpoint(bad, ckpt)
    with pytest.raises(ValueError, match=rf"{damage}\.pt") as err:
        load_policy(bad)
    assert "\n" not in str(err.value)
