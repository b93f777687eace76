"""Snapshots kept by `train snapshot_every`, and `retouch-rl learning-curve` scoring them on the
real simulator: one row per (snapshot, task), the table, the plot; a bad index or a run without
snapshots is a clear error."""
from __future__ import annotations

import json

import pytest
from hydra import compose, initialize_config_module

from retouch_rl.data.synthetic import write_synthetic_dataset
from retouch_rl.envs.task import task_setting_params
from retouch_rl.recipes import learning_curve, train
from retouch_rl.training.snapshots import keep_snapshot, read_index, snapshot_dir


def config(name, *overrides):
    with initialize_config_module("retouch_rl.configs", version_base="1.3"):
        return compose(name, overrides=list(overrides))


def test_index_keeps_complete_exports_in_step_order_and_a_resume_rewrites_later_ones(tmp_path):
    def export(path):
        path.mkdir(parents=True)
        (path / "model.safetensors").write_bytes(b"x")
        return path

    for step, minutes in ((10, 1.0), (20, 2.0)):
        keep_snapshot(export, tmp_path, step, minutes)
    assert [(e["step"], e["minutes"], e["path"]) for e in read_index(tmp_path)] == [(10, 1.0, "step_000010"),
                                                                                   (20, 2.0, "step_000020")]
    keep_snapshot(lambda p: p, tmp_path, 15, 1.7)  # a run resumed from step 10 reaches 15: 20 is dropped
    assert [e["step"] for e in read_index(tmp_path)] == [10, 15]
    (snapshot_dir(tmp_path) / "index.json").write_text("[{")
    with pytest.raises(ValueError, match="index.json: not valid JSON"):
        read_index(tmp_path)
    (snapshot_dir(tmp_path) / "index.json").write_text('[{"step": 1}]')
    with pytest.raises(ValueError, match="expected a list of"):
        read_index(tmp_path)


def test_setting_params_apply_to_every_task_or_per_task():
    assert task_setting_params({"height": 0.06}, "CobGrasp") == {"height": 0.06}
    per_task = {"ButtonPress": {"x": 0.56}, "CobGrasp": {"height": 0.05}}
    assert task_setting_params(per_task, "ButtonPress") == {"x": 0.56}
    assert task_setting_params(per_task, "SpongeWipe") is None
    assert task_setting_params(None, "ButtonPress") is None
    with pytest.raises(ValueError, match="mixes task names"):
        task_setting_params({"ButtonPress": {"x": 0.56}, "height": 0.06}, "ButtonPress")


def test_train_keeps_snapshots_and_learning_curve_scores_each_on_the_runs_tasks(tmp_path):
    data = tmp_path / "demos"
    write_synthetic_dataset(data, num_episodes=6, min_length=10, max_length=20, image_size=32,
                            tasks=("ButtonPress", "CobGrasp"))
    run = tmp_path / "run"
    train.main(config("train", f"data.dir={data}", "model=tiny", "optim=tiny", "device=cpu", "num_threads=1",
                      "steps=4", "batch_size=2", "log_every=1", "ckpt_every=2", "eval_every=0", "eval_batches=1",
                      "snapshot_every=3", "ema.enabled=true", "logger=none", "progress=false", f"out_dir={run}"))
    index = read_index(run)
    assert [e["step"] for e in index] == [3, 4]
    assert all((snapshot_dir(run) / e["path"] / "model.safetensors").is_file() for e in index)
    # the last snapshot is the final export (EMA weights): the same bytes as policy.safetensors
    assert ((snapshot_dir(run) / "step_000004" / "model.safetensors").read_bytes()
            == (run / "policy.safetensors" / "model.safetensors").read_bytes())

    out = tmp_path / "curve"
    learning_curve.main(config("learning_curve", f"runs=[{run}]", "labels=[two]", "rollouts=1", "image_size=32",
                               "max_steps=8", "workers=1", f"out_dir={out}",
                               "setting_params={ButtonPress:{x:0.56,y:0.0,height:0.06}}"))
    rows = json.loads((out / "curve.json").read_text())
    assert sorted((r["step"], r["task"]) for r in rows) == [(3, "ButtonPress"), (3, "CobGrasp"),
                                                            (4, "ButtonPress"), (4, "CobGrasp")]
    assert all(r["label"] == "two" and r["rollouts"] == 1 and 0.0 <= r["score"] <= 1.0 for r in rows)
    assert rows[0]["minutes"] == index[0]["minutes"]
    table = (out / "curve.md").read_text()
    assert "| step | minutes | CobGrasp | ButtonPress | mean |" in table  # task-id order
    assert (out / "learning_curve.png").stat().st_size > 0

    with pytest.raises(ValueError, match="kept no snapshots"):
        learning_curve.main(config("learning_curve", f"runs=[{data}]", f"out_dir={tmp_path / 'x'}"))


@pytest.mark.parametrize("params", [{"x": 0.56, "height": 0.06},
                                    {"ButtonPress": {"x": 0.56}, "CobGrasp": {"height": 0.05, "y": -0.02}}])
def test_quickstart_hands_flat_and_per_task_setting_params_to_collect_unchanged(tmp_path, params):
    from omegaconf import OmegaConf

    from retouch_rl.recipes.quickstart import stage_overrides

    cfg = config("quickstart")
    cfg.setting_params = OmegaConf.create(params)
    collect = config("collect", *stage_overrides(cfg, tmp_path)["collect"])
    assert OmegaConf.to_container(collect.setting_params) == params
