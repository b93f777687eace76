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
        ({"patch_maps": {"M": "ttcbb\nllcr"}}, "has 9 taxels, expected 10"),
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
