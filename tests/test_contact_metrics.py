"""Contact-aware metrics: each rule on a hand-built rollout with a known answer, the same metrics on
the single and collector paths, and a real tiny evaluation that writes metrics.md/json."""
import json

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv

from retouch_rl.collectors import contact_metrics as cm
from retouch_rl.collectors.builders import EnvConfig
from retouch_rl.collectors.evaluation import EvalPlan, collector_rollouts, evaluate, run_rollouts
from retouch_rl.collectors.latency import LatencyConfig, LatencyModel
from retouch_rl.collectors.multirate_policy import MultiRatePolicy
from retouch_rl.envs import expert_policy, make_env
from retouch_rl.modules.configuration import PolicyConfig
from retouch_rl.modules.policy import ReTouchPolicy
from retouch_rl.schema import ARM_DOF, HORIZON, STATE_DIM, Keys

DT = 0.02


def rollout(steps: int, force=None, velocity=None, pulling=None, action=None, policy=None) -> TensorDict:
    """A (T,) rollout with the keys the metrics read; zeros where not given."""
    nxt = {Keys.CONTACT: {
        "pad_force": torch.zeros(steps, 5, 3) if force is None else force,
        "pulling": torch.zeros(steps, dtype=torch.bool) if pulling is None else pulling,
    }}
    if velocity is not None:
        nxt[Keys.CONTACT]["object_velocity"] = velocity
    data = {"next": nxt, Keys.ACTION: torch.zeros(steps, STATE_DIM) if action is None else action}
    if policy is not None:
        data[Keys.POLICY] = policy
    return TensorDict(data, batch_size=[steps])


def test_grip_is_the_total_normal_force_peaked_and_averaged_over_the_steps_in_contact():
    force = torch.zeros(4, 5, 3)
    force[1, :2, 2] = 0.4  # 0.8 N in all: below the 1 N contact threshold
    force[2, 0, 2], force[2, 1, 2] = 2.0, 1.0  # 3 N
    force[3, :, 2] = 1.0  # 5 N
    force[3, :, 0] = 9.0  # shear is not grip
    m = cm.rollout_metrics(rollout(4, force=force), DT)
    assert m["peak_grip_n"] == pytest.approx(5.0)
    assert m["mean_grip_n"] == pytest.approx(4.0)  # (3 + 5) / 2: the 0.8 N step is not in contact
    assert cm.rollout_metrics(rollout(3), DT)["mean_grip_n"] is None


def test_a_slip_event_is_a_run_of_steps_where_the_object_moves_past_a_loaded_pad_along_its_shear():
    steps = 12
    force, velocity = torch.zeros(steps, 5, 3), torch.zeros(steps, 5, 3)
    force[:, 0, 2] = 3.0  # the thumb presses throughout
    force[:, 0, 0] = 0.5  # its shear points along +x
    velocity[[1, 2, 3, 5], 0, 0] = 0.02  # the object moves along +x: slips at 1-3 (one run) and 5
    velocity[7, 0, 0] = -0.02  # moves against the shear: the pad is not dragged with it
    velocity[9, 0, 0] = 0.004  # along the shear, but slower than the slip speed
    velocity[11, 1, 0] = 0.05  # the index finger is not in contact
    force[11, 1, 0] = 0.5
    m = cm.rollout_metrics(rollout(steps, force=force, velocity=velocity), DT)
    assert m["slip_events"] == 2.0
    assert cm.rollout_metrics(rollout(steps, force=force), DT)["slip_events"] is None  # a task without an object


def test_reaction_latency_runs_from_the_events_observation_to_the_first_command_off_its_trend():
    steps = 12
    action = torch.zeros(steps, STATE_DIM)
    action[:, ARM_DOF] = 0.01 * torch.arange(steps)  # a steady closing ramp is no reaction
    action[7:, ARM_DOF + 3] = 0.05  # the correction: command 7
    force = torch.zeros(steps, 5, 3)
    force[3:, 1, 2] = 2.0  # contact shows after step 3's command
    pulling = torch.zeros(steps, dtype=torch.bool)
    pulling[5:] = True
    m = cm.rollout_metrics(rollout(steps, force=force, pulling=pulling, action=action), DT)
    assert m["contact_latency_ms"] == pytest.approx(1000 * DT * (7 - 3 - 1))
    assert m["pull_latency_ms"] == pytest.approx(1000 * DT * (7 - 5 - 1))
    quiet = cm.rollout_metrics(rollout(steps, force=force, action=torch.zeros(steps, STATE_DIM)), DT)
    assert quiet["contact_latency_ms"] is None and quiet["pull_latency_ms"] is None  # no reaction, no pull


def test_jerk_is_the_third_difference_split_at_the_seams_of_the_16_step_grid():
    steps = 2 * HORIZON  # seams at 0 (no full window) and 16
    t = torch.arange(steps, dtype=torch.float64)
    q = 1e-3
    action = torch.zeros(steps, STATE_DIM, dtype=torch.float64)
    action[HORIZON:, 0] = 0.01  # a step at the seam of the second chunk
    action[:, 1] = q * t ** 3 / 6  # a constant third difference q everywhere
    m = cm.rollout_metrics(rollout(steps, action=action.float()), DT)
    # windows ending at 16, 17, 18 hold the step with weights 1, -3 + 1, 3 - 3 + 1
    seam = sum((s ** 2 + q ** 2) ** 0.5 for s in (0.01, 0.02, 0.01)) / 3 / DT ** 3
    within = q / DT ** 3
    assert m["jerk_seam"] == pytest.approx(seam, rel=1e-3)
    assert m["jerk_within"] == pytest.approx(within, rel=1e-2)
    assert m["jerk_ratio"] == pytest.approx(seam / within, rel=1e-2)


def test_seams_come_from_the_policys_clock_holding_steps_excluded():
    # blocking: the first chunk is held 2 steps at phase 0, then runs; a refinement at offset 1
    # holds at phase 1 (not a seam), one at 4 holds there
    phase = torch.tensor([0, 0, 1, 1, 2, 3, 4, 4, 5])
    held = torch.tensor([1, 2, 2, 3, 3, 3, 3, 4, 4])
    td = rollout(9, policy={"phase": phase, "held": held})
    assert cm.chunk_seams(td).nonzero().flatten().tolist() == [2]
    # a stream schedule: a chunk lands at 0 (16 - 2 left after it acts) and again at 4
    left = torch.tensor([13, 12, 11, 10, 13, 12])
    td = rollout(6, policy={"phase": torch.zeros(6, dtype=torch.int64), "held": torch.zeros(6), "left": left})
    assert cm.chunk_seams(td).nonzero().flatten().tolist() == [0, 4]


def test_the_multirate_policys_seams_are_where_each_chunk_starts_after_its_latency():
    torch.manual_seed(0)
    latency = LatencyConfig.preset("paper")
    policy = MultiRatePolicy(ReTouchPolicy(PolicyConfig.preset("tiny")).eval(), "blocking", latency=latency, seed=0)
    env = make_env("ButtonPress", render=True, image_size=32, contact_state=True)
    env = TransformedEnv(env, policy.make_tensordict_primer())
    td = env.rollout(40, policy, break_when_any_done=False)
    full, refine = LatencyModel(latency, DT).fixed_steps()
    period = full + HORIZON + 3 * refine  # held for the full pass and at offsets 4, 8, 12
    assert cm.chunk_seams(td).nonzero().flatten().tolist() == [full, full + period]
    env.close()


def test_the_single_and_collector_paths_give_the_same_metrics_for_the_same_episode():
    env = make_env("CobGrasp", render=False, expert_labels=True, contact_state=True)
    single: dict[int, dict] = {}
    run_rollouts(env, expert_policy(), rollouts=1, seed=4, max_steps=120,
                 on_rollout=lambda i, td: single.__setitem__(i, cm.rollout_metrics(td, DT)))
    env.close()
    cfg = EnvConfig(task="CobGrasp", expert_labels=True, kwargs={"contact_state": True})
    kept: dict[int, dict] = {}
    collector_rollouts(expert_policy(), cfg, kind="single", workers=1, rollouts=1, seed=4, max_steps=120,
                       batch_steps=50, on_rollout=lambda i, td: kept.__setitem__(i, cm.rollout_metrics(td, DT)))
    assert single[0]["peak_grip_n"] > 0.5  # the episode made contact: the comparison is not vacuous
    assert kept == single


def test_a_tiny_expert_evaluation_writes_metrics_md_and_json(tmp_path):
    plan = EvalPlan({"pull": ["BottleGrasp"]}, rollouts=1, videos=0, max_steps=260, out_dir=tmp_path)
    table = evaluate(expert_policy, plan, label="expert", expert=True, needs_images=False)
    payload = json.loads((tmp_path / "metrics.json").read_text())
    row = payload["rollouts"]["pull"]["BottleGrasp"][0]
    assert set(row) == set(cm.METRICS) and row["peak_grip_n"] > 1.0
    assert table.metrics.rows["pull"]["BottleGrasp"][0] == row
    md = (tmp_path / "metrics.md").read_text()
    assert md.startswith("| policy | setting | task | rollouts |") and "| expert | pull | BottleGrasp | 1 |" in md
    assert (tmp_path / "scores.json").exists()
