"""Any hand is a layout file: a 4-finger, 8x8-taxel hand builds, trains, runs full_pass and refine.

The token counts (2F observed tactile tokens, 4F foresight slots, F carried per segment) and every
tactile shape check come from the layout, not from the built-in five-finger hand.
"""
from __future__ import annotations

import textwrap

import pytest
import torch

from retouch_rl.data.dataset import DemoDataset, finalize_dataset
from retouch_rl.data.episode_writer import EpisodeWriter
from retouch_rl.data.windows import read_windows
from retouch_rl.layout import TactileLayout
from retouch_rl.modules.configuration import PolicyConfig
from retouch_rl.modules.flow_matching import flow_matching_loss, interpolate, sample_noise, sample_time, velocity_target
from retouch_rl.modules.policy import ReTouchPolicy, example_inputs
from retouch_rl.modules.refinement import build_queries, offsets_tensor
from retouch_rl.objectives.policy_loss import ReTouchLoss, cosine_distance
from retouch_rl.schema import FIELDS, HISTORY, HORIZON, STATE_DIM, Keys, check_field, fields_for

FOUR_FINGER_HAND = textwrap.dedent(
    """\
    name: four_finger_8x8
    fingers: [thumb, index, middle, ring]
    grid: [8, 8]
    pitch_mm: [2.0, 2.0]
    patches: [tip, center, base, left, right]
    finger_maps: [T, F, F, F]
    patch_maps:
      T: |
        tttttttt
        tttttttt
        llccccrr
        llccccrr
        llccccrr
        llccccrr
        bbbbbbbb
        bbbbbbbb
      F: |
        tttttttt
        tttttttt
        tttttttt
        lllccrrr
        lllccrrr
        lllccrrr
        bbbbbbbb
        bbbbbbbb
    """
)


@pytest.fixture
def hand(tmp_path) -> TactileLayout:
    path = tmp_path / "four_finger_8x8.yaml"
    path.write_text(FOUR_FINGER_HAND)
    return TactileLayout.from_file(path)


def _policy(layout: TactileLayout, variant: str = "full") -> ReTouchPolicy:
    torch.manual_seed(0)
    return ReTouchPolicy(PolicyConfig.preset("tiny", variant=variant), layout)


def _train_step(policy: ReTouchPolicy, td, generator: torch.Generator) -> torch.Tensor:
    """Flow matching of both experts on the same ``(x_t, t)`` plus the alignment of the FAE's
    projected latents to the HAE's stop-gradient states (SPEC 3-4), written out here so the test
    exercises the experts' token layout for this hand."""
    state = policy.normalize_state(td[Keys.PROPRIO])
    actions = policy.normalize_actions(td[Keys.ACTION_CHUNK], td[Keys.PROPRIO])
    batch = state.shape[0]
    noise = sample_noise(actions.shape, generator)
    t = sample_time(batch, policy.cfg.time_beta, policy.cfg.time_min, generator)
    x_t, target = interpolate(actions, noise, t), velocity_target(actions, noise)
    context, window, mask = policy.encode_context(td), td[Keys.TACTILE_WINDOW], td[Keys.ACTION_MASK]
    fore = policy.fae(context, state, window, policy.fae.queries.expand(batch, -1, -1), x_t, t)
    hind = policy.hae(context, state, window, policy.hae.tactile.future_tokens(td[Keys.FUTURE_TACTILE]), x_t, t)
    align = cosine_distance(policy.projector(fore.latents), hind.latents.detach())
    return flow_matching_loss(fore.velocity, target, mask) + flow_matching_loss(hind.velocity, target, mask) + 0.1 * align


def test_four_finger_hand_trains_and_refines(hand):
    policy = _policy(hand)
    assert policy.tactile_frame == (4, 64, 3)
    assert policy.fae.num_observed == 8 and policy.num_slots == 16
    td = example_inputs(policy.cfg, batch=4, seed=0, layout=hand)
    assert td[Keys.TACTILE_WINDOW].shape == (4, HISTORY, 4, 64, 3)
    opt = torch.optim.AdamW(policy.parameters(), lr=3e-3)
    gen, losses = torch.Generator().manual_seed(0), []
    for step in range(6):
        gen.manual_seed(0)  # the same draws each step: the loss on one batch must fall
        loss = _train_step(policy, td, gen)
        opt.zero_grad()
        loss.backward()
        if step == 0:
            grad = policy.fae.tactile.descriptor_mlp[0].weight.grad
            assert grad is not None and grad.abs().sum() > 0  # gradients reach the TPE
        opt.step()
        losses.append(loss.item())
    assert all(torch.isfinite(torch.tensor(losses))) and losses[-1] < losses[0]

    policy.eval()
    with torch.no_grad():
        out = policy.full_pass(td.clone(), generator=torch.Generator().manual_seed(1))
        assert out[Keys.CHUNK].shape == (4, HORIZON, STATE_DIM)
        assert out[Keys.LATENTS].shape == (4, 16, policy.cfg.expert_dim)
        latents0 = out[Keys.LATENTS].clone()
        out[Keys.TACTILE_WINDOW] = out[Keys.TACTILE_WINDOW].flip(1)
        out = policy.refine(out, 8)
    assert out[Keys.CHUNK].shape == (4, HORIZON, STATE_DIM) and torch.isfinite(out[Keys.CHUNK]).all()
    # offset 8 carries two segments of this hand's finger tokens: 2 x 4, not 2 x 5
    queries = build_queries(policy.fae.queries, latents0, offsets_tensor(8, 4))
    assert torch.equal(queries[:, :8], latents0[:, :8]) and torch.equal(queries[:, 8:], policy.fae.queries[8:].expand(4, -1, -1))
    spec = policy.state_spec(4)
    assert spec.is_in(out.select(*spec.keys(True, True)))


@pytest.mark.parametrize("variant", ["no_tpe", "tactile_vla", "pi0_tactile"])
def test_four_finger_hand_runs_every_tactile_variant(hand, variant):
    policy = _policy(hand, variant).eval()
    td = example_inputs(policy.cfg, batch=2, seed=0, layout=hand)
    with torch.no_grad():
        out = policy.refine(policy.full_pass(td), 4)
    assert out[Keys.CHUNK].shape == (2, HORIZON, STATE_DIM) and torch.isfinite(out[Keys.CHUNK]).all()


def test_four_finger_hand_trains_with_the_policy_loss(hand):
    policy = _policy(hand)
    td = example_inputs(policy.cfg, batch=2, seed=0, layout=hand)
    losses = ReTouchLoss(policy, seed=0)(td)
    total = sum(v for k, v in losses.items() if k.startswith("loss_"))
    total.backward()
    assert torch.isfinite(total) and policy.fae.tactile.descriptor_mlp[0].weight.grad.abs().sum() > 0


def test_a_window_of_another_hand_is_a_one_line_error_naming_the_field_and_shape(hand):
    policy = _policy(hand).eval()
    td = example_inputs(policy.cfg, batch=2, seed=0)  # the built-in five-finger hand's window
    with pytest.raises(ValueError) as err:
        policy.full_pass(td)
    msg = str(err.value)
    assert msg == "tactile_window: expected shape (B, 10, 4, 64, 3), got (2, 10, 5, 120, 3)"
    carried = _with_policy_state(policy, hand, td)
    with pytest.raises(ValueError, match=r"^tactile_window: expected shape \(B, 10, 4, 64, 3\), got \(2, 10, 5, 120, 3\)$"):
        policy.refine(carried, 4)


def _with_policy_state(policy, hand, td):
    """``td`` (another hand's window) with the carried state of a valid full pass."""
    with torch.no_grad():
        good = policy.full_pass(example_inputs(policy.cfg, batch=2, seed=0, layout=hand))
    return good.set(Keys.TACTILE_WINDOW, td[Keys.TACTILE_WINDOW])


def test_schema_fields_follow_the_layout(hand):
    assert fields_for(hand)["offset_tactile_windows"].shape == (3, HISTORY, 4, 64, 3)
    assert fields_for(hand)["proprio"] == FIELDS["proprio"] and fields_for(None) is FIELDS
    check_field("tactile", torch.zeros(2, 4, 64, 3), batch_dims=1, layout=hand)
    with pytest.raises(ValueError, match=r"^future_tactile: expected shape \(B, 16, 4, 64, 3\), got \(2, 16, 5, 120, 3\)$"):
        check_field("future_tactile", torch.zeros(2, 16, 5, 120, 3), batch_dims=1, layout=hand)


def _write_dataset(root, layout: TactileLayout, frame, finalize: bool = True, check: bool = True) -> None:
    """Two episodes per task with ``frame``-shaped taxels, through the writer real collections use;
    ``check=False`` stands for another tool's writer, which does not check the frame against the layout."""
    writer = EpisodeWriter(root, tasks=["press"], control_dt=0.02, views=("wrist",), image_shape=(8, 8, 3), layout=layout)
    if not check:
        writer.fields["tactile"] = (tuple(frame), "float32")
    g = torch.Generator().manual_seed(0)
    for length in (20, 24):
        writer.write({"tactile": torch.rand(length, *frame, generator=g), "proprio": torch.randn(length, 18, generator=g),
                      "action": torch.randn(length, 18, generator=g),
                      "images/wrist": torch.randint(0, 256, (length, 8, 8, 3), dtype=torch.uint8, generator=g)},
                     task="press", success=True)
    if finalize:
        finalize_dataset(root, test_fraction=0.5)


def test_a_four_finger_dataset_reads_windows_of_its_hand(hand, tmp_path):
    _write_dataset(tmp_path / "data", hand, (4, 64, 3))
    dataset = DemoDataset(tmp_path / "data", layout=hand)
    td = read_windows(dataset, [0, 1, 1], [0, 5, 23])
    assert td[Keys.TACTILE_WINDOW].shape == (3, HISTORY, 4, 64, 3)
    assert td[Keys.OFFSET_TACTILE_WINDOWS].shape == (3, 3, HISTORY, 4, 64, 3)
    assert torch.equal(td[Keys.FUTURE_TACTILE][1, 0], torch.from_numpy(dataset.arrays(1)["tactile"][5].copy()))


def test_files_of_another_hand_than_the_dataset_layout_are_a_one_line_error(hand, tmp_path):
    with pytest.raises(ValueError, match=r"^episode field tactile: expected shape \(B, 4, 64, 3\), got \(20, 5, 120, 3\)$"):
        _write_dataset(tmp_path / "refused", hand, (5, 120, 3), finalize=False)  # the writer checks the layout's frame
    _write_dataset(tmp_path / "data", hand, (5, 120, 3), finalize=False, check=False)
    with pytest.raises(ValueError) as err:
        DemoDataset(tmp_path / "data")
    msg = str(err.value)
    assert "\n" not in msg and "tactile.memmap" in msg and "expected float32[20, 4, 64, 3]" in msg


def test_four_finger_hand_trains_through_the_train_recipe_and_its_checkpoint_reloads(hand, tmp_path):
    """The whole path a user takes: a dataset of the hand, `train`, then the checkpoint rebuilt alone
    (it carries the hand) and refined."""
    from hydra import compose, initialize_config_module

    from retouch_rl.collectors.policy_loading import load_policy
    from retouch_rl.data.synthetic import write_synthetic_dataset
    from retouch_rl.recipes import train

    write_synthetic_dataset(tmp_path / "demos", num_episodes=6, image_size=32, min_length=20, max_length=24, layout=hand)
    overrides = ["model=tiny", "optim=tiny", "logger=csv", "device=cpu", "num_threads=1", "batch_size=4", "steps=3",
                 "log_every=1", "ckpt_every=3", "eval_every=0", "eval_batches=1", "freeze_tpe_steps=0", "progress=false",
                 f"data.dir={tmp_path / 'demos'}", f"out_dir={tmp_path / 'run'}"]
    with initialize_config_module("retouch_rl.configs", version_base="1.3"):
        train.main(compose("train", overrides=overrides))
    policy = load_policy(tmp_path / "run", training=True)
    assert policy.layout == hand and policy.tactile_frame == (4, 64, 3) and policy.num_slots == 16
    td = example_inputs(policy.cfg, batch=2, layout=hand)
    policy.full_pass(td)
    policy.refine(td.set(Keys.TACTILE_WINDOW, torch.rand(2, HISTORY, 4, 64, 3)), 8)
    assert td[Keys.CHUNK].shape == (2, HORIZON, STATE_DIM) and td[Keys.LATENTS].shape[1] == 16
