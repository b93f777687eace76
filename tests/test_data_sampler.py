"""Window sampler: every window is a direct slice of the stored episode, padded as specified."""
import numpy as np
import pytest
import torch

from retouch_rl.data import (
    DemoDataset,
    WindowIndex,
    WindowSampler,
    make_window_loader,
    read_windows,
    write_synthetic_dataset,
)
from retouch_rl.schema import HISTORY, HORIZON, REFINE_OFFSETS, Keys


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    # Lengths 3..30: shorter than the history and the horizon, so both ends pad.
    return write_synthetic_dataset(tmp_path_factory.mktemp("syn") / "d", num_episodes=9, min_length=3, max_length=30, image_size=8)


def reference_window(ds, e, t):
    """The window spelled out from the definition, one frame at a time."""
    a = ds.arrays(e)
    T = ds.episodes[e].length

    def frame(i):
        return a["tactile"][min(max(i, 0), T - 1)]

    return {
        Keys.TACTILE_WINDOW: np.stack([frame(t - HISTORY + 1 + k) for k in range(HISTORY)]),
        Keys.FUTURE_TACTILE: np.stack([frame(t + k) for k in range(HORIZON)]),
        Keys.OFFSET_TACTILE_WINDOWS: np.stack(
            [np.stack([frame(t + o - HISTORY + 1 + k) for k in range(HISTORY)]) for o in REFINE_OFFSETS]
        ),
        Keys.ACTION_CHUNK: np.stack([a["action"][min(t + k, T - 1)] for k in range(HORIZON)]),
        Keys.ACTION_MASK: np.array([t + k < T for k in range(HORIZON)]),
        Keys.PROPRIO: a["proprio"][t],
        **{(Keys.IMAGES, v): a[f"images/{v}"][t] for v in ds.meta.views},
    }


def all_windows(ds, split="train", batch_size=4):
    loader = make_window_loader(ds, split, batch_size=batch_size, augment=False, mode="epoch", shuffle=False)
    return list(loader), loader


def test_windows_match_direct_slices_including_padding(ds):
    batches, _ = all_windows(ds)
    checked = 0
    for td in batches:
        for i in range(td.batch_size[0]):
            e, t = int(td[Keys.EPISODE][i]), int(td[Keys.STEP][i])
            for key, want in reference_window(ds, e, t).items():
                np.testing.assert_array_equal(td[key][i].numpy(), want, err_msg=f"{key} at episode {e} step {t}")
            assert td[Keys.TASK_ID][i] == ds.episodes[e].task_id
            assert td[Keys.INSTRUCTION][i] == ds.meta.instructions[ds.episodes[e].task]
            checked += 1
    assert checked >= 30


def test_padding_repeats_first_frame_and_last_action(ds):
    short = min(ds.split.train, key=lambda e: ds.episodes[e].length)
    T = ds.episodes[short].length
    a = ds.arrays(short)
    td = read_windows(ds, [short, short], [0, T - 1])
    assert (td[Keys.TACTILE_WINDOW][0] == torch.from_numpy(np.array(a["tactile"][0])).expand(HISTORY, -1, -1, -1)).all()
    assert td[Keys.ACTION_MASK][1].tolist() == [True] + [False] * (HORIZON - 1)
    assert (td[Keys.ACTION_CHUNK][1] == torch.from_numpy(np.array(a["action"][T - 1]))).all()
    assert td[Keys.ACTION_MASK][0].sum() == min(T, HORIZON)


def test_every_chunk_start_is_reachable(ds):
    batches, loader = all_windows(ds)
    seen = {(int(e), int(t)) for td in batches for e, t in zip(td[Keys.EPISODE], td[Keys.STEP])}
    index = loader.sampler.index
    want = {(int(e), t) for e, n in zip(index.episodes, index.lengths) for t in range(n)}
    # epoch mode drops only the last partial batch
    assert len(want - seen) < 4 and seen <= want
    random = make_window_loader(ds, batch_size=16, augment=False, seed=3)
    drawn = set()
    for k in range(400):
        e, t = index.locate(random.sampler.batch(k))
        drawn |= set(zip(e.tolist(), t.tolist()))
    assert drawn == want


def test_same_seed_same_batches_and_resume_continues(ds):
    a = make_window_loader(ds, batch_size=4, seed=7)
    first = [td for _, td in zip(range(3), a)]
    b = make_window_loader(ds, batch_size=4, seed=7)
    assert all((x[Keys.TACTILE_WINDOW] == y[Keys.TACTILE_WINDOW]).all() for x, y in zip(first, [td for _, td in zip(range(3), b)]))
    state = a.state_dict()
    resumed = make_window_loader(ds, batch_size=4, seed=7)
    resumed.load_state_dict(state)
    nxt_a, nxt_r = next(iter(a)), next(iter(resumed))
    assert (nxt_a[Keys.STEP] == nxt_r[Keys.STEP]).all()
    assert (nxt_a[Keys.IMAGES, "front"] == nxt_r[Keys.IMAGES, "front"]).all()
    other = make_window_loader(ds, batch_size=4, seed=8)
    assert not all((x[Keys.STEP] == y[Keys.STEP]).all() for x, y in zip(first, [td for _, td in zip(range(3), other)]))


def test_ranks_take_disjoint_slices_of_the_global_batch(ds):
    index = WindowIndex.build(ds, ds.split.train)
    whole = WindowSampler(index, batch_size=8, seed=1).batch(5)
    parts = [WindowSampler(index, batch_size=4, seed=1, rank=r, world_size=2).batch(5) for r in range(2)]
    assert np.array_equal(np.concatenate(parts), whole)
    epoch = [WindowSampler(index, batch_size=2, seed=1, mode="epoch", rank=r, world_size=2) for r in range(2)]
    shards = [set(np.concatenate([s.batch(k) for k in range(s.batches_per_epoch)]).tolist()) for s in epoch]
    assert not shards[0] & shards[1]
    assert len(shards[0]) == len(shards[1])


def test_task_weights_mix_batches(ds):
    index = WindowIndex.build(ds, ds.split.train)
    tasks = sorted(set(index.tasks))
    only = WindowSampler(index, batch_size=64, task_weights={tasks[0]: 1.0})
    e, _ = index.locate(only.batch(0))
    assert {ds.episodes[i].task for i in e} == {tasks[0]}
    mixed = WindowSampler(index, batch_size=4000, task_weights={tasks[0]: 3.0, tasks[1]: 1.0})
    e, _ = index.locate(mixed.batch(0))
    share = np.mean([ds.episodes[i].task == tasks[0] for i in e])
    assert 0.72 < share < 0.78
    with pytest.raises(ValueError, match="task_weights"):
        WindowSampler(index, batch_size=4, task_weights={"NoSuchTask": 1.0})


def test_empty_split_is_rejected(tmp_path):
    ds = write_synthetic_dataset(tmp_path / "d", num_episodes=3, test_fraction=0.0, image_size=8)
    with pytest.raises(ValueError, match="split.json.*'test' split is empty"):
        make_window_loader(ds, "test")


def test_nan_in_a_stored_window_names_the_file(tmp_path, record_crc):
    ds = write_synthetic_dataset(tmp_path / "d", num_episodes=3, image_size=8, min_length=5, max_length=5)
    e = ds.split.train[0]
    path = ds.episodes[e].path / "action.memmap"
    mm = np.memmap(path, dtype="float32", mode="r+", shape=(5, 18))
    mm[2, 3] = np.nan
    mm.flush()
    record_crc(ds.episodes[e].path, "action")  # stored so by another writer: only the NaN check finds it
    loader = make_window_loader(DemoDataset(tmp_path / "d"), batch_size=4, augment=False, mode="epoch", shuffle=False)
    with pytest.raises(ValueError, match="action.memmap: NaN"):
        list(loader)


def test_tactile_augmentation_comes_from_the_data_config(ds):
    from retouch_rl.data.window_sampler import loader_from_config

    base = {"batch_size": 4, "seed": 0, "augment": False}
    clean = loader_from_config(base, dataset=ds).get_batch(0)
    noisy = loader_from_config({**base, "tactile_augment": {"noise": 0.1}}, dataset=ds).get_batch(0)
    off = loader_from_config({**base, "tactile_augment": {"noise": 0.0}}, dataset=ds).get_batch(0)
    assert torch.equal(clean[Keys.TACTILE_WINDOW], off[Keys.TACTILE_WINDOW])
    err = noisy[Keys.TACTILE_WINDOW] - clean[Keys.TACTILE_WINDOW]
    assert err.std() == pytest.approx(0.1, rel=0.1)
    assert torch.equal(noisy[Keys.ACTION_CHUNK], clean[Keys.ACTION_CHUNK])
    with pytest.raises(ValueError, match=r"data.tactile_augment: unknown keys \['nosie'\]"):
        loader_from_config({**base, "tactile_augment": {"nosie": 0.1}}, dataset=ds)


def test_slice_sampler_pads_short_episodes_but_never_starts_in_a_long_ones_tail():
    """The facts the module docstring gives for not using TorchRL's SliceSampler (0.14.1), checked on
    the installed version: it pads (last step repeated, flagged in ("collector", "mask")), but only
    episodes shorter than the slice; a longer episode's last HORIZON - 1 starts are never drawn."""
    from tensordict import TensorDict
    from torchrl.data import LazyTensorStorage, SliceSampler, TensorDictReplayBuffer

    lengths = torch.tensor([40, 5])  # one episode longer than a chunk, one shorter
    episode = torch.repeat_interleave(torch.arange(2), lengths)
    step = torch.cat([torch.arange(int(n)) for n in lengths])
    sampler = SliceSampler(slice_len=HORIZON, strict_length=False, pad_output=True, traj_key="episode")
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(len(step)), sampler=sampler, batch_size=HORIZON * 400)
    rb.extend(TensorDict({"episode": episode, "step": step}, [len(step)]))
    torch.manual_seed(0)
    s = rb.sample().reshape(-1, HORIZON)
    short = s["episode"][:, 0] == 1
    assert (s["step"][short] == torch.tensor([0, 1, 2, 3] + [4] * (HORIZON - 4))).all()  # padded ...
    assert (s["collector", "mask"][short].sum(1) == 5).all()  # ... and flagged
    starts = set(s["step"][~short, 0].tolist())
    assert starts == set(range(40 - HORIZON + 1))  # never 25..39, which make_window_loader draws
