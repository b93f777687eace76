"""collect: real scripted experts through a TorchRL collector; successful episodes only; resumable."""
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from retouch_rl.data import DemoDataset

CONFIGS = str(Path(__file__).resolve().parents[1] / "configs")
TASK = "ButtonPress"  # the quickest expert


def collect_cfg(out, episodes, **kw):
    over = [f"task={TASK}", f"episodes={episodes}", f"out_dir={out}", "image_size=32", "workers=1", "frames_per_batch=64", "progress=false"]
    over += [f"{k}={v}" for k, v in kw.items()]
    with initialize_config_dir(config_dir=CONFIGS, version_base="1.3"):
        return compose("collect", overrides=over)


def run_collect(out, episodes, **kw):
    from retouch_rl.recipes import collect

    collect.main(collect_cfg(out, episodes, **kw))


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    """Two episodes through the console script's path, without ``out_dir``: the dataset is ``demos/``
    in the run folder, and nothing lands in the current directory."""
    from retouch_rl.cli import main

    folder, cwd = tmp_path_factory.mktemp("col"), os.getcwd()
    os.chdir(folder)
    try:
        assert main(["collect", f"task={TASK}", "episodes=2", "image_size=32", "workers=1", "frames_per_batch=64",
                     "progress=false"]) == 0
    finally:
        os.chdir(cwd)
    assert [p.name for p in folder.iterdir()] == ["runs"]
    (out,) = folder.glob("runs/collect/*/*/demos")
    return out


def test_collect_stores_successful_expert_episodes(collected):
    ds = DemoDataset(collected)
    ds.verify()
    assert len(ds) == 2 and all(e.success and e.task == TASK and e.score == 1.0 for e in ds.episodes)
    assert ds.meta.instructions[TASK]
    assert ds.meta.image_shape == (32, 32, 3) and ds.meta.fps == pytest.approx(50.0)
    a = ds.arrays(0)
    assert a["score"][-1] == 1.0 and a["images/front"].dtype.name == "uint8"
    state = json.loads((collected / "collect_state.json").read_text())
    assert state[f"{TASK}/standard"]["attempts"] >= 2
    assert (collected / "split.json").exists() and ds.stats.split_id == ds.split_id


def test_setting_params_fix_what_the_cameras_see(collected, tmp_path):
    import numpy as np

    from retouch_rl.recipes import collect

    def first_views(root):
        ds = DemoDataset(root)
        return [np.asarray(ds.arrays(i)["images/front"][0]) for i in range(len(ds))]

    drawn = first_views(collected)
    assert not np.array_equal(drawn[0], drawn[1])  # the pedestal is drawn anew per episode
    collect.main(collect_cfg(tmp_path / "fixed", 2, setting_params="{x:0.56,y:0.0,height:0.06}"))
    fixed = first_views(tmp_path / "fixed")
    assert np.array_equal(fixed[0], fixed[1])  # held in place: only the hidden actuation force differs
    with pytest.raises(ValueError, match="unknown setting_params"):
        collect.main(collect_cfg(tmp_path / "bad", 2, setting_params="{heigth:0.06}"))


def test_collect_again_with_the_same_target_adds_nothing(collected):
    before = sorted(p.name for p in (collected / "episodes").iterdir())
    run_collect(collected, 2)
    assert sorted(p.name for p in (collected / "episodes").iterdir()) == before


def test_collect_after_losing_its_state_file_replays_nothing(collected, tmp_path):
    import shutil

    out = tmp_path / "d"
    shutil.copytree(collected, out)
    (out / "collect_state.json").unlink()  # deleted, or a dataset that came from import_lerobot
    old_seeds = {e.seed for e in DemoDataset(out).episodes}
    run_collect(out, 3)
    ds = DemoDataset(out)
    ds.verify()
    assert len(ds) == 3
    assert ds.episodes[2].seed not in old_seeds, "a run with no state file reused an earlier run's env seed"
    assert len({e.files["tactile"]["crc32"] for e in ds.episodes}) == 3, "an episode was written twice"
    assert json.loads((out / "collect_state.json").read_text())[f"{TASK}/standard"]["runs"] == 2


def test_next_round_is_past_every_round_a_stored_seed_belongs_to():
    from omegaconf import OmegaConf

    from retouch_rl.envs.task import task_id
    from retouch_rl.recipes.collect import next_round, round_seed

    cfg = OmegaConf.create({"seed": 0, "setting": "standard"})
    seed = lambda rnd, w: round_seed(0, task_id(TASK), "standard", rnd, w)  # noqa: E731
    imported = [{"seed": seed(0, 0), "extra": {}}, {"seed": seed(1, 1), "extra": {}}]  # seeds, no run numbers
    assert next_round(cfg, TASK, imported, None, workers=2) == 2
    assert next_round(cfg, TASK, imported, None, workers=1) == 1  # round 1 worker 0's seed was never used
    assert next_round(cfg, TASK, [{"seed": seed(0, 0), "extra": {"run": 4}}], None, workers=1) == 5
    assert next_round(cfg, TASK, [], {"runs": 3}, workers=1) == 3
    with pytest.raises(ValueError, match="collect_state.json: no record of the ButtonPress/standard runs, and 1 stored"):
        next_round(cfg, TASK, [{"seed": None, "extra": {}}], None, workers=1)


@pytest.mark.parametrize(
    "override, named",
    [("image_size=7", "image_size"), ("frames_per_batch=0", "frames_per_batch"), ("episodes=0", "episodes"),
     ("episodes=two", "episodes"), ("workers=0", "workers"), ("collector=threads", "collector"),
     ("max_attempts_factor=0", "max_attempts_factor"),
     ("test_fraction=1.0", "test_fraction"), ("seed=-1", "seed"), ("task=NoSuchTask", "task"),
     ("setting=bogus", "setting"), ("setting_params={heigth:0.06}", "unknown setting_params"),
     ("sensor.noise_rel=-1", "noise_rel"), ("progress=maybe", "progress")],
)
def test_a_bad_config_fails_in_one_line_before_writing_anything(tmp_path, override, named):
    from retouch_rl.recipes import collect

    key, value = override.split("=", 1)
    cfg = collect_cfg(tmp_path / "d", value, **{}) if key == "episodes" else collect_cfg(tmp_path / "d", 2, **{key: value})
    with pytest.raises(ValueError) as err:
        collect.main(cfg)
    assert named in str(err.value) and "\n" not in str(err.value)
    assert not (tmp_path / "d").exists(), "a refused collect left a folder that blocks the corrected rerun"


def test_out_that_is_a_file_or_a_foreign_folder_is_refused_untouched(tmp_path):
    from retouch_rl.recipes import collect

    afile = tmp_path / "afile.txt"
    afile.write_text("x")
    with pytest.raises(ValueError, match="out: .*afile.txt is a file"):
        collect.main(collect_cfg(afile, 2))
    foreign = tmp_path / "home"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="out: .*home is a non-empty folder without meta.json"):
        collect.main(collect_cfg(foreign, 2))
    assert sorted(p.name for p in foreign.iterdir()) == ["notes.txt"] and afile.read_text() == "x"


def test_the_corrected_rerun_after_a_refused_one_collects(tmp_path):
    from retouch_rl.recipes import collect

    with pytest.raises(ValueError, match="image_size"):
        collect.main(collect_cfg(tmp_path / "d", 2, image_size=7))
    run_collect(tmp_path / "d", 2)
    assert len(DemoDataset(tmp_path / "d")) == 2


KILLED = textwrap.dedent(
    """
    import sys
    sys.path.insert(0, {tests!r})
    from test_data_collect import run_collect
    run_collect(sys.argv[1], 4, workers=2, frames_per_batch=40)
    """
)


def _children(pid: int) -> list[int]:
    """Processes whose parent is ``pid`` (from /proc)."""
    out = []
    for p in Path("/proc").iterdir():
        try:
            if p.name.isdigit() and int((p / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(p.name))
        except (OSError, IndexError, ValueError):
            continue
    return out


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads the process table from /proc")
def test_kill_mid_collection_leaves_no_worker_and_the_rerun_loses_or_duplicates_nothing(tmp_path):
    out = tmp_path / "d"
    env = {**os.environ, "RL_WARNINGS": "False"}
    proc = subprocess.Popen([sys.executable, "-c", KILLED.format(tests=str(Path(__file__).parent)), str(out)], env=env)
    workers = []
    try:
        deadline = time.time() + 120
        while time.time() < deadline and proc.poll() is None:
            if (out / "episodes").exists() and len(list((out / "episodes").glob("ep_*"))) >= 1:
                break
            time.sleep(0.1)
        assert proc.poll() is None, "the collection finished before it could be killed"
        workers = _children(proc.pid)
        assert len(workers) >= 2  # the MultiSyncCollector's env processes
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
    deadline = time.time() + 15
    while time.time() < deadline and any(_alive(w) for w in workers):
        time.sleep(0.2)
    alive = [w for w in workers if _alive(w)]
    for w in alive:
        os.kill(w, signal.SIGKILL)
    assert not alive, "collect workers outlived the killed collection"
    n_killed = len(DemoDataset(out))
    assert 1 <= n_killed < 4
    killed_seeds = {e.seed for e in DemoDataset(out).episodes}
    run_collect(out, 4)
    ds = DemoDataset(out)
    ds.verify()
    assert len(ds) == 4
    crcs = [e.files["tactile"]["crc32"] for e in ds.episodes]
    assert len(set(crcs)) == 4, "a resumed run replayed an episode"
    assert not {e.seed for e in ds.episodes[n_killed:]} & killed_seeds  # the resumed run drew its own seeds
    assert not [p for p in (out / "episodes").iterdir() if not p.name.startswith("ep_")], "a temporary folder is left"
    assert json.loads((out / "collect_state.json").read_text())[f"{TASK}/standard"]["runs"] == 2


def stored_seeds_match_their_workers(root):
    from retouch_rl.data.dataset import read_episode_json
    from retouch_rl.envs.task import task_id
    from retouch_rl.recipes.collect import round_seed

    DemoDataset(root).verify()
    stored = [read_episode_json(p) for p in sorted((root / "episodes").glob("ep_*"))]
    assert {e["extra"]["worker"] for e in stored} <= {0, 1}
    return all(e["seed"] == round_seed(0, task_id(TASK), "standard", 0, e["extra"]["worker"]) for e in stored)


def test_two_workers_collect_through_multisync(tmp_path):
    from retouch_rl.recipes import collect

    collect.main(collect_cfg(tmp_path / "d", 2, collector="multi_sync", workers=2, frames_per_batch=40))
    ds = DemoDataset(tmp_path / "d")
    assert len(ds) == 2 and all(e.success for e in ds.episodes)
    assert stored_seeds_match_their_workers(tmp_path / "d")


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["multi_async", "distributed"])
def test_other_collectors_collect_with_each_episode_seeded_by_its_own_worker(tmp_path, kind):
    """multi_async yields one worker's batch at a time, distributed rows with its own trajectory ids:
    the worker entry on every step still names the worker, so the stored seed is that worker's."""
    import numpy as np

    from retouch_rl.envs import make_env
    from retouch_rl.recipes import collect

    collect.main(collect_cfg(tmp_path / "d", 3, collector=kind, workers=2, frames_per_batch=40))
    ds = DemoDataset(tmp_path / "d")
    assert len(ds) == 3 and stored_seeds_match_their_workers(tmp_path / "d")
    firsts = {}  # each worker's first episode starts from a reset of the env seeded with its recorded seed
    for i, e in enumerate(ds.episodes):
        firsts.setdefault(e.seed, i)
    assert len(firsts) == 2
    for seed, i in firsts.items():
        env = make_env(TASK, render=True, image_size=32, seed=seed, expert_labels=True)
        np.testing.assert_array_equal(np.asarray(ds.arrays(i)["images/front"][0]), env.reset()["images", "front"].numpy())
        env.close()


def test_collector_and_workers_default_to_what_num_workers_auto_did():
    """collector=auto workers=auto is the run num_workers=auto made: one in-process Collector on one
    core, else 2 workers of a MultiSyncCollector."""
    from omegaconf import OmegaConf

    from retouch_rl.recipes.collect import collector_choice

    cfg = collect_cfg("unused", 2)
    cfg.workers = "auto"
    assert collector_choice(cfg) == (("single", 1) if (os.cpu_count() or 1) < 2 else ("multi_sync", 2))
    pick = lambda **kw: collector_choice(OmegaConf.create(kw))  # noqa: E731
    assert pick(collector="auto", workers=1) == ("single", 1)
    assert pick(collector="auto", workers=3) == ("multi_sync", 3)
    assert pick(collector="ray", workers="auto") == ("ray", 2)
    with pytest.raises(ValueError, match="workers: collector=single runs 1 worker"):
        pick(collector="single", workers=2)
