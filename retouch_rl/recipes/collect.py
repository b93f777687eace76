"""Collect scripted-expert demonstrations into a dataset folder (keeps successful episodes only).

``retouch-rl collect task=<name|all> episodes=N setting=standard out=<dir> [num_workers=auto]``

``episodes`` is the number of successful demonstrations wanted per task. The experts run in the
real MuJoCo envs through a TorchRL collector (``Collector``, or ``MultiSyncCollector`` with one env
process per worker); finished trajectories are cut out of the collector's batches by their
``("collector", "traj_ids")``, failed ones are counted and dropped, successful ones are written
atomically by ``EpisodeWriter``. Rerunning the same command resumes: the episodes already stored
count, and each run of a task draws fresh env seeds, so nothing is duplicated or lost. A run's
seed round is past the one ``collect_state.json`` counts and past every round whose seeds a stored
episode records, so a lost state file (or a dataset from ``import_lerobot``) cannot replay earlier
episodes. The whole config is checked before anything is written: a bad value leaves no folder
behind to block the corrected rerun. The split and the train-split statistics are (re)written at
the end.
"""
from __future__ import annotations

import functools
import os
import time
import zlib
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig
from tqdm import tqdm

from retouch_rl.collectors.builders import shutdown_collector
from retouch_rl.data import EpisodeWriter, finalize_dataset
from retouch_rl.data import format as fmt
from retouch_rl.data.dataset import read_episode_json
from retouch_rl.envs.sensor import SensorConfig
from retouch_rl.envs.config import SimConfig
from retouch_rl.layout import builtin_layout
from retouch_rl.schema import VIEWS, Keys
from retouch_rl.training.runtime import check_float, check_int, setting_params

STATE_FILE = "collect_state.json"
MIN_EPISODES_PER_TASK = 2  # one to train on, one held out
STEP_KEYS = (Keys.TACTILE, Keys.PROPRIO, Keys.ACTION)


def resolve_tasks(task: str, setting: str) -> list[str]:
    """``all`` -> every implemented task offering ``setting``; else the one task, validated."""
    from retouch_rl.envs import SETTINGS, TASKS, registered_tasks

    if task == "all":
        tasks = [t for t in registered_tasks() if setting in SETTINGS[t]]
        if not tasks:
            raise ValueError(f"setting: no implemented task offers {setting!r}; implemented tasks: {list(registered_tasks())}")
        return tasks
    if task not in TASKS:
        raise ValueError(f"task: unknown task {task!r}; valid: 'all' or one of {list(TASKS)}")
    if task not in registered_tasks():
        raise ValueError(f"task: {task!r} is not implemented yet; implemented tasks: {list(registered_tasks())}")
    if setting not in SETTINGS[task]:
        raise ValueError(f"setting: {setting!r} is not a setting of {task}; valid: {list(SETTINGS[task])}")
    return [task]


def resolve_workers(num_workers) -> int:
    if num_workers in (None, "auto"):
        return max(1, min(2, (os.cpu_count() or 1)))
    if isinstance(num_workers, bool) or not isinstance(num_workers, int) or num_workers < 1:
        raise ValueError(f"num_workers: expected an integer >= 1 or 'auto', got {num_workers!r}")
    return num_workers


def check_config(cfg: DictConfig) -> list[str]:
    """Check every field before anything is written; return the tasks to collect."""
    from retouch_rl.envs.params import resolve
    from retouch_rl.envs.task import task_class, task_setting_params

    if not cfg.get("out"):
        raise ValueError("out: expected the dataset folder to write, e.g. out=data/xht_sim")
    out = Path(str(cfg.out))
    if out.exists() and not out.is_dir():
        raise ValueError(f"out: {out} is a file; expected a dataset folder (a new one, or one to resume)")
    if out.is_dir() and not (out / fmt.META_FILE).exists() and any(p.name != fmt.EPISODES_DIR for p in out.iterdir()):
        raise ValueError(f"out: {out} is a non-empty folder without {fmt.META_FILE}, not a dataset; choose a new folder or a dataset to resume")
    check_int(cfg, "episodes", 1)
    if cfg.episodes < MIN_EPISODES_PER_TASK:
        raise ValueError(f"episodes: expected >= {MIN_EPISODES_PER_TASK} per task, got {cfg.episodes}: the split "
                         "holds episodes of every task out for testing, and training refuses an empty test split")
    check_int(cfg, "image_size", 16)  # the renderer's minimum (SimConfig)
    check_int(cfg, "frames_per_batch", 1)
    check_int(cfg, "max_attempts_factor", 1)
    check_int(cfg, "seed", 0)  # SeedSequence entropy is non-negative
    resolve_workers(cfg.get("num_workers"))
    check_float(cfg, "test_fraction", 0.0, 1.0, high_open=True)
    if not isinstance(cfg.get("progress"), bool):
        raise ValueError(f"progress: expected true or false, got {cfg.get('progress')!r}")
    SimConfig().with_(image_size=int(cfg.image_size), sensor=SensorConfig.from_dict(cfg.sensor))
    tasks = resolve_tasks(str(cfg.task), str(cfg.setting))
    for t in tasks:  # an unknown or out-of-range setting parameter fails here, not in a worker
        resolve(task_class(t).param_spec(cfg.setting), task_setting_params(setting_params(cfg), t), f"setting_params of {t} ({cfg.setting})")
    return tasks


def next_round(cfg: DictConfig, task: str, stored: list[dict], state: dict | None, workers: int) -> int:
    """The seed round of this run: past the runs ``collect_state.json`` counts, past the newest run a
    stored episode records, and such that no env seed of the round is one a stored episode of
    ``task``/``setting`` already carries (an imported dataset records seeds but no runs)."""
    from retouch_rl.envs.task import task_id as task_index

    seedless = sum(1 for e in stored if e.get("seed") is None)
    if state is None and seedless:
        raise ValueError(f"{STATE_FILE}: no record of the {task}/{cfg.setting} runs, and {seedless} stored episodes of it "
                         "record no env seed, so the seeds already used cannot be told; collect into another out")
    used = {e["seed"] for e in stored if e.get("seed") is not None}
    runs = [e["extra"]["run"] for e in stored if isinstance(e.get("extra"), dict) and isinstance(e["extra"].get("run"), int)]
    rnd = max((state or {}).get("runs", 0), 1 + max(runs, default=-1))
    while any(round_seed(int(cfg.seed), task_index(task), cfg.setting, rnd, w) in used for w in range(workers)):
        rnd += 1
    return rnd


def round_seed(seed: int, task_id: int, setting: str, rnd: int, worker: int) -> int:
    """Env seed of one worker in one collection run: runs never replay each other's episodes."""
    ss = np.random.SeedSequence([seed, task_id, zlib.crc32(setting.encode()), rnd, worker])
    return int(ss.generate_state(1)[0] % (2**31))


def make_collector(env_fns: list, frames_per_batch: int):
    from torchrl.collectors import Collector, MultiSyncCollector

    from retouch_rl.envs import expert_policy

    if len(env_fns) == 1:
        return Collector(env_fns[0], expert_policy(), frames_per_batch=frames_per_batch, total_frames=-1,
                         auto_register_policy_transforms=False)
    return MultiSyncCollector(
        env_fns, expert_policy(), frames_per_batch=frames_per_batch * len(env_fns), total_frames=-1, num_threads=1,
        auto_register_policy_transforms=False,  # the expert copies a label: it needs no env transforms
    )


class TrajectoryCutter:
    """Accumulates collector batches per (worker, trajectory) and hands out finished episodes."""

    def __init__(self, views) -> None:
        self.views = list(views)
        self.open: dict[tuple[int, int], list] = {}

    def feed(self, batch):
        """``batch``: (T,) or (W, T) collector output. Yields (worker, steps, score, success, instruction)."""
        rows = batch.unsqueeze(0) if batch.ndim == 1 else batch
        for w in range(rows.shape[0]):
            row = rows[w]
            traj = row["collector", "traj_ids"]
            for tid in torch.unique_consecutive(traj).tolist():
                seg = row[traj == tid]
                self.open.setdefault((w, tid), []).append(self._steps(seg))
                last = seg[-1]
                if bool(last["next", "done"].reshape(-1)[0]):
                    parts = self.open.pop((w, tid))
                    steps = {k: torch.cat([p[k] for p in parts]) for k in parts[0]}
                    text = last.get(Keys.INSTRUCTION)
                    text = text if isinstance(text, str) else str(getattr(text, "data", text))
                    yield w, steps, float(last["next", Keys.SCORE]), bool(last["next", Keys.SUCCESS]), text

    def _steps(self, seg) -> dict[str, torch.Tensor]:
        out = {k: seg[k].clone() for k in STEP_KEYS}
        out["score"] = seg["next", Keys.SCORE].clone()
        for v in self.views:
            out[f"images/{v}"] = seg[Keys.IMAGES, v].clone()
        return out


def collect_task(cfg: DictConfig, writer: EpisodeWriter, task: str, state: dict, bar: tqdm) -> dict:
    from retouch_rl.envs import make_env
    from retouch_rl.envs.task import task_id as task_index, task_setting_params

    key = f"{task}/{cfg.setting}"
    params = task_setting_params(setting_params(cfg), task)
    stored = [e for e in _stored(writer) if e["task"] == task and e["setting"] == cfg.setting]
    mixed = [e for e in stored if e.get("extra", {}).get("setting_params", params) != params]
    if mixed:  # a resumed collection must not mix layouts (episodes written before this field pass)
        raise ValueError(f"setting_params: {writer.root} holds {key} episodes collected with "
                         f"{mixed[0]['extra']['setting_params']}, this run asks for {params}; use another out")
    have = len(stored)
    need = int(cfg.episodes) - have
    known = state.get(key)
    st = state.setdefault(key, {"runs": 0, "attempts": 0, "rejected": 0})
    if need <= 0:
        return st
    workers = resolve_workers(cfg.num_workers)
    rnd = next_round(cfg, task, stored, known, workers)
    st["runs"] = rnd + 1
    fmt.write_json_atomic(writer.root / STATE_FILE, state, seal=True)  # before any episode: a resumed run never reuses seeds
    seeds = [round_seed(int(cfg.seed), task_index(task), cfg.setting, rnd, w) for w in range(workers)]
    sensor = SensorConfig.from_dict(cfg.sensor)
    env_fns = [
        functools.partial(make_env, task, cfg.setting, render=True, image_size=int(cfg.image_size), seed=s,
                          expert_labels=True, sensor=sensor, setting_params=params)
        for s in seeds
    ]
    collector = make_collector(env_fns, int(cfg.frames_per_batch))
    cutter = TrajectoryCutter(VIEWS)
    max_attempts = int(cfg.max_attempts_factor) * need + 10  # per run, so a resumed run gets a fresh budget
    kept, attempts, scores, t0, steps = 0, 0, [], time.time(), 0
    try:
        for batch in collector:
            steps += batch.numel()
            for w, ep, score, success, text in cutter.feed(batch):
                st["attempts"] += 1
                attempts += 1
                scores.append(score)
                if success and kept < need:
                    writer.write(ep, task=task, success=True, score=score, setting=cfg.setting,
                                 instruction=text, seed=seeds[w],
                                 extra={"run": rnd, "worker": w, "setting_params": params})
                    kept += 1
                    bar.update(1)
                elif not success:
                    st["rejected"] += 1
                fmt.write_json_atomic(writer.root / STATE_FILE, state, seal=True)
            bar.set_postfix(task=task, rejected=st["rejected"], steps_per_s=f"{steps / (time.time() - t0):.0f}",
                            mean_score=f"{np.mean(scores):.2f}" if scores else "-")
            if kept >= need:
                break
            if attempts >= max_attempts:
                raise RuntimeError(
                    f"collect: {task}/{cfg.setting}: stopped after {attempts} expert attempts in this run "
                    f"({st['rejected']} failed in all runs); {have + kept} of {cfg.episodes} episodes stored. "
                    "Raise max_attempts_factor or fix the expert; rerunning resumes"
                )
    finally:
        shutdown_collector(collector)
    return {**st, "steps_per_s": steps / max(time.time() - t0, 1e-9)}  # the rate is not collection state


def _stored(writer: EpisodeWriter) -> list[dict]:
    return [read_episode_json(p) for p in sorted(writer.episodes_dir.glob("ep_*"))]


def main(cfg: DictConfig) -> None:
    from retouch_rl.envs import CONTROL_DT, TASKS

    torch.set_num_threads(1)
    tasks = check_config(cfg)  # nothing is written before the whole config passes
    out = Path(cfg.out)
    size = int(cfg.image_size)
    state_path = out / STATE_FILE
    state = fmt.read_json(state_path, "collection state") if state_path.exists() else {}
    writer = EpisodeWriter(out, tasks=TASKS, control_dt=CONTROL_DT, views=VIEWS, image_shape=(size, size, 3), layout=builtin_layout())
    total = len(tasks) * int(cfg.episodes)
    done = sum(min(sum(1 for e in _stored(writer) if e["task"] == t and e["setting"] == cfg.setting), int(cfg.episodes)) for t in tasks)
    summary, failures = {}, []
    with tqdm(total=total, initial=done, desc="episodes", unit="ep", disable=not cfg.progress) as bar:
        for t in tasks:
            try:
                summary[t] = collect_task(cfg, writer, t, state, bar)
            except RuntimeError as e:  # one weak expert must not cost the other tasks their demos
                failures.append(str(e))
                summary[t] = state.get(f"{t}/{cfg.setting}", {"attempts": 0, "rejected": 0})
    if not any(writer.episodes_dir.glob("ep_*")):
        raise RuntimeError("collect: no successful episode was stored; " + " | ".join(failures))
    ds = finalize_dataset(out, test_fraction=float(cfg.test_fraction), seed=int(cfg.seed))
    print(f"dataset {out}: {len(ds)} episodes, {ds.num_steps} steps, {ds.bytes_on_disk() / max(ds.num_steps, 1):.0f} bytes/step")
    for t, st in summary.items():
        rate = f", {st['steps_per_s']:.0f} expert steps/s" if "steps_per_s" in st else ""
        print(f"  {t:18s} attempts {st['attempts']}, rejected {st['rejected']}{rate}")
    print(f"  split {ds.split_id}: {len(ds.split.train)} train / {len(ds.split.test)} test")
    if failures:
        raise RuntimeError("collect: incomplete tasks (rerun to resume): " + " | ".join(failures))
