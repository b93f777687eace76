"""Collect scripted-expert demonstrations into a dataset folder (keeps successful episodes only).

``retouch-rl collect task=<name|all> episodes=N setting=standard out_dir=<dir> [collector=auto workers=auto]``

``episodes`` is the number of successful demonstrations wanted per task. The experts run in the
real MuJoCo envs through ``retouch_rl.collectors.builders.make_collector`` (``collector=auto``:
``Collector`` for one worker, ``MultiSyncCollector`` with one env process per worker otherwise; or
any kind the builder has); finished trajectories are cut out of the collector's batches by their
worker and ``("collector", "traj_ids")``, failed ones are counted and dropped, successful ones are written
atomically by ``EpisodeWriter``. Rerunning the same command resumes: the episodes already stored
count, and each run of a task draws fresh env seeds, so nothing is duplicated or lost. A run's
seed round is past the one ``collect_state.json`` counts and past every round whose seeds a stored
episode records, so a lost state file (or a dataset from ``import_lerobot``) cannot replay earlier
episodes. The whole config is checked before anything is written: a bad value leaves no folder
behind to block the corrected rerun. The split and the train-split statistics are (re)written at
the end.
"""
from __future__ import annotations

import time
import zlib
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig
from tqdm import tqdm

from retouch_rl.collectors.builders import (
    FINITE_KINDS,
    CollectorConfig,
    EnvConfig,
    make_collector,
    resolve_collector,
    segments,
)
from retouch_rl.data import EpisodeWriter, finalize_dataset
from retouch_rl.data import format as fmt
from retouch_rl.data.dataset import read_episode_json
from retouch_rl.envs.config import SimConfig
from retouch_rl.envs.sensor import SensorConfig
from retouch_rl.layout import builtin_layout
from retouch_rl.schema import VIEWS, Keys
from retouch_rl.training.runtime import check_float, check_int, resolve_run_dir, setting_params

STATE_FILE = "collect_state.json"
MIN_EPISODES_PER_TASK = 2  # one to train on, one held out
STEP_KEYS = (Keys.TACTILE, Keys.PROPRIO, Keys.ACTION)


def resolve_tasks(task: str, setting: str) -> list[str]:
    """``all`` -> every registered task offering ``setting`` (a task of your own once its
    ``task_modules`` are loaded); else the one task, validated."""
    from retouch_rl.envs import SETTINGS, registered_tasks

    if task == "all":
        tasks = [t for t in registered_tasks() if setting in SETTINGS[t]]
        if not tasks:
            raise ValueError(f"setting: no implemented task offers {setting!r}; implemented tasks: {list(registered_tasks())}")
        return tasks
    if task not in registered_tasks():
        raise ValueError(f"task: unknown task {task!r}; valid: 'all' or one of {list(registered_tasks())} "
                         "(a task of your own: task_modules=[my_task.py])")
    if setting not in SETTINGS[task]:
        raise ValueError(f"setting: {setting!r} is not a setting of {task}; valid: {list(SETTINGS[task])}")
    return [task]


def dataset_tasks(out: Path, tasks: list[str]) -> list[str]:
    """The dataset's task list (its task ids): the stored one, or ``TASKS``, with the tasks of your
    own that this run collects appended, so existing ids never change."""
    from retouch_rl.envs import TASKS

    meta = out / fmt.META_FILE
    known = list(fmt.read_json(meta, "dataset metadata")["tasks"]) if meta.exists() else list(TASKS)
    return known + [t for t in tasks if t not in known]


def collector_choice(cfg: DictConfig) -> tuple[str, int]:
    """``collector`` and ``workers`` -> (kind, workers)."""
    return resolve_collector(str(cfg.get("collector", "auto")), cfg.get("workers", "auto"))


def dataset_folder(cfg: DictConfig) -> Path:
    """``out_dir``, else ``demos/`` in the run folder (the run folder itself holds Hydra's ``.hydra/``)."""
    return Path(str(cfg.out_dir)) if cfg.get("out_dir") else resolve_run_dir(cfg, "collect") / "demos"


def check_config(cfg: DictConfig) -> list[str]:
    """Check every field before anything is written; return the tasks to collect."""
    from retouch_rl.envs.params import resolve
    from retouch_rl.envs.task import task_class, task_setting_params

    out = dataset_folder(cfg)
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
    collector_choice(cfg)
    check_float(cfg, "test_fraction", 0.0, 1.0, high_open=True)
    if not isinstance(cfg.get("progress"), bool):
        raise ValueError(f"progress: expected true or false, got {cfg.get('progress')!r}")
    SimConfig().with_(image_size=int(cfg.image_size), sensor=SensorConfig.from_dict(cfg.sensor))
    from retouch_rl.envs.task import load_task_modules

    load_task_modules(cfg.get("task_modules"))  # before the task name is checked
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


def expert_collector(cfg: DictConfig, task: str, params: dict | None, seeds: list[int], max_attempts: int):
    """The collector ``collector``/``workers`` of ``cfg`` playing the scripted expert, worker w's env
    seeded ``seeds[w]``; ``frames_per_batch`` is per worker.

    The distributed and Ray collectors need a frame budget: every attempt of the run, plus one
    unfinished episode per worker, at the task's longest episode (its timeout).
    """
    from retouch_rl.envs import CONTROL_DT, expert_policy
    from retouch_rl.envs.task import task_class

    kind, workers = collector_choice(cfg)
    per_worker = int(cfg.frames_per_batch)
    frames = per_worker if kind == "multi_async" else per_worker * workers
    longest = int(round(task_class(task).timeout_s / CONTROL_DT)) + 1
    total = -1 if kind not in FINITE_KINDS else -(-(max_attempts + workers) * longest // frames) * frames
    env_cfg = EnvConfig(task=task, setting=str(cfg.setting), render=True, image_size=int(cfg.image_size),
                        expert_labels=True,
                        kwargs={"sensor": SensorConfig.from_dict(cfg.sensor), "setting_params": params})
    return make_collector(CollectorConfig(kind=kind, num_workers=workers, frames_per_batch=frames, total_frames=total,
                                          worker_seeds=tuple(seeds)), env_cfg, expert_policy())


class TrajectoryCutter:
    """Accumulates collector batches per (worker, trajectory) and hands out finished episodes."""

    def __init__(self, views) -> None:
        self.views = list(views)
        self.open: dict[tuple[int, int], list] = {}

    def feed(self, batch):
        """``batch``: any collector's output (``segments``). Yields (worker, steps, score, success, instruction)."""
        for w, tid, seg in segments(batch):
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
    from retouch_rl.envs.task import task_id as task_index
    from retouch_rl.envs.task import task_setting_params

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
    workers = collector_choice(cfg)[1]
    rnd = next_round(cfg, task, stored, known, workers)
    st["runs"] = rnd + 1
    fmt.write_json_atomic(writer.root / STATE_FILE, state, seal=True)  # before any episode: a resumed run never reuses seeds
    seeds = [round_seed(int(cfg.seed), task_index(task), cfg.setting, rnd, w) for w in range(workers)]
    max_attempts = int(cfg.max_attempts_factor) * need + 10  # per run, so a resumed run gets a fresh budget
    collector = expert_collector(cfg, task, params, seeds, max_attempts)
    cutter = TrajectoryCutter(VIEWS)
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
        else:  # a finite collector ran out of frames (its budget outlasts max_attempts, so this is a bug)
            raise RuntimeError(f"collect: {task}/{cfg.setting}: the collector stopped after {steps} steps with "
                               f"{have + kept} of {cfg.episodes} episodes stored; rerunning resumes")
    finally:
        collector.shutdown()
    return {**st, "steps_per_s": steps / max(time.time() - t0, 1e-9)}  # the rate is not collection state


def _stored(writer: EpisodeWriter) -> list[dict]:
    return [read_episode_json(p) for p in sorted(writer.episodes_dir.glob("ep_*"))]


def main(cfg: DictConfig) -> Path:
    from retouch_rl.envs import CONTROL_DT

    torch.set_num_threads(1)
    tasks = check_config(cfg)  # nothing is written before the whole config passes
    out = dataset_folder(cfg)
    size = int(cfg.image_size)
    state_path = out / STATE_FILE
    state = fmt.read_json(state_path, "collection state") if state_path.exists() else {}
    writer = EpisodeWriter(out, tasks=dataset_tasks(out, tasks), control_dt=CONTROL_DT, views=VIEWS, image_shape=(size, size, 3), layout=builtin_layout())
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
    return out
