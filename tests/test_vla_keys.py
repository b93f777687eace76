"""TorchRL's VLA names at the dataset boundary: a window renamed by ``vla_keys`` is the same data, and
the loss gives the same value on it."""
import pytest
import torch
from tensordict import TensorDict
from torchrl.data.vla import (
    ACTION_CHUNK_KEY,
    ACTION_IS_PAD_KEY,
    IMAGE_KEY,
    INSTRUCTION_KEY,
    STATE_KEY,
    validate_vla_tensordict,
)

from retouch_rl.data import loader_from_config, read_windows, write_synthetic_dataset
from retouch_rl.modules.configuration import PolicyConfig
from retouch_rl.modules.policy import ReTouchPolicy
from retouch_rl.objectives.policy_loss import ReTouchLoss
from retouch_rl.schema import Keys
from retouch_rl.vla_keys import from_torchrl_vla, to_torchrl_vla

CFG = PolicyConfig.preset("tiny")


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    # Episodes of 3..12 steps: most windows run past the episode end, so the masks have both values.
    return write_synthetic_dataset(tmp_path_factory.mktemp("vla") / "d", num_episodes=6, min_length=3, max_length=12,
                                   image_size=CFG.image_size)


def _leaves(td: TensorDict) -> set:
    return set(td.keys(include_nested=True, leaves_only=True)) | ({Keys.INSTRUCTION} & set(td.keys()))


def test_a_window_in_torchrl_names_is_the_same_data(ds):
    ours = read_windows(ds, [0, 1, 2], [0, 1, 2])
    theirs = to_torchrl_vla(ours.clone())
    assert STATE_KEY in theirs.keys(True) and ACTION_CHUNK_KEY in theirs.keys(True) and INSTRUCTION_KEY in theirs.keys()
    assert {(*IMAGE_KEY, v) for v in ds.meta.views} <= set(theirs.keys(True, True))
    assert not {Keys.PROPRIO, Keys.ACTION_CHUNK, Keys.ACTION_MASK, Keys.IMAGES, Keys.INSTRUCTION} & set(theirs.keys())
    assert (theirs[ACTION_IS_PAD_KEY] == ~ours[Keys.ACTION_MASK]).all()  # True = padded, the inverse of ours
    assert theirs[ACTION_IS_PAD_KEY].any() and not theirs[ACTION_IS_PAD_KEY].all()
    assert torch.equal(theirs[ACTION_CHUNK_KEY], ours[Keys.ACTION_CHUNK])
    assert theirs[INSTRUCTION_KEY] == ours[Keys.INSTRUCTION]
    # TorchRL's own schema check accepts it, with the chunk as the action (a window has no per-step action)
    assert validate_vla_tensordict(theirs, action_key=ACTION_CHUNK_KEY) == []
    back = from_torchrl_vla(theirs.clone())
    assert _leaves(back) == _leaves(ours) and "observation" not in back.keys() and "vla_action" not in back.keys()
    assert (back.exclude(Keys.INSTRUCTION) == ours.exclude(Keys.INSTRUCTION)).all()
    assert back[Keys.INSTRUCTION] == ours[Keys.INSTRUCTION]


def test_data_keys_torchrl_yields_the_same_batches_in_torchrl_names(ds):
    cfg = {"dir": str(ds.root), "batch_size": 4, "augment": False}
    ours = loader_from_config(cfg).get_batch(3)
    theirs = loader_from_config({**cfg, "key_names": "torchrl"}).get_batch(3)
    assert ACTION_IS_PAD_KEY in theirs.keys() and Keys.ACTION_MASK not in theirs.keys()
    assert (from_torchrl_vla(theirs).exclude(Keys.INSTRUCTION) == ours.exclude(Keys.INSTRUCTION)).all()


def test_a_batch_in_torchrl_names_gives_the_same_loss_as_ours(ds):
    torch.manual_seed(0)
    policy = ReTouchPolicy(CFG)
    cfg = {"dir": str(ds.root), "batch_size": 6, "augment": False}
    ours = loader_from_config(cfg).get_batch(0)
    theirs = loader_from_config({**cfg, "key_names": "torchrl"}).get_batch(0)
    assert not ours[Keys.ACTION_MASK].all()  # padded steps: a mask read the wrong way round changes the loss
    a = ReTouchLoss(policy, seed=5)(ours)
    b = ReTouchLoss(policy, seed=5)(theirs)
    assert set(a.keys()) == set(b.keys())
    for k in a.keys():
        assert torch.equal(a[k], b[k]), k
    assert ACTION_IS_PAD_KEY in theirs.keys() and STATE_KEY in theirs.keys(True)  # the caller's batch keeps its names
    inverted = theirs.clone().set(ACTION_IS_PAD_KEY, ~theirs[ACTION_IS_PAD_KEY])
    assert not torch.equal(ReTouchLoss(policy, seed=5)(inverted)["loss_act_fore"], a["loss_act_fore"])


def test_set_keys_renames_the_entries_the_loss_reads(ds):
    torch.manual_seed(0)
    policy = ReTouchPolicy(CFG)
    batch = read_windows(ds, [0, 3], [1, 2])
    want = ReTouchLoss(policy, seed=2)(batch)
    loss = ReTouchLoss(policy, seed=2)
    loss.set_keys(action_mask="valid", action_chunk=("target", "chunk"))
    renamed = batch.clone()
    renamed.rename_key_(Keys.ACTION_MASK, "valid")
    renamed.rename_key_(Keys.ACTION_CHUNK, ("target", "chunk"))
    got = loss(renamed)
    assert all(torch.equal(got[k], want[k]) for k in want.keys())
    with pytest.raises(ValueError, match=r"\('target', 'chunk'\): missing from the training batch"):
        loss(renamed.exclude(("target", "chunk")))


def test_a_batch_with_both_names_or_an_integer_pad_mask_is_refused(ds):
    batch = read_windows(ds, [0], [0])
    both = batch.clone().set(ACTION_IS_PAD_KEY, ~batch[Keys.ACTION_MASK])
    with pytest.raises(ValueError, match="action_mask and action_is_pad: the batch holds both names of one entry"):
        to_torchrl_vla(both)
    assert Keys.PROPRIO in both.keys() and "observation" not in both.keys()  # refused before any rename
    with pytest.raises(ValueError, match=r"proprio and \('observation', 'state'\): the batch holds both names"):
        to_torchrl_vla(batch.clone().set(STATE_KEY, batch[Keys.PROPRIO]))
    theirs = to_torchrl_vla(batch.clone())
    theirs[ACTION_IS_PAD_KEY] = theirs[ACTION_IS_PAD_KEY].to(torch.uint8)  # ~1 would be 254, still "True"
    with pytest.raises(ValueError, match="action_is_pad: expected a bool"):
        from_torchrl_vla(theirs)
    assert ACTION_IS_PAD_KEY in theirs.keys() and STATE_KEY in theirs.keys(True)


def test_an_unknown_key_convention_is_refused(ds):
    with pytest.raises(ValueError, match=r"data.key_names: expected one of \['ours', 'torchrl'\], got 'lerobot'"):
        loader_from_config({"dir": str(ds.root), "key_names": "lerobot"})
