"""Run a policy on a robot in real time (50 Hz) and log its latencies and deadline misses per chunk.

``retouch-rl run-robot robot=sim checkpoint=<export|checkpoint|run> task=ButtonPress seconds=60``
drives the simulated hand (the MuJoCo env stepped on its own 50 Hz clock) with a local policy;
``server=ws://host:port`` instead of ``checkpoint=`` uses a ``retouch-rl serve`` policy. The run
folder gets ``latency.jsonl`` (one line per chunk), ``summary.json`` / ``summary.md`` (deadline
misses, p50 / p99 full-pass and refinement latency, command jitter, episode scores) and the
config. With ``latency.mode=fixed`` and ``lockstep=true`` the commands equal the sim-time
collector's for the same seed.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from retouch_rl.atomic import write_text_atomic
from retouch_rl.collectors.latency import LATENCY_MODES, LATENCY_PRESETS, LatencyConfig
from retouch_rl.collectors.schedules import check_runtime, make_schedule
from retouch_rl.training.runtime import (
    check_choice,
    check_float,
    check_int,
    resolve_run_dir,
    save_config,
    set_threads,
    setting_params,
)

ROBOTS = ("sim",)


def latency_config(node: DictConfig) -> LatencyConfig:
    """``latency.mode`` with the budgets of ``latency.preset`` (or ``full_ms`` / ``refine_ms``)."""
    if node.mode not in LATENCY_MODES:
        raise ValueError(f"latency.mode: expected one of {', '.join(LATENCY_MODES)}, got {node.mode!r}")
    if node.preset is not None and node.preset not in LATENCY_PRESETS:
        raise ValueError(f"latency.preset: expected one of {', '.join(LATENCY_PRESETS)} or null, got {node.preset!r}")
    full_ms, refine_ms = LATENCY_PRESETS[node.preset] if node.preset else (node.full_ms, node.refine_ms)
    for name, value in (("full_ms", full_ms), ("refine_ms", refine_ms)):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
            raise ValueError(f"latency.{name}: expected a finite number of ms >= 0, got {value!r}")
    return LatencyConfig(str(node.mode), float(full_ms), float(refine_ms))


def check_config(cfg: DictConfig) -> None:
    """Every field, before anything loads or is written (one-line errors naming the field)."""
    from retouch_rl.envs import SETTINGS, registered_tasks

    check_choice(cfg, "robot", ROBOTS)
    if bool(cfg.checkpoint) == bool(cfg.server):
        raise ValueError("checkpoint: give exactly one of checkpoint=<export folder> (a local policy) "
                         "or server=ws://host:port (retouch-rl serve)")
    if cfg.server and not str(cfg.server).startswith(("ws://", "wss://")):
        raise ValueError(f"server: expected a ws://host:port url, got {cfg.server!r}")
    if cfg.task not in registered_tasks():
        raise ValueError(f"task: unknown task {cfg.task!r}; valid: {', '.join(registered_tasks())}")
    if cfg.setting not in SETTINGS.get(cfg.task, ("standard",)):
        raise ValueError(f"setting: {cfg.setting!r} is not a setting of {cfg.task}; valid: "
                         f"{', '.join(SETTINGS[cfg.task])}")
    check_float(cfg, "seconds", 0.0, low_open=True)
    check_float(cfg, "connect_timeout", 0.0, low_open=True)
    check_runtime(make_schedule(str(cfg.schedule), list(cfg.offsets) if cfg.offsets is not None else None))
    latency_config(cfg.latency)
    for key in ("lockstep", "warmup"):
        check_choice(cfg, key, (True, False))
    check_int(cfg, "image_size", 16, optional=True)
    check_int(cfg, "seed", 0)
    check_int(cfg, "num_threads", 1, optional=True)


def load(cfg: DictConfig):
    """The policy (local, or a client of the server) and the task list and image size it expects."""
    if cfg.server:
        from retouch_rl.runtime.client import PolicyClient

        client = PolicyClient(str(cfg.server), timeout=float(cfg.connect_timeout))
        return client, tuple(client.metadata["task_names"]), int(client.metadata["image_size"])
    from retouch_rl.collectors.policy_loading import load_policy

    policy = load_policy(cfg.checkpoint)
    return policy, policy.cfg.task_names, policy.cfg.image_size


def make_robot(cfg: DictConfig, task_names: tuple, image_size: int):
    from retouch_rl.runtime.robot import SimRobot

    if cfg.task not in task_names:
        raise ValueError(f"task: the policy was not trained on {cfg.task!r}; its tasks: {list(task_names)}")
    return SimRobot(str(cfg.task), str(cfg.setting), image_size=int(cfg.image_size or image_size), seed=int(cfg.seed),
                    realtime=not cfg.lockstep, task_names=task_names, setting_params=setting_params(cfg))


def main(cfg: DictConfig) -> Path:
    from retouch_rl.runtime.executor import RealtimeExecutor, RuntimeConfig
    from retouch_rl.runtime.latency_log import ChunkLog, summary_table

    check_config(cfg)
    set_threads(cfg.num_threads)
    policy, task_names, image_size = load(cfg)
    run_dir = resolve_run_dir(cfg, "run_robot")
    robot = make_robot(cfg, task_names, image_size)
    runtime = RuntimeConfig(schedule=str(cfg.schedule), offsets=tuple(cfg.offsets) if cfg.offsets is not None else None,
                            latency=latency_config(cfg.latency), seed=int(cfg.seed), warmup=bool(cfg.warmup))
    try:
        executor = RealtimeExecutor(policy, robot, runtime)  # checks the schedule against the variant
        run_dir.mkdir(parents=True, exist_ok=True)
        save_config(cfg, run_dir)
        executor.log = ChunkLog(run_dir / "latency.jsonl")
        summary = executor.run(max(1, round(float(cfg.seconds) / robot.control_dt)))
    finally:
        robot.close()
        if hasattr(policy, "close"):
            policy.close()
    summary.update({"episode_scores": robot.scores, "terminations": robot.terminations, "robot_steps": robot.steps,
                    "stale_robot_ticks": robot.stale_ticks, "schedule": str(cfg.schedule),
                    "latency": OmegaConf.to_container(cfg.latency), "lockstep": bool(cfg.lockstep)})
    write_text_atomic(run_dir / "summary.json", json.dumps(summary, indent=2))
    table = summary_table(summary)
    write_text_atomic(run_dir / "summary.md", table + "\n")
    print(table)
    return run_dir
