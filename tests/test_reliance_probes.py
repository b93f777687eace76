"""Reliance probes: each changes only what the policy sees, and the table's drop is base minus probed."""
import json
import pickle
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from hydra import compose, initialize_config_dir

from retouch_rl.collectors.evaluation import ScoreTable, _task_names_of
from retouch_rl.collectors.latency import LatencyConfig
from retouch_rl.collectors.multirate_policy import MultiRatePolicy
from retouch_rl.collectors.reliance_probes import (
    PROBES,
    TACTILE_KEYS,
    RelianceProbe,
    derangement,
    probed_factory,
    reliance_table,
    resolve_probes,
    save_reliance,
)
from retouch_rl.layout import builtin_layout
from retouch_rl.modules.configuration import PolicyConfig
from retouch_rl.modules.policy import ReTouchPolicy
from retouch_rl.schema import VIEWS, Keys

CONFIGS = str(Path(__file__).resolve().parents[1] / "configs")
ZERO = LatencyConfig.preset("zero")


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    return ReTouchPolicy(PolicyConfig.preset("tiny")).eval()


@pytest.fixture(scope="module")
def export(tiny, tmp_path_factory):
    return tiny.export_deployable(tmp_path_factory.mktemp("probes") / "policy.safetensors")


def observation(mr, batch, seed=0):
    """A primed step TensorDict with the env's observations (random) for ``batch`` envs."""
    g = torch.Generator().manual_seed(seed)
    td = mr.state_spec().expand(batch).zero()
    td.set(Keys.PROPRIO, torch.randn(batch, 18, generator=g))
    td.set(Keys.TACTILE_WINDOW, torch.rand(batch, 10, 5, 120, 3, generator=g) + 0.1)
    td.set(Keys.TACTILE, td.get(Keys.TACTILE_WINDOW)[:, -1].clone())
    td.set(Keys.TASK_ID, torch.zeros(batch, dtype=torch.long))
    for v in VIEWS:
        td.set((Keys.IMAGES, v), torch.randint(1, 255, (batch, 32, 32, 3), dtype=torch.uint8, generator=g))
    td.set(Keys.INSTRUCTION, ["press the button"] * batch)
    return td


def evaluate_cfg(*overrides):
    with initialize_config_dir(config_dir=CONFIGS, version_base="1.3"):
        return compose("evaluate", overrides=list(overrides))


@pytest.mark.parametrize("probe", PROBES)
def test_each_probe_replaces_only_its_entries_and_never_writes_into_the_step(tiny, probe):
    mr = MultiRatePolicy(tiny, "blocking", latency=ZERO)
    td = observation(mr, 2)
    truth = td.clone()
    view = RelianceProbe(mr, probe, finger="index").probed_view(td)
    assert (td == truth).all()  # the env's tensors are untouched
    changed = {(Keys.IMAGES, v) for v in VIEWS} if probe == "blank_images" else set(TACTILE_KEYS)
    leaves = [k for k in td.keys(True, True) if isinstance(td.get(k), torch.Tensor)]
    assert changed <= set(leaves) and len(leaves) > len(changed) + 5
    for key in leaves:
        if key not in changed:
            assert view.get(key) is td.get(key)  # everything else is the env's own tensor, uncopied
    if probe == "blank_images":
        for v in VIEWS:
            image = view.get((Keys.IMAGES, v))
            assert image.dtype == torch.uint8 and image.shape == td.get((Keys.IMAGES, v)).shape
            assert not image.any()
        return
    for key in TACTILE_KEYS:
        seen, true = view.get(key), td.get(key)
        if probe == "zero_taxels":
            assert not seen.any()
        elif probe == "shuffle_fingers":
            for f in range(5):
                assert torch.equal(seen[..., f, :, :], true[..., (f + 1) % 5, :, :])
        else:  # mask_finger, the index finger (tensor index 1)
            assert not seen[..., 1, :, :].any()
            keep = [0, 2, 3, 4]
            assert torch.equal(seen[..., keep, :, :], true[..., keep, :, :])


def test_shuffle_fingers_is_a_derangement_and_refuses_unequal_pads():
    perm = derangement(builtin_layout())
    assert sorted(perm.tolist()) == list(range(5))
    assert all(perm[f] != f for f in range(5))  # no finger keeps its own pad
    two = SimpleNamespace(name="pinch", fingers=("a", "b"), finger_maps=("m", "m"), patch_maps={"m": (0,) * 4})
    assert derangement(two).tolist() == [1, 0]
    uneven = SimpleNamespace(name="odd_hand", fingers=("a", "b"), finger_maps=("m", "n"),
                             patch_maps={"m": (0,) * 4, "n": (0,) * 6})
    with pytest.raises(ValueError, match="layout 'odd_hand' has \\[4, 6\\]"):
        derangement(uneven)
    with pytest.raises(ValueError, match="needs >= 2 fingers"):
        derangement(SimpleNamespace(name="one", fingers=("a",), finger_maps=("m",), patch_maps={"m": (0,)}))


@pytest.mark.parametrize("schedule", ["blocking", "rtc"])
def test_zero_taxels_acts_as_the_policy_on_taxels_zeroed_by_hand(tiny, schedule):
    probed = RelianceProbe(MultiRatePolicy(tiny, schedule, latency=ZERO, seed=3), "zero_taxels")
    plain = MultiRatePolicy(tiny, schedule, latency=ZERO, seed=3)
    a = observation(plain, 2)
    b = a.clone()
    for t in range(6):  # a full pass, then refinements / streamed passes
        window = torch.rand(2, 10, 5, 120, 3, generator=torch.Generator().manual_seed(t)) + 0.1
        a.set(Keys.TACTILE_WINDOW, window).set(Keys.TACTILE, window[:, -1])
        b.set(Keys.TACTILE_WINDOW, torch.zeros_like(window)).set(Keys.TACTILE, torch.zeros_like(window[:, -1]))
        a, b = probed(a), plain(b)
        assert torch.equal(a.get(Keys.ACTION), b.get(Keys.ACTION))
        assert (a.get(Keys.POLICY) == b.get(Keys.POLICY)).all()
        assert torch.equal(a.get(Keys.TACTILE_WINDOW), window)  # the step keeps the true touch
    bare = MultiRatePolicy(tiny, schedule, latency=ZERO, seed=3)
    c = bare(observation(bare, 2))
    first = RelianceProbe(MultiRatePolicy(tiny, schedule, latency=ZERO, seed=3), "zero_taxels")
    d = first(observation(bare, 2))
    assert not torch.equal(c.get(Keys.ACTION), d.get(Keys.ACTION))  # the probe does change the action


def test_a_probe_pickles_and_forwards_what_evaluate_reads(tiny):
    make = probed_factory(lambda: MultiRatePolicy(tiny, "blocking", latency=ZERO, seed=1), "shuffle_fingers")
    probe = make()
    assert _task_names_of(probe) == tiny.cfg.task_names
    assert set(probe.make_tensordict_primer().primers.keys(True, True)) == set(probe.state_spec().keys(True, True))
    copy = pickle.loads(pickle.dumps(probe))  # what a collector sends to its workers
    probe.reset_rng(5)
    copy.reset_rng(5)
    assert torch.equal(probe(observation(probe, 1)).get(Keys.ACTION), copy(observation(copy, 1)).get(Keys.ACTION))


def test_reliance_table_drop_is_unprobed_minus_probed_per_task_and_macro(tmp_path):
    base, zeroed = ScoreTable("full-blocking"), ScoreTable("full-blocking+zero_taxels")
    base.add("standard", "ButtonPress", [1.0, 0.5])
    base.add("standard", "BottleGrasp", [1.0, 1.0])
    zeroed.add("standard", "ButtonPress", [0.0, 0.5])
    zeroed.add("standard", "BottleGrasp", [1.0, 0.5])
    lines = reliance_table(base, {"zero_taxels": zeroed}).splitlines()
    assert lines[0] == "| policy | probe | setting | task | unprobed % | probed % | drop (pp) |"
    assert lines[2] == "| full-blocking | zero_taxels | standard | ButtonPress | 75.0 | 25.0 | +50.0 |"
    assert lines[3] == "| full-blocking | zero_taxels | standard | BottleGrasp | 100.0 | 75.0 | +25.0 |"
    assert lines[4] == "| full-blocking | zero_taxels | standard | macro | 87.5 | 50.0 | +37.5 |"
    md, js = save_reliance(tmp_path, base, {"zero_taxels": zeroed})
    cell = json.loads(js.read_text())["probes"]["zero_taxels"]["standard"]["macro"]
    assert cell == {"unprobed_pct": 87.5, "probed_pct": 50.0, "drop_pp": 37.5} and md.read_text().startswith("| policy")
    partial = ScoreTable("x")
    partial.add("standard", "ButtonPress", [0.0])
    with pytest.raises(ValueError, match="zero_taxels's scores cover \\['ButtonPress'\\]"):
        reliance_table(base, {"zero_taxels": partial})


def test_evaluate_with_probes_writes_each_probe_and_the_reliance_table(export, tmp_path, capsys):
    from retouch_rl.recipes import evaluate

    out = tmp_path / "out"
    cfg = evaluate_cfg(f"checkpoint={export}", "tasks=ButtonPress", "rollouts=1", "max_steps=20", "image_size=32",
                       "videos=1", f"out_dir={out}", "probes=[zero_taxels,blank_images]")
    evaluate.main(cfg)
    base = json.loads((out / "scores.json").read_text())
    table = json.loads((out / "reliance.json").read_text())
    assert set(table["probes"]) == {"zero_taxels", "blank_images"}
    for probe in ("zero_taxels", "blank_images"):
        probed = json.loads((out / "probes" / probe / "scores.json").read_text())
        assert probed["label"] == f"{base['label']}+{probe}"
        assert len(probed["scores"]["standard"]["ButtonPress"]) == 1  # the same rollouts
        assert not (out / "probes" / probe / "videos").exists()  # videos off for probes
        row = table["probes"][probe]["standard"]
        assert set(row) == {"ButtonPress", "macro"}
        drop = 100 * (base["macro"]["standard"] - probed["macro"]["standard"])
        assert row["macro"]["drop_pp"] == pytest.approx(drop)
        assert row["ButtonPress"]["unprobed_pct"] == pytest.approx(100 * base["mean"]["standard"]["ButtonPress"])
    assert list((out / "videos").glob("*.mp4"))  # the unprobed run keeps its videos
    printed = capsys.readouterr().out
    assert "| unprobed % | probed % | drop (pp) |" in printed and (out / "reliance.md").read_text() in printed + "\n"


def test_an_unknown_probe_fails_in_one_line_before_anything_loads(tmp_path):
    from retouch_rl.recipes import evaluate

    cfg = evaluate_cfg(f"checkpoint={tmp_path / 'missing.pt'}", f"out_dir={tmp_path / 'out'}",
                       "probes=[zero_taxels,blind]")
    with pytest.raises(ValueError, match="probes: unknown probe\\(s\\) \\['blind'\\]; valid: zero_taxels, ") as err:
        evaluate.main(cfg)  # the checkpoint does not exist: the probe name is checked first
    assert "\n" not in str(err.value) and not (tmp_path / "out").exists()
    assert resolve_probes("zero_taxels, blank_images") == ["zero_taxels", "blank_images"]  # a comma string
    with pytest.raises(ValueError, match="probes: need policy=retouch"):
        evaluate.main(evaluate_cfg("policy=expert", "probes=[zero_taxels]", f"out_dir={tmp_path / 'out'}"))


def test_an_unknown_probe_finger_lists_the_layouts_fingers_before_any_rollout(export, tmp_path):
    from retouch_rl.recipes import evaluate

    cfg = evaluate_cfg(f"checkpoint={export}", "tasks=ButtonPress", f"out_dir={tmp_path / 'out'}",
                       "probes=[mask_finger]", "probe_finger=pinky")
    with pytest.raises(ValueError, match="probe_finger: 'pinky' is not a finger of layout 'retouch_sim_hand'; "
                                         "valid: thumb, index, middle, ring, little") as err:
        evaluate.main(cfg)
    assert "\n" not in str(err.value) and not (tmp_path / "out" / "scores.json").exists()
