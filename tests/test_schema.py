"""The data contract: one key schema, validated at the boundaries with clear errors."""
from __future__ import annotations

import pytest
import torch

from retouch_rl import schema
from retouch_rl.schema import FIELDS, Keys, check_field, check_tensor


def key_values() -> dict[str, object]:
    return {k: v for k, v in vars(Keys).items() if k.isupper()}


def test_every_key_is_distinct():
    values = list(key_values().values())
    assert len(values) == len(set(values))


def test_fields_describe_schema_keys_with_the_contract_shapes():
    assert set(f.key for f in FIELDS.values()) <= set(key_values().values())
    assert FIELDS["tactile"].shape == (5, 120, 3)
    assert FIELDS["tactile_window"].shape == (10, 5, 120, 3)
    assert FIELDS["proprio"].shape == (18,)
    assert FIELDS["action_chunk"].shape == (16, 18)
    assert FIELDS["offset_tactile_windows"].shape == (3, 10, 5, 120, 3)
    assert schema.STATE_DIM == schema.ARM_DOF + schema.HAND_DOF == 18
    assert schema.HORIZON % schema.SEGMENT == 0 and max(schema.REFINE_OFFSETS) < schema.HORIZON


def test_policy_state_lives_under_one_sub_tensordict():
    state = [Keys.PHASE, Keys.CHUNK, Keys.NOISE, Keys.LATENTS, Keys.CHUNK_STATE, Keys.CONTEXT]
    assert all(isinstance(k, tuple) and k[0] == Keys.POLICY for k in state)


def test_valid_tensors_pass_unchanged_with_any_batch_dims():
    x = torch.zeros(4, 2, 10, 5, 120, 3)
    assert check_field("tactile_window", x) is x
    y = x[0]
    assert check_field("tactile_window", y, batch_dims=1) is y


@pytest.mark.parametrize(
    "field, shape, batch_dims, expected",
    [
        ("tactile_window", (10, 5, 120, 3), 1, "tactile_window: expected shape (B, 10, 5, 120, 3), got (10, 5, 120, 3)"),
        ("tactile", (2, 5, 120), None, "tactile: expected shape (*B, 5, 120, 3), got (2, 5, 120)"),
        ("proprio", (3, 1, 18), 1, "proprio: expected shape (B, 18), got (3, 1, 18)"),
        ("action_chunk", (2, 16, 17), None, "action_chunk: expected shape (*B, 16, 18), got (2, 16, 17)"),
    ],
)
def test_wrong_shape_names_key_expected_and_actual(field, shape, batch_dims, expected):
    with pytest.raises(ValueError) as err:
        check_field(field, torch.zeros(shape), batch_dims=batch_dims)
    assert str(err.value) == expected


def test_size_one_dims_are_not_broadcast():
    with pytest.raises(ValueError, match="expected shape"):
        check_field("tactile", torch.zeros(2, 1, 120, 3))


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_non_finite_values_are_rejected(bad):
    x = torch.zeros(2, 18)
    x[1, 3] = bad
    with pytest.raises(ValueError, match="proprio: 1 non-finite"):
        check_field("proprio", x)


def test_dtype_and_range_are_checked():
    with pytest.raises(ValueError, match="tactile: expected dtype torch.float32, got torch.float64"):
        check_field("tactile", torch.zeros(5, 120, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match="score: values must be <= 1.0"):
        check_field("score", torch.tensor([0.5, 1.5]))
    with pytest.raises(ValueError, match="phase: values must be <= 15"):
        check_field("phase", torch.tensor([16]))
    assert check_field("action_mask", torch.ones(3, 16, dtype=torch.bool)).shape == (3, 16)


def test_non_tensors_are_rejected():
    with pytest.raises(ValueError, match="proprio: expected a torch.Tensor, got list"):
        check_tensor("proprio", [0.0] * 18, (18,))
