"""DemoDataset: metadata, a stored seed-fixed split, train-only statistics, clear errors on bad input."""
import json

import numpy as np
import pytest

from retouch_rl.data import DemoDataset, EpisodeWriter, finalize_dataset, make_split, write_synthetic_dataset
from retouch_rl.data.synthetic import synthetic_episode
from retouch_rl.layout import TactileLayout, builtin_layout
from retouch_rl.schema import SCHEMA_VERSION


@pytest.fixture()
def ds(tmp_path):
    return write_synthetic_dataset(tmp_path / "d", num_episodes=12, image_size=8, min_length=3, max_length=20)


def test_metadata_describes_the_episodes(ds):
    m = ds.meta
    assert m.schema_version == SCHEMA_VERSION
    assert m.tasks == ("PipettePress", "BottleGrasp", "CobGrasp")
    assert set(m.instructions) == set(m.tasks)
    assert m.fps == pytest.approx(50.0) and m.control_dt == pytest.approx(0.02)
    assert m.layout.fingerprint() == builtin_layout().fingerprint() == m.layout_fingerprint
    assert len(m.episode_lengths) == len(ds) == 12
    assert ds.num_steps == sum(m.episode_lengths)
    assert all(ds.arrays(e.index)["tactile"].shape[0] == e.length for e in ds.episodes)


def test_split_is_seed_fixed_disjoint_and_stored(ds):
    s = ds.split
    assert not set(s.train) & set(s.test)
    assert sorted(s.train + s.test) == list(range(len(ds)))
    assert make_split(ds.meta.episode_tasks, s.test_fraction, s.seed) == s
    assert make_split(ds.meta.episode_tasks, s.test_fraction, s.seed + 1).split_id != s.split_id
    stored = json.loads((ds.root / "split.json").read_text())
    assert stored["split_id"] == s.split_id == DemoDataset(ds.root).split_id
    # stratified: every task keeps episodes on both sides
    for task in ds.meta.tasks:
        assert any(ds.episodes[i].task == task for i in s.test)
        assert any(ds.episodes[i].task == task for i in s.train)


def test_paper_proportions_by_default():
    split = make_split(["A"] * 450 + ["B"] * 450)
    assert (len(split.train), len(split.test)) == (800, 100)


def test_statistics_come_from_the_train_split_only(ds):
    def moments(ids):
        tac = np.concatenate([np.asarray(ds.arrays(i)["tactile"]).reshape(-1, 3) for i in ids]).astype(np.float64)
        act = np.concatenate([np.asarray(ds.arrays(i)["action"]) for i in ids]).astype(np.float64)
        pro = np.concatenate([np.asarray(ds.arrays(i)["proprio"]) for i in ids]).astype(np.float64)
        return tac, act, pro

    tac, act, pro = moments(ds.split.train)
    st = ds.stats
    np.testing.assert_allclose(st.taxel_mean, tac.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(st.taxel_std, tac.std(0), rtol=1e-4)
    np.testing.assert_allclose(st.action_mean, act.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(st.action_std, act.std(0), rtol=1e-4)
    np.testing.assert_allclose(st.proprio_std, pro.std(0), rtol=1e-4)
    assert st.num_frames == sum(ds.episodes[i].length for i in ds.split.train)
    _, act_all, _ = moments(range(len(ds)))
    assert not np.allclose(st.action_mean, act_all.mean(0), rtol=1e-5, atol=1e-6)
    assert st.split_id == ds.split_id
    assert json.loads((ds.root / "stats.json").read_text())["split_id"] == ds.split_id


def test_delta_statistics_are_chunk_targets_minus_the_chunk_start_state(ds):
    deltas = []
    for i in ds.split.train:
        a, p = (np.asarray(ds.arrays(i)[k], dtype=np.float64) for k in ("action", "proprio"))
        deltas += [a[t + j] - p[t] for t in range(len(a)) for j in range(16) if t + j < len(a)]
    deltas = np.stack(deltas)
    np.testing.assert_allclose(ds.stats.action_delta_mean, deltas.mean(0), rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(ds.stats.action_delta_std, deltas.std(0), rtol=1e-4)


def test_a_statistics_cache_without_delta_entries_is_recomputed(ds):
    path = ds.root / "stats.json"
    # as the first version wrote it: no delta entries, no sha256
    old = {k: v for k, v in json.loads(path.read_text()).items() if not k.startswith("action_delta") and k != "sha256"}
    path.write_text(json.dumps(old))
    fresh = DemoDataset(ds.root).stats
    np.testing.assert_allclose(fresh.action_delta_std, ds.stats.action_delta_std)
    assert "action_delta_std" in json.loads(path.read_text())


def test_truncated_episode_names_the_file(ds):
    f = ds.episodes[3].path / "tactile.memmap"
    with open(f, "r+b") as fh:
        fh.truncate(100)
    with pytest.raises(ValueError, match=r"ep_000003/tactile.memmap: truncated or corrupt episode"):
        DemoDataset(ds.root)


def test_corrupt_episode_metadata_names_the_file(ds):
    (ds.episodes[2].path / "episode.json").write_text('{"length": 3, "fil')
    with pytest.raises(ValueError, match=r"ep_000002/episode.json: corrupt episode metadata"):
        DemoDataset(ds.root)


def test_corrupt_bytes_are_found_by_verify(ds):
    f = ds.episodes[1].path / "images" / "front.memmap"
    data = bytearray(f.read_bytes())
    data[5] ^= 0xFF
    f.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"ep_000001/images/front.memmap: corrupt episode data"):
        DemoDataset(ds.root).verify()


def test_schema_version_mismatch_names_the_file(ds):
    meta = json.loads((ds.root / "meta.json").read_text())
    meta["schema_version"] = SCHEMA_VERSION + 1
    (ds.root / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"meta.json: schema version mismatch"):
        DemoDataset(ds.root)


def test_layout_mismatch_is_rejected(ds):
    d = builtin_layout().to_dict()
    d["name"] = "other_hand"
    d["patch_maps"]["T16"] = list(reversed(d["patch_maps"]["T16"]))
    with pytest.raises(ValueError, match=r"meta.json: the dataset's tactile layout differs from the model's: "
                                         r"name 'retouch_sim_hand' vs 'other_hand', fingerprint \w+ vs \w+, differing fields \['patch_maps'\]"):
        DemoDataset(ds.root, layout=TactileLayout.from_dict(d))
    d["name"] = "retouch_sim_hand"  # same name, other content: the message says which field differs
    with pytest.raises(ValueError, match=r"both named 'retouch_sim_hand', fingerprint \w+ vs \w+, differing fields \['patch_maps'\]"):
        DemoDataset(ds.root, layout=TactileLayout.from_dict(d))
    DemoDataset(ds.root, layout=builtin_layout())


def test_nan_in_stored_taxels_names_the_episode(ds, record_crc):
    e = ds.split.test[0]  # even a held-out episode is checked
    ep = ds.episodes[e]
    mm = np.memmap(ep.path / "tactile.memmap", dtype="float32", mode="r+", shape=(ep.length, 5, 120, 3))
    mm[0, 1, 2, 0] = np.nan
    mm.flush()
    record_crc(ep.path, "tactile")  # as another writer would store it: the crc32 matches, only the NaN check finds it
    (ds.root / "stats.json").unlink()
    with pytest.raises(ValueError, match=rf"ep_{e:06d}/tactile.memmap: 1 NaN/inf values in stored tactile"):
        DemoDataset(ds.root).stats


def test_writer_rejects_nan_and_bad_shapes_without_touching_the_dataset(ds):
    before = {p: p.read_bytes() for p in ds.root.rglob("*.json")}
    w = EpisodeWriter(ds.root, tasks=ds.meta.tasks, control_dt=0.02, image_shape=(8, 8, 3))
    steps = synthetic_episode(np.random.default_rng(0), 5, 8)
    steps["action"][2, 0] = float("nan")
    with pytest.raises(ValueError, match="episode field action: 1 non-finite"):
        w.write(steps, task="CobGrasp", success=True)
    steps = synthetic_episode(np.random.default_rng(0), 5, 8)
    steps["proprio"] = steps["proprio"][:, :17]
    with pytest.raises(ValueError, match=r"episode field proprio: expected shape \(B, 18\)"):
        w.write(steps, task="CobGrasp", success=True)
    with pytest.raises(ValueError, match="existing dataset has a different configuration"):
        EpisodeWriter(ds.root, tasks=ds.meta.tasks, control_dt=0.05, image_shape=(8, 8, 3))
    assert {p: p.read_bytes() for p in ds.root.rglob("*.json")} == before
    assert len(DemoDataset(ds.root)) == 12


def test_stale_split_is_reported_and_finalize_refreshes_it(ds):
    old = ds.split_id
    w = EpisodeWriter(ds.root, tasks=ds.meta.tasks, control_dt=0.02, image_shape=(8, 8, 3))
    w.write(synthetic_episode(np.random.default_rng(1), 6, 8), task="CobGrasp", success=True)
    with pytest.raises(ValueError, match="split.json: stale split"):
        DemoDataset(ds.root).split
    fresh = finalize_dataset(ds.root)
    assert len(fresh) == 13 and fresh.split_id != old and fresh.stats.split_id == fresh.split_id
