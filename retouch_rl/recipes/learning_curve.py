"""Learning curves: score training runs' snapshots by the rubric against their training minutes.

``retouch-rl learning-curve runs=[runs/train/<a>,runs/train/<b>] rollouts=10 image_size=64``

Each run must have been trained with ``snapshot_every`` (``train`` keeps the deployable policy in
``snapshots/`` with the run's wall-clock minutes at that step). Every snapshot is rolled out on
the run's tasks (its ``tasks``, else every task of its dataset) under ``schedule``, in a pool of
``workers`` processes, one torch thread each. Writes to the run folder:

- ``curve.json``: one row per (run, step, task): minutes, mean score, rollouts;
- ``curve.md``: the table (tasks as columns, and their mean for a multi-task run);
- ``learning_curve.png``: mean score against training minutes, one line per (run, task), and a
  run's mean over its tasks in bold.

Scores repeat by seed: the latency is simulated and rollout i is seeded ``seed + i``.
"""
from __future__ import annotations

import json
import multiprocessing
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from retouch_rl.atomic import write_text_atomic
from retouch_rl.collectors.evaluation import EvalPlan, evaluate_checkpoint
from retouch_rl.training.plots import plot_learning_curve
from retouch_rl.training.runtime import resolve_run_dir, setting_params
from retouch_rl.training.snapshots import read_index, snapshot_dir


def run_tasks(run: Path) -> list[str]:
    """The tasks a train run learned: its ``tasks``, else those of its dataset (the built-in ones
    in ``TASKS`` order, then the others in the dataset's order)."""
    from retouch_rl.data.dataset import DemoDataset
    from retouch_rl.envs.task import TASKS, load_task_modules

    config = run / "config.yaml"
    if not config.is_file():
        raise ValueError(f"runs: {run} has no config.yaml; expected a `retouch-rl train` run folder")
    cfg = OmegaConf.load(config)
    load_task_modules(cfg.get("task_modules"), f"{config}: task_modules")  # the run's own tasks, to roll out
    if cfg.get("tasks"):
        return list(cfg.tasks)
    meta = DemoDataset(cfg.data.dir).meta
    present = [t for t in meta.tasks if t in set(meta.episode_tasks)]
    return [t for t in TASKS if t in present] + [t for t in present if t not in TASKS]  # the paper's order first


def curve_jobs(cfg: DictConfig) -> list[dict]:
    """One job per (run, snapshot): what to roll out, and where its scores go."""
    given = OmegaConf.to_object(cfg.runs) if OmegaConf.is_list(cfg.runs) else [cfg.runs]
    if not given or any(r is None for r in given):
        raise ValueError("runs: expected one or more train run folders, e.g. runs=[runs/train/<run>]")
    runs = [Path(r) for r in given]
    labels = list(cfg.labels) if cfg.get("labels") else [r.name for r in runs]
    if len(labels) != len(runs):
        raise ValueError(f"labels: expected one per run ({len(runs)}), got {len(labels)}")
    jobs = []
    for run, label in zip(runs, labels):
        snapshots = read_index(run)
        if not snapshots:
            raise ValueError(f"runs: {run} kept no snapshots ({snapshot_dir(run)}); train it with snapshot_every=N")
        tasks = run_tasks(run)
        for snap in snapshots:
            jobs.append({"label": label, "tasks": tasks, "step": snap["step"], "minutes": snap["minutes"],
                         "checkpoint": str(snapshot_dir(run) / snap["path"])})
    return jobs


def score_job(job: dict, cfg: dict, out: str, bar: int) -> list[dict]:
    """Roll one snapshot out on its tasks (in a pool worker); one row per task."""
    plan = EvalPlan(plan={"standard": job["tasks"]}, rollouts=cfg["rollouts"], seed=cfg["seed"],
                    image_size=cfg["image_size"], videos=0, max_steps=cfg["max_steps"],
                    out_dir=Path(out) / job["label"] / f"step_{job['step']:06d}", setting_params=cfg["setting_params"])
    table = evaluate_checkpoint(job["checkpoint"], cfg["schedule"], plan, cfg["latency"], cfg["seed"],
                                f"{job['label']}@{job['step']}", bar)
    return [{"label": job["label"], "step": job["step"], "minutes": job["minutes"], "task": task,
             "score": score, "rollouts": cfg["rollouts"]} for task, score in table.means()["standard"].items()]


def markdown(rows: list[dict]) -> str:
    """Per run: steps as rows, tasks as columns (mean score in %), minutes, and the tasks' mean."""
    out = []
    for label in dict.fromkeys(r["label"] for r in rows):
        mine = [r for r in rows if r["label"] == label]
        tasks = list(dict.fromkeys(r["task"] for r in mine))
        head = ["step", "minutes", *tasks, *(["mean"] if len(tasks) > 1 else [])]
        out += [f"**{label}** ({mine[0]['rollouts']} rollouts per task and step)", "",
                "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for step in sorted({r["step"] for r in mine}):
            at = {r["task"]: r for r in mine if r["step"] == step}
            scores = [at[t]["score"] for t in tasks]
            cells = [str(step), f"{at[tasks[0]]['minutes']:.1f}", *(f"{100 * s:.0f}" for s in scores)]
            if len(tasks) > 1:
                cells.append(f"{100 * sum(scores) / len(scores):.0f}")
            out.append("| " + " | ".join(cells) + " |")
        out.append("")
    return "\n".join(out)


def main(cfg: DictConfig) -> Path:
    jobs = curve_jobs(cfg)
    out = resolve_run_dir(cfg, "learning_curve")
    shared = {"rollouts": int(cfg.rollouts), "seed": int(cfg.seed), "image_size": int(cfg.image_size),
              "max_steps": cfg.max_steps, "schedule": str(cfg.schedule), "latency": str(cfg.latency),
              "setting_params": setting_params(cfg)}
    if shared["rollouts"] < 1:
        raise ValueError(f"rollouts: expected >= 1, got {shared['rollouts']}")
    out.mkdir(parents=True, exist_ok=True)
    workers = max(1, min(int(cfg.workers), len(jobs)))
    print(f"learning-curve: {len(jobs)} snapshots, {shared['rollouts']} rollouts per task, {workers} processes")
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = [pool.submit(score_job, job, shared, str(out), i % workers) for i, job in enumerate(jobs)]
        rows = [row for f in futures for row in f.result()]
    write_text_atomic(out / "curve.json", json.dumps(rows, indent=2))
    table = markdown(rows)
    write_text_atomic(out / "curve.md", table)
    plot_learning_curve(rows, out / "learning_curve.png")
    print("\n" + table)
    return out
