"""Tactile layouts are validated data: the built-in hand, and other hands from files."""
from __future__ import annotations

import json

import pytest
import torch
import yaml

from retouch_rl.layout import PATCHES, TactileLayout, builtin_layout


def test_builtin_hand_has_five_12x10_pads_with_a_thumb_map():
    layout = builtin_layout()
    assert layout.fingers == ("thumb", "index", "middle", "ring", "little")
    assert layout.grid == (12, 10) and layout.taxels_per_finger == 120
    assert layout.finger_maps[0] == "T30" and set(layout.finger_maps[1:]) == {"T16"}
    index = layout.patch_index()
    assert index.shape == (5, 120)
    assert not torch.equal(index[0], index[1]) and all(torch.equal(index[1], index[i]) for i in (2, 3, 4))


def test_every_taxel_is_in_exactly_one_patch_and_no_patch_is_empty():
    masks = builtin_layout().patch_masks()
    assert masks.shape == (5, len(PATCHES), 120)
    assert torch.all(masks.sum(1) == 1)
    assert torch.all(masks.sum(-1) > 0)
    assert torch.equal(builtin_layout().patch_sizes(), masks.sum(-1))


def test_taxel_order_is_row_major_from_the_distal_tip():
    layout = builtin_layout()
    tip = PATCHES.index("tip")
    assert torch.all(layout.patch_index()[:, :10] == tip)  # row 0 = the distal tip
    pos = layout.taxel_positions_mm()
    assert pos[13].tolist() == pytest.approx([1 * 2.0, 3 * 1.6])  # j = row * 10 + col


def layout_dict(**changes) -> dict:
    d = {
        "name": "test_hand",
        "fingers": ["a", "b"],
        "grid": [2, 5],
        "pitch_mm": [1.0, 1.0],
        "patch_maps": {"M": "ttcbb\nllcrr"},
        "finger_maps": ["M", "M"],
    }
    d.update(changes)
    return d


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"patch_maps": {"M": [0, 0, 1, 2, 2, 3, 3, 1, 4]}}, "has 9 taxels, expected 10"),
        ({"patch_maps": {"M": "ttcbb\nllcr"}}, r"expected 2 rows of 5 patch letters \(the grid\), got 2 rows of lengths \[4, 5\]"),
        ({"patch_maps": {"M": "ttcbbllcrr"}}, "expected 2 rows of 5 patch letters"),
        ({"grid": [-2, -5], "patch_maps": {"M": [0, 1, 2, 3, 4, 0, 1, 2, 3, 4]}}, r"grid: expected \(rows, cols\), two integers >= 1, got \[-2, -5\]"),
        ({"grid": [0, 5], "patch_maps": {"M": []}}, "grid: expected"),
        ({"grid": [2.5, 4]}, "grid: expected two integers"),
        ({"pitch_mm": [float("nan"), 1.0]}, r"pitch_mm: expected \(row, col\), two finite numbers > 0"),
        ({"pitch_mm": [1.0, float("inf")]}, "pitch_mm: expected"),
        ({"pitch_mm": [0.0, 1.0]}, "pitch_mm: expected"),
        ({"pitch_mm": "wide"}, "pitch_mm: expected two numbers"),
        ({"fingers": ["a", "a"]}, r"fingers: duplicate names \['a'\]"),
        ({"patches": ["tip", "tip", "base", "left", "right"]}, r"patches: duplicate names \['tip'\]"),
        ({"fingers": "ab"}, "fingers: expected a list of names"),
        ({"patch_maps": {"M": "ttcbb\nttcbb"}}, "leaves patches \\['left', 'right'\\] empty"),
        ({"patch_maps": {"M": "ttcbb\nllcrx"}}, "unknown patch letter 'x'"),
        ({"patch_maps": {"M": [0, 1, 2, 3, 4, 0, 1, 2, 3, 7]}}, "patch ids \\[7\\]"),
        ({"finger_maps": ["M", "N"]}, "finger 'b' uses unknown patch map 'N'"),
        ({"finger_maps": ["M"]}, "finger_maps has 1 entries"),
    ],
)
def test_invalid_layouts_are_value_errors_that_say_why(changes, message):
    with pytest.raises(ValueError, match=message):
        TactileLayout.from_dict(layout_dict(**changes))


@pytest.mark.parametrize(
    "suffix, text",
    [(".yaml", "name: [unclosed\n  fingers: {"), (".json", '{"name": "x", "fingers": '), (".yaml", "- just\n- a list\n"),
     (".yaml", "name: h\nfingers: [a, a]\ngrid: [2, 5]\npitch_mm: [1, 1]\npatch_maps: {M: [0,1,2,3,4,0,1,2,3,4]}\nfinger_maps: [M, M]\n")],
    ids=["malformed-yaml", "malformed-json", "not-a-mapping", "invalid-content"],
)
def test_a_bad_layout_file_is_one_value_error_naming_the_file(tmp_path, suffix, text):
    path = tmp_path / f"bad{suffix}"
    path.write_text(text)
    with pytest.raises(ValueError) as err:
        TactileLayout.from_file(path)
    assert str(err.value).startswith(f"{path}: ") and "\n" not in str(err.value)


def test_a_missing_layout_file_is_a_value_error_naming_it(tmp_path):
    with pytest.raises(ValueError, match="nope.yaml: tactile layout file does not exist"):
        TactileLayout.from_file(tmp_path / "nope.yaml")


def test_layout_difference_says_what_differs_not_the_same_name_twice():
    a = TactileLayout.from_dict(layout_dict())
    b = TactileLayout.from_dict(layout_dict(pitch_mm=[1.0, 2.0]))
    text = a.difference(b)
    assert "both named 'test_hand'" in text and "['pitch_mm']" in text
    assert a.fingerprint() in text and b.fingerprint() in text and text.count("test_hand") == 1
    c = TactileLayout.from_dict(layout_dict(name="other"))
    assert "name 'test_hand' vs 'other'" in a.difference(c) and "no field differs" in a.difference(c)


def test_missing_layout_keys_are_named():
    d = layout_dict()
    del d["grid"]
    with pytest.raises(ValueError, match="missing keys \\['grid'\\]"):
        TactileLayout.from_dict(d)


@pytest.mark.parametrize("suffix", [".yaml", ".json"])
def test_another_hand_loads_from_a_file_and_round_trips(tmp_path, suffix):
    path = tmp_path / f"hand{suffix}"
    d = layout_dict()
    path.write_text(json.dumps(d) if suffix == ".json" else yaml.safe_dump(d))
    layout = TactileLayout.from_file(path)
    assert layout.num_fingers == 2 and layout.taxels_per_finger == 10
    assert layout.patch_index()[0].tolist() == [0, 0, 1, 2, 2, 3, 3, 1, 4, 4]
    again = TactileLayout.from_dict(json.loads(json.dumps(layout.to_dict())))
    assert again == layout and again.fingerprint() == layout.fingerprint()


def test_fingerprint_changes_with_the_patch_maps():
    a = TactileLayout.from_dict(layout_dict())
    b = TactileLayout.from_dict(layout_dict(patch_maps={"M": "ttcbb\nlcclr"}))
    assert a.fingerprint() != b.fingerprint()
    assert builtin_layout().fingerprint() == builtin_layout().fingerprint()


def test_unknown_builtin_layout_lists_the_available_ones():
    with pytest.raises(ValueError, match="retouch_sim_hand"):
        builtin_layout("no_such_hand")


def test_the_sample_hand_file_builds_a_policy_that_runs():
    from pathlib import Path

    from retouch_rl.modules.configuration import PolicyConfig
    from retouch_rl.modules.policy import ReTouchPolicy, example_inputs

    layout = TactileLayout.from_file(Path(__file__).resolve().parents[1] / "examples" / "my_hand.yaml")
    assert layout.name == "my_hand" and layout.fingerprint() != builtin_layout().fingerprint()
    policy = ReTouchPolicy(PolicyConfig.preset("tiny"), layout=layout).eval()
    td = example_inputs(policy.cfg, 2)
    with torch.no_grad():
        policy.full_pass(td)
        policy.refine(td, 8)
    assert torch.isfinite(td["policy", "chunk"]).all()
