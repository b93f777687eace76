"""RDP through the framework: `retouch-rl train policy=rdp` trains both stages through the shared
Trainer, resumes exactly across the stage boundary and exports the EMA weights, which load back;
deployed, the slow level runs every 13 control steps and its latent lands after the paper latency."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_module
from torchrl.envs import TransformedEnv

from retouch_rl.baseline_signals import RDPKeys
from retouch_rl.collectors.latency import LatencyConfig, LatencyModel
from retouch_rl.collectors.rdp_execution import RDPExecution, make_rdp_policy
from retouch_rl.data.rdp_windows import RDPWindows, tactile_frames
from retouch_rl.data.synthetic import write_synthetic_dataset
from retouch_rl.envs import make_env
from retouch_rl.modules.rdp import RDPConfig, RDPPolicy
from retouch_rl.modules.tactile_pca import fit_tactile_pca
from retouch_rl.objectives.rdp_loss import latent_stats
from retouch_rl.recipes import train
from retouch_rl.schema import HORIZON, Keys

pytest.importorskip("diffusers")  # the LDP's schedulers: the ``baselines`` extra (in ``dev``)

TASKS = "tasks=[PipettePress,BottleGrasp]"  # two of the synthetic data's three tasks


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("rdp_demos")
    write_synthetic_dataset(root, num_episodes=6, min_length=20, max_length=30, image_size=32, seed=0)
    return root


def config(data_dir, out_dir, *overrides):
    with initialize_config_module("retouch_rl.configs", version_base="1.3"):
        return compose("train", overrides=[
            "policy=rdp", "model=tiny", "optim=tiny", "logger=csv", f"data.dir={data_dir}", f"out_dir={out_dir}",
            "device=cpu", "num_threads=1", "batch_size=4", "steps=4", "rdp.tokenizer_steps=2", "log_every=1",
            "ckpt_every=2", "eval_every=2", "eval_batches=1", "progress=false", TASKS, *overrides])


def history(ckpt) -> dict:
    return {k: v.tolist() for k, v in ckpt["history"].items() if not k.startswith("time/")}


@pytest.fixture(scope="module")
def run(data_dir, tmp_path_factory):
    """One tiny run: the tokenizer for steps 1-2, the latent diffusion for steps 3-4."""
    out = tmp_path_factory.mktemp("rdp_run")
    train.main(config(data_dir, out))
    return out


# --- training ---------------------------------------------------------------------------------
def test_both_stages_train_through_the_trainer(run, data_dir):
    ckpt = torch.load(run / "checkpoints" / "final.pt", weights_only=True)
    hist = history(ckpt)
    assert [v for _, v in hist["stage"]] == [1.0, 1.0, 2.0, 2.0]
    assert [s for s, _ in hist["loss_action"]] == [1, 2] and [s for s, _ in hist["loss_diffusion"]] == [3, 4]
    assert [s for s, _ in hist["eval/loss_action"]] == [2] and [s for s, _ in hist["eval/loss_diffusion"]] == [4]
    # Each group learns in its stage only: lr 0 outside it (the lr logged is the next step's).
    assert [v > 0 for _, v in hist["lr/tokenizer"]] == [True, False, False, False]
    assert [v > 0 for _, v in hist["lr/diffusion"]] == [False, True, True, False]
    model, shadow = ckpt["model"], ckpt["ema"]["shadow"]
    assert int(model["stage"]) == 2 and bool(model["diffusion.latent_fitted"])
    # The EMA restarted at the boundary: the frozen AT's average is its final weights, the LDP's is not.
    for k in model:
        if k.startswith("tokenizer."):
            assert torch.equal(shadow[k], model[k]), k
    assert any(not torch.equal(shadow[k], model[k]) for k in model if k.startswith("diffusion.unet."))
    assert ckpt["ema"]["num_updates"] == 2
    # The PCA is fitted on the pooled train split (every task, not only the run's two); the latent
    # statistics on the trained AT's latents of the run's tasks.
    from retouch_rl.data.dataset import DemoDataset

    ds = DemoDataset(data_dir)
    policy = RDPPolicy.load_deployable(run / "policy.safetensors")
    torch.testing.assert_close(policy.pca.components, fit_tactile_pca(tactile_frames(ds)).components, atol=1e-5, rtol=0)
    chunks = RDPWindows(ds).action_chunk_batches("train", tasks=["PipettePress", "BottleGrasp"])
    stats = latent_stats(policy, chunks)
    torch.testing.assert_close(policy.diffusion.latent_mean, stats["latent_mean"])
    torch.testing.assert_close(policy.diffusion.latent_std, stats["latent_std"])


def test_the_export_is_the_ema_weights_and_loads_back(run):
    ckpt = torch.load(run / "checkpoints" / "final.pt", weights_only=True)
    policy = RDPPolicy.load_deployable(run / "policy.safetensors")
    assert not policy.training and policy.cfg.task_names == ("PipettePress", "BottleGrasp", "CobGrasp")
    for k, v in policy.state_dict().items():
        assert torch.equal(v, ckpt["ema"]["shadow"][k]), k
    meta = json.loads((run / "policy.safetensors" / "config.json").read_text())
    assert meta["family"] == "rdp" and meta["config"]["name"] == "tiny"
    assert ckpt["model_config"]["family"] == "rdp"


def test_resume_across_the_stage_boundary_matches_uninterrupted_run(run, data_dir, tmp_path, interrupt_at):
    interrupt_at(3)  # killed after the checkpoint of step 2, the last tokenizer step: the boundary is ahead
    with pytest.raises(KeyboardInterrupt):
        train.main(config(data_dir, tmp_path))
    interrupt_at(None)
    stored = torch.load(tmp_path / "checkpoints" / "last.pt", weights_only=True)
    assert stored["step"] == 2 and int(stored["model"]["stage"]) == 1
    train.main(config(data_dir, tmp_path, "resume=true"))
    full = torch.load(run / "checkpoints" / "final.pt", weights_only=True)
    part = torch.load(tmp_path / "checkpoints" / "final.pt", weights_only=True)
    assert history(full) == history(part)
    for k, v in full["model"].items():
        assert torch.equal(v, part["model"][k]), k
    for k, v in full["ema"]["shadow"].items():
        assert torch.equal(v, part["ema"]["shadow"][k]), k


# --- deployment -------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def rollout(run):
    """30 steps on the real env with the paper latency, every slow-level call recorded."""
    policy = RDPPolicy.load_deployable(run / "policy.safetensors")
    execution = make_rdp_policy(policy, latency=LatencyConfig.preset("paper"), control_dt=0.02, seed=0)
    calls = []
    slow_step = policy.slow_step

    def recorded(td, generator=None):
        out = slow_step(td, generator)
        calls.append((td[Keys.PROPRIO].clone(), out[RDPKeys.LATENT].clone()))
        return out

    policy.slow_step = recorded
    env = make_env("PipettePress", image_size=32, seed=0, task_names=policy.cfg.task_names)
    env = TransformedEnv(env, execution.make_tensordict_primer())
    td = env.rollout(30, execution, break_when_any_done=False)
    env.close()
    return policy, execution, calls, td


def test_the_slow_level_runs_every_13_steps_and_lands_after_the_latency(rollout):
    policy, execution, calls, td = rollout
    d = LatencyModel(LatencyConfig.preset("paper"), 0.02).steps(True, 0.0)
    assert d == 3 and policy.cfg.slow_every == 13
    assert len(calls) == execution.calls == 3  # steps 0, 13 and 26
    active = td[Keys.POLICY, "rdp_active"].tolist()
    assert active == [False] * d + [True] * (30 - d)  # the first latent acts at step d
    # The phase decoded at each step (the stored phase is the next one): d .. 15 for every latent.
    decoded = (td[Keys.PHASE] - 1).tolist()[d:]
    assert decoded == [*range(d, HORIZON), *range(d, HORIZON), d]
    assert max(decoded) == HORIZON - 1  # 13 + d - 1: the last action a latent decodes
    torch.testing.assert_close(td[Keys.ACTION][:d], td[Keys.PROPRIO][:1].expand(d, -1))  # the start pose held


def test_a_landing_swaps_in_the_latent_of_the_observation_d_steps_earlier(rollout):
    policy, _, calls, td = rollout
    d = 3
    for k, (proprio, latent) in enumerate(calls):
        call, land = 13 * k, 13 * k + d
        torch.testing.assert_close(proprio[0], td[Keys.PROPRIO][call], atol=0, rtol=0)
        torch.testing.assert_close(td[RDPKeys.LATENT][land], latent[0], atol=0, rtol=0)
        if land > 0:  # the step before the landing still holds the previous latent
            assert not torch.equal(td[RDPKeys.LATENT][land - 1], latent[0])


def test_deployed_actions_equal_the_windows_decode_from_its_first_step(rollout):
    # The GRU is caught up over the touch of the steps the call was in flight, so the 13 actions a
    # latent plays are those the whole-window decode gives at phases d .. 15.
    policy, _, calls, td = rollout
    d, call = 3, 13
    frames = td[Keys.TACTILE][call:call + HORIZON]
    with torch.no_grad():
        window = policy.denormalize_actions(policy.tokenizer.decode(calls[1][1], policy.pca.embed(frames)[None]))[0]
    torch.testing.assert_close(td[Keys.ACTION][call + d:call + HORIZON], window[d:], atol=1e-5, rtol=1e-5)


def test_a_partial_reset_restarts_only_the_envs_that_reset(run):
    policy = RDPPolicy.load_deployable(run / "policy.safetensors")
    execution = make_rdp_policy(policy, latency=LatencyConfig.preset("paper"), control_dt=0.02, seed=0)
    env = TransformedEnv(make_env("PipettePress", num_envs=2, image_size=32, seed=0, task_names=policy.cfg.task_names),
                         execution.make_tensordict_primer())
    td = env.rollout(5, execution, break_when_any_done=False)[..., -1]
    from torchrl.envs.utils import step_mdp

    td = step_mdp(td)
    td.set("_reset", torch.tensor([[True], [False]]))
    td = env.reset(td)
    since, active = td[Keys.POLICY, "rdp_since_call"].tolist(), td[Keys.POLICY, "rdp_active"].tolist()
    assert since == [0, 5] and active == [False, True]
    td = execution(td)
    assert execution.calls == 2 + 1  # the reset env called its slow level again, the other did not
    env.close()


# --- bad input --------------------------------------------------------------------------------
def test_a_fixed_latency_past_the_latents_margin_is_refused(run):
    policy = RDPPolicy.load_deployable(run / "policy.safetensors")
    with pytest.raises(ValueError, match=r"latency.full_ms: 80.0 ms is 4 control steps at 0.02 s.* most 3 steps fit"):
        RDPExecution(policy, latency=LatencyConfig("fixed", 80.0, 0.0), control_dt=0.02)


@pytest.mark.parametrize("override, message", [
    ("++rdp.foo=1", r"rdp.foo: not an RDP field; expected one of tokenizer_steps, kl_weight"),
    ("++rdp.tokenizer_steps=4", r"rdp.tokenizer_steps: expected an integer in \[1, steps=4\)"),
    ("++rdp.kl_weight=-1", r"rdp.kl_weight: expected a finite number >= 0"),
    ("++rdp.slow_every=17", r"rdp.slow_every: expected <= the horizon 16"),
    ("model.ctx_dim=8", r"model.ctx_dim: not a field of policy=rdp"),
    ("variant=pi0", r"variant: policy=rdp has no variants"),
])
def test_bad_config_fails_in_one_line_before_anything_is_written(data_dir, tmp_path, override, message):
    with pytest.raises(ValueError, match=message) as err:
        train.main(config(data_dir, tmp_path / "run", override))
    assert "\n" not in str(err.value)
    assert not (tmp_path / "run").exists()


def test_a_damaged_or_stage_one_export_is_refused_in_one_line(run, tmp_path):
    import shutil

    from retouch_rl.integrity import IntegrityError

    damaged = tmp_path / "damaged"
    shutil.copytree(run / "policy.safetensors", damaged)
    raw = bytearray((damaged / "model.safetensors").read_bytes())
    raw[-1] ^= 0xFF
    (damaged / "model.safetensors").write_bytes(bytes(raw))
    with pytest.raises(IntegrityError) as err:
        RDPPolicy.load_deployable(damaged)
    assert "model.safetensors" in str(err.value) and "\n" not in str(err.value)
    early = RDPPolicy.load_deployable(run / "policy.safetensors")
    early.stage.fill_(RDPPolicy.TOKENIZER_STAGE)
    early.export_deployable(tmp_path / "early")
    with pytest.raises(ValueError, match=r"an RDP export before its stage 2"):
        RDPPolicy.load_deployable(tmp_path / "early")
    assert np.isfinite(float(early.diffusion.latent_std.sum()))


def _evaluate_cfg(checkpoint, out_dir, *overrides):
    with initialize_config_module("retouch_rl.configs", version_base="1.3"):
        return compose("evaluate", overrides=[
            f"checkpoint={checkpoint}", "tasks=PipettePress", "rollouts=1", "max_steps=20", "videos=0",
            "image_size=32", f"out_dir={out_dir}", "latency.preset=paper", *overrides])


def test_evaluate_rolls_an_rdp_run_out_on_its_own_clock_and_refuses_another_schedule(run, tmp_path):
    from retouch_rl.recipes import evaluate

    out = evaluate.main(_evaluate_cfg(run, tmp_path / "eval"))
    scores = json.loads((out / "scores.json").read_text())
    assert scores["label"] == "rdp" and len(scores["scores"]["standard"]["PipettePress"]) == 1
    for override, message in (("schedule=rtc", "schedule: an RDP checkpoint runs its own slow-fast clock"),
                              ("compile=default", "precision, compile: an RDP checkpoint runs in float32")):
        with pytest.raises(ValueError, match=message):
            evaluate.main(_evaluate_cfg(run, tmp_path / "refused", override))
    assert not (tmp_path / "refused").exists()


def test_train_and_model_info_list_rdp_among_the_families(capsys):
    from retouch_rl.recipes import model_info

    assert "rdp" in train.FAMILIES
    with initialize_config_module("retouch_rl.configs", version_base="1.3"):
        cfg = compose("model_info", overrides=["policy=rdp", "model=tiny"])
    model_info.main(cfg)
    text = capsys.readouterr().out
    total = int(next(line for line in text.splitlines() if line.startswith("total")).split()[-1].replace(",", ""))
    assert total == sum(p.numel() for p in RDPPolicy(RDPConfig.preset("tiny")).parameters())


def test_model_info_counts_every_parameter_of_each_level():
    from retouch_rl.training.rdp_family import describe_rdp

    cfg = RDPConfig.preset("tiny")
    text = describe_rdp(cfg)
    rows = {line[:36].strip(): int(line[36:].replace(",", "")) for line in text.splitlines()[2:]}
    parts = {k: v for k, v in rows.items() if not k.startswith(("total", "used"))}
    assert sum(parts.values()) == rows["total (training)"] == sum(p.numel() for p in RDPPolicy(cfg).parameters())
    assert rows["used deployed (no AT encoder)"] == rows["total (training)"] - parts["AT encoder (training)"]


def _received(policy) -> None:
    assert isinstance(policy, RDPExecution)  # unpickled in the worker: what failed with a torch.Generator on board


def test_the_deployed_policy_crosses_into_a_spawned_collector_worker(run):
    import torch.multiprocessing as mp
    from tensordict import TensorDict

    policy = RDPPolicy.load_deployable(run / "policy.safetensors")
    policy.generator  # noqa: B018 - the sampling stream exists, as after a rollout
    execution = make_rdp_policy(policy, latency=LatencyConfig.preset("paper"), control_dt=0.02, seed=0)
    TensorDict.from_module(execution).share_memory_()  # as TorchRL's multi-process collectors do
    worker = mp.get_context("spawn").Process(target=_received, args=(execution,))  # how collectors start workers
    worker.start()
    worker.join(60)
    assert worker.exitcode == 0
