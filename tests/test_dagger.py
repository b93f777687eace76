"""DAgger: disturbances, counterfactual expert labels, the beta-mixing policy, the label buffer and the recipe."""
from __future__ import annotations

import copy
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from tensordict import TensorDict

from retouch_rl.collectors.confidence import bootstrap_ci
from retouch_rl.collectors.expert_mixing import EXPERT_DROVE, ExpertMixing
from retouch_rl.data import label_buffer as LB
from retouch_rl.data.windows import window_frames
from retouch_rl.envs.config import SimConfig
from retouch_rl.envs.counterfactual import expert_chunk
from retouch_rl.envs.disturbance import DisturbanceConfig
from retouch_rl.envs.sim import TactileHandSim
from retouch_rl.schema import HISTORY, HORIZON, REFINE_OFFSETS, STATE_DIM, Keys

CONFIGS = str(Path(__file__).resolve().parents[1] / "configs")
LAYOUT = {"x": 0.53, "y": 0.0}


def run_expert(sim: TactileHandSim, steps: int) -> None:
    for _ in range(steps):
        sim.step(sim.expert_action())


# ---- the counterfactual label -------------------------------------------------------------------
def test_a_calm_state_is_labelled_with_the_chunk_the_expert_then_executes_and_the_original_is_untouched():
    sim = TactileHandSim("BottleGrasp", "standard", setting_params=LAYOUT)
    sim.reset(seed=2)
    run_expert(sim, 40)
    before = sim.data.qpos.copy(), sim.steps, sim.tactile.copy()
    label = expert_chunk(sim)
    assert np.array_equal(sim.data.qpos, before[0]) and sim.steps == before[1]
    assert np.array_equal(label["tactile"][0], before[2]) and label["mask"].all()
    executed, frames = [], [sim.tactile.copy()]
    for _ in range(HORIZON):
        executed.append(sim.expert_action())
        sim.step(executed[-1])
        frames.append(sim.tactile.copy())
    np.testing.assert_array_equal(label["action"], np.stack(executed))
    np.testing.assert_array_equal(label["tactile"], np.stack(frames[:HORIZON]))


def test_the_label_is_taken_without_the_pull_and_without_the_sensor_fault():
    sim = TactileHandSim("BottleGrasp", "pull", setting_params={**LAYOUT, "pull_after_s": 0.0, "pull_rate": 0.4})
    sim.reset(seed=1)
    while sim.task.pull_state != "on" and sim.termination is None:
        sim.step(sim.expert_action())
    assert sim.task.pull_state == "on"
    twin = copy.deepcopy(sim)
    twin.calm()
    assert twin.task.pull_state == "none" and twin.model.tendon_stiffness[twin.task.spring] == 0
    assert sim.model.tendon_stiffness[sim.task.spring] > 0  # the copy's model is its own
    pulled, calm = copy.deepcopy(sim), expert_chunk(sim)
    for _ in range(HORIZON - 1):
        pulled.step(pulled.expert_action())
    # Under the pull the anchor keeps descending; in the label's copy the spring is gone.
    assert not np.allclose(pulled.tactile, calm["tactile"][-1])

    drift = TactileHandSim("ButtonPress", "sensor_drift", setting_params={"fault_start_s": 0.0, "drift_rate": 0.5})
    drift.reset(seed=0)
    run_expert(drift, 30)
    label = expert_chunk(drift)
    faulty = copy.deepcopy(drift)
    for _ in range(HORIZON - 1):
        faulty.step(faulty.expert_action())
    finger = drift.sensor.fault_finger
    # The drifting finger's offset grows in the observed stream, not in the healthy label.
    assert faulty.tactile[finger, :, 2].mean() - label["tactile"][-1][finger, :, 2].mean() > 0.1


def test_a_counterfactual_that_ends_inside_the_chunk_is_padded_and_masked():
    sim = TactileHandSim("ButtonPress", "standard")
    sim.reset(seed=0)
    run_expert(sim, 5)
    sim.max_steps = sim.steps + 3  # the copy times out after 3 commands
    label = expert_chunk(sim)
    assert label["mask"].tolist() == [True] * 3 + [False] * (HORIZON - 3)
    assert (label["action"][3:] == label["action"][2]).all() and (label["tactile"][4:] == label["tactile"][3]).all()


# ---- disturbances ---------------------------------------------------------------------------------
def test_pushes_act_through_xfrc_applied_repeat_by_seed_and_calm_stops_them():
    cfg = DisturbanceConfig(push_prob=0.2, push_force=(0.1, 0.1), push_steps=4, push_after_s=0.0,
                            friction_drop_prob=1.0, friction_scale=(0.5, 0.5), friction_drop_s=(0.1, 0.1))
    runs = []
    for _ in range(2):
        sim = TactileHandSim("BottleGrasp", "standard", SimConfig(disturbance=cfg), setting_params=LAYOUT)
        sim.reset(seed=5)
        body, base = sim.disturbances.body, sim.model.geom_friction[sim.task.geom, 0]
        forces = []
        for _ in range(20):
            sim.step(sim.expert_action())
            forces.append(np.linalg.norm(sim.data.xfrc_applied[body, :3]))
        runs.append(forces)
    assert runs[0] == runs[1] and sim.disturbances.pushes >= 1
    assert max(runs[0]) == pytest.approx(0.1) and min(runs[0]) == 0.0
    assert sim.model.geom_friction[sim.task.geom, 0] == pytest.approx(0.5 * base)  # dropped at 0.1 s
    sim.calm()
    assert not sim.data.xfrc_applied.any() and sim.model.geom_friction[sim.task.geom, 0] == pytest.approx(base)
    run_expert(sim, 10)
    assert not sim.data.xfrc_applied.any()


@pytest.mark.parametrize("bad, field", [({"push_prob": 1.5}, "push_prob"), ({"push_force": [3, 1]}, "push_force"),
                                        ({"shove": 1}, "unknown keys"), ({"friction_scale": [0.5, 2]}, "friction_scale")])
def test_a_bad_disturbance_names_its_field(bad, field):
    with pytest.raises(ValueError, match=field):
        DisturbanceConfig.from_dict(bad)


# ---- beta mixing ----------------------------------------------------------------------------------
class Learner(torch.nn.Module):
    """A stand-in learner module for the mixing logic: it always commands zeros and carries no state."""

    in_keys, out_keys = [Keys.PROPRIO], [Keys.ACTION]

    def forward(self, td):
        return td.set(Keys.ACTION, torch.zeros(STATE_DIM)).set(("policy", "last_action"), torch.zeros(STATE_DIM))

    def reset_rng(self, seed=None):
        pass


def mixed_actions(beta: float, worker: int, steps: int = 64) -> list[bool]:
    policy = ExpertMixing(Learner(), beta, seed=3)
    drove, out = torch.tensor(False), []
    for t in range(steps):
        td = TensorDict({Keys.PROPRIO: torch.zeros(STATE_DIM), Keys.EXPERT_ACTION: torch.ones(STATE_DIM),
                         Keys.LABELLED: torch.tensor(t % HORIZON == 0), EXPERT_DROVE: drove, "worker": torch.tensor(worker)})
        policy(td)
        drove = td.get(EXPERT_DROVE)
        assert td.get(Keys.ACTION).eq(float(drove)).all() and td.get(("policy", "last_action")).eq(float(drove)).all()
        out.append(bool(drove))
    return out


def test_beta_decides_who_drives_each_whole_chunk_per_worker_stream():
    assert not any(mixed_actions(0.0, 0)) and all(mixed_actions(1.0, 0))
    half = mixed_actions(0.5, 0, steps=HORIZON * 40)
    chunks = [half[i:i + HORIZON] for i in range(0, len(half), HORIZON)]
    assert all(len(set(c)) == 1 for c in chunks)  # one driver per chunk
    assert 10 < sum(c[0] for c in chunks) < 30
    assert half == mixed_actions(0.5, 0, steps=HORIZON * 40) and half != mixed_actions(0.5, 1, steps=HORIZON * 40)
    with pytest.raises(ValueError, match="beta"):
        ExpertMixing(Learner(), 1.2)


# ---- windows and the label buffer -------------------------------------------------------------------
def test_offset_windows_are_the_frames_a_demonstration_window_reads():
    frames = torch.arange(60, dtype=torch.float32).reshape(60, 1, 1, 1).expand(60, 5, 120, 3)
    t = 20
    idx = window_frames(t, 60)
    history, future = frames[idx["history"]][None], frames[idx["future"]][None]
    got = LB.offset_windows(history, future)
    assert got.shape == (1, len(REFINE_OFFSETS), HISTORY, 5, 120, 3)
    np.testing.assert_array_equal(got[0, :, :, 0, 0, 0].numpy(), frames[idx["offsets"]][..., 0, 0, 0].numpy())


def fake_windows(n: int, round_: int) -> TensorDict:
    steps = TensorDict({
        Keys.TACTILE_WINDOW: torch.randn(n, HISTORY, 5, 120, 3), Keys.LABEL_TACTILE: torch.randn(n, HORIZON, 5, 120, 3),
        Keys.LABEL_CHUNK: torch.randn(n, HORIZON, STATE_DIM), Keys.LABEL_MASK: torch.ones(n, HORIZON, dtype=torch.bool),
        Keys.PROPRIO: torch.randn(n, STATE_DIM), Keys.TASK_ID: torch.full((n,), 1), Keys.ACTION: torch.randn(n, STATE_DIM),
        Keys.LABELLED: torch.arange(n) % 2 == 0, EXPERT_DROVE: torch.zeros(n, dtype=torch.bool),
        Keys.IMAGES: TensorDict({"wrist": torch.zeros(n, 8, 8, 3, dtype=torch.uint8)}, [n]),
    }, [n])
    return LB.label_windows(steps, round_, 0.25, EXPERT_DROVE)


def test_a_sealed_round_reads_back_and_a_damaged_one_is_named(tmp_path):
    windows = fake_windows(6, 1)
    assert windows.batch_size[0] == 3 and windows["dagger", "beta"].eq(0.25).all()
    buffer = LB.new_buffer(tmp_path / "tmp", 10)
    buffer.extend(windows)
    final = LB.save_round(buffer, tmp_path / "tmp", tmp_path / "labels", {"round": 1})
    assert not (tmp_path / "tmp").exists()
    back, info = LB.load_round(final)
    assert len(back) == 3 and info["round"] == 1
    torch.testing.assert_close(back[torch.arange(3)][Keys.ACTION_CHUNK], windows[Keys.ACTION_CHUNK])
    from retouch_rl.data import format as fmt

    fmt.write_json_atomic(final / LB.LABELS_FILE, {**info, "count": 99}, seal=True)
    with pytest.raises(ValueError, match="damaged"):
        LB.load_round(final)
    with pytest.raises(ValueError, match="labelled no chunk start"):
        LB.save_round(LB.new_buffer(tmp_path / "t2", 4), tmp_path / "t2", tmp_path / "l2", {})


def test_bootstrap_interval_brackets_the_mean_and_repeats():
    values = [0.0] * 10 + [1.0] * 10
    mean, lo, hi = bootstrap_ci(values)
    assert mean == 0.5 and lo < 0.5 < hi and (lo, hi) == bootstrap_ci(values)[1:]
    assert bootstrap_ci([1.0] * 5) == (1.0, 1.0, 1.0)
    with pytest.raises(ValueError, match="values"):
        bootstrap_ci([])


# ---- the recipe ------------------------------------------------------------------------------------
def dagger_cfg(root: Path, *extra: str):
    with initialize_config_dir(config_dir=CONFIGS, version_base="1.3"):
        return compose("dagger", overrides=[
            f"checkpoint={root / 'run'}", f"data.dir={root / 'demos'}", "tasks=[BottleGrasp]", "settings=[pull]",
            "rounds=2", "episodes_per_round=1", "max_steps=40", "steps_per_round=4", "eval.rollouts=2",
            "collector=single", "workers=1", "batch_size=4", "log_every=2", "progress=false", "logger=none",
            "eval.latency=zero", f"out_dir={root / 'out'}", "beta.start=1.0", "beta.end=0.5", *extra])


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """A synthetic dataset of every task and an untrained tiny policy's training checkpoint on it."""
    from retouch_rl.data import write_synthetic_dataset
    from retouch_rl.envs.task import TASKS
    from retouch_rl.modules.configuration import PolicyConfig
    from retouch_rl.modules.policy import ReTouchPolicy
    from retouch_rl.training.checkpoint import save_checkpoint

    root = tmp_path_factory.mktemp("dagger")
    ds = write_synthetic_dataset(root / "demos", num_episodes=2 * len(TASKS), tasks=TASKS, min_length=20, max_length=30,
                                 image_size=32, seed=0, test_fraction=0.3)
    torch.manual_seed(0)
    policy = ReTouchPolicy(PolicyConfig.preset("tiny"))
    policy.set_normalization(ds.stats)
    save_checkpoint(root / "run" / "checkpoints" / "final.pt", {"model": policy.state_dict(),
                                                                "model_config": policy.cfg.to_dict()})
    return root


def test_beta_schedules_and_the_curriculum_by_round(tiny_run):
    from retouch_rl.recipes import dagger

    cfg = dagger_cfg(tiny_run, "rounds=3", "beta.start=0.6", "beta.end=0.0",
                     "curriculum=[{setting_params: {pull_rate: 0.1}, disturbance: {}},"
                     "{setting_params: null, disturbance: {push_prob: 0.1}}]")
    assert [dagger.beta_for(cfg, r) for r in (1, 2, 3)] == pytest.approx([0.6, 0.3, 0.0])
    cfg.beta.schedule = "exponential"
    assert [dagger.beta_for(cfg, r) for r in (1, 2, 3)] == pytest.approx([0.6, 0.3, 0.15])
    assert dagger.curriculum_for(cfg, 1)[0] == {"pull_rate": 0.1}
    assert dagger.curriculum_for(cfg, 3)[1].push_prob == 0.1  # the last entry repeats
    cfg.beta.schedule = "cosine"
    with pytest.raises(ValueError, match="beta.schedule"):
        dagger.check_config(cfg)


def test_the_recipe_aggregates_rounds_finetunes_evaluates_and_resumes_without_redoing_a_stage(tiny_run):
    from retouch_rl.data import format as fmt
    from retouch_rl.recipes import dagger

    out = dagger.main(dagger_cfg(tiny_run))
    labels = [LB.load_round(out / f"round_{r}" / "labels")[0] for r in (1, 2)]
    tags = [buf[torch.arange(len(buf))]["dagger"] for buf in labels]
    assert [t["round"].unique().tolist() for t in tags] == [[1], [2]]
    assert tags[0]["expert_drove"].all()  # beta 1 in round 1: the expert drove every chunk
    assert tags[1]["beta"].eq(0.5).all()
    state = fmt.read_json(out / dagger.STATE, "state")["rounds"]
    assert len(state["1"]["episodes"]["BottleGrasp/pull"]) == 1 and state["2"]["labels"] == len(labels[1])
    for r in (1, 2):
        assert (out / f"round_{r}" / "train" / "checkpoints" / "final.pt").is_file()
        assert {p.name for p in (out / f"round_{r}" / "eval").iterdir()} == {"standard", "pull"}
    table = (out / "dagger_scores.md").read_text()
    assert table.count("\n") == 5 and "| 0 |" in table and (out / "dagger_scores.png").stat().st_size > 0
    assert fmt.read_json(out / "best.json", "best")["round"] in (0, 1, 2)

    # A killed run (round 2's evaluation lost) redoes only that evaluation.
    stamps = {p: p.stat().st_mtime_ns for p in (out / "round_2" / "labels" / LB.LABELS_FILE,
                                                out / "round_2" / "train" / "checkpoints" / "final.pt")}
    import shutil

    shutil.rmtree(out / "round_2" / "eval" / "pull")
    dagger.main(dagger_cfg(tiny_run))
    assert (out / "round_2" / "eval" / "pull" / "scores.json").is_file()
    assert all(p.stat().st_mtime_ns == t for p, t in stamps.items())
    with pytest.raises(ValueError, match="steps_per_round"):
        dagger.main(dagger_cfg(tiny_run, "steps_per_round=6"))


def test_the_cli_names_a_setting_no_task_has(tiny_run):
    proc = subprocess.run([sys.executable, "-m", "retouch_rl.cli", "dagger", f"checkpoint={tiny_run / 'run'}",
                           f"data.dir={tiny_run / 'demos'}", "tasks=[ButtonPress]", "settings=[pull]",
                           f"out_dir={tiny_run / 'bad'}"], capture_output=True, text=True)
    assert proc.returncode == 2 and "settings" in proc.stderr and "pull" in proc.stderr


def test_a_kept_collector_gets_the_new_weights_and_beta_and_replays_what_a_new_one_rolls():
    from retouch_rl.collectors.builders import EnvConfig
    from retouch_rl.collectors.dagger_rollouts import RolloutSpec, RoundCollectors
    from retouch_rl.modules.configuration import PolicyConfig
    from retouch_rl.modules.policy import ReTouchPolicy

    torch.manual_seed(0)
    model = ReTouchPolicy(PolicyConfig.preset("tiny")).eval()
    env = EnvConfig(task="ButtonPress", render=True, image_size=32, expert_labels=True, kwargs={"expert_chunks": True})
    spec = RolloutSpec(kind="multi_sync", workers=2, frames_per_batch=20, max_steps=30, episodes=2, latency="zero")
    first, second = model.state_dict(), {k: v + 0.01 if v.is_floating_point() else v for k, v in model.state_dict().items()}

    def roll(pool, weights, beta, seed):
        actions, drove = {}, {}
        pool.roll(weights, env, beta, seed, lambda w, seg: (actions.setdefault(w, []).append(seg[Keys.ACTION]),
                                                             drove.setdefault(w, []).append(seg[EXPERT_DROVE])))
        return {w: torch.cat(a) for w, a in actions.items()}, {w: torch.cat(d) for w, d in drove.items()}

    kept = RoundCollectors(model, spec)
    fresh = RoundCollectors(model, spec)
    try:
        _, drove_1 = roll(kept, first, 1.0, 11)
        old_weights, _ = roll(kept, first, 0.0, 12)
        actions_2, drove_2 = roll(kept, second, 0.0, 12)
        new_actions, new_drove = roll(fresh, second, 0.0, 12)
        assert kept.built == 1  # round 2 ran on round 1's workers
    finally:
        kept.shutdown()
        fresh.shutdown()
    assert all(d.all() for d in drove_1.values()) and not any(d.any() for d in drove_2.values())  # beta reached them
    for w in (0, 1):
        torch.testing.assert_close(actions_2[w], new_actions[w], rtol=0, atol=0)
        assert not torch.equal(actions_2[w], old_weights[w])  # the same episodes, rolled with the new weights
