"""Rubric evaluation [SPEC 7]: roll a policy out per task and setting, score, tabulate.

Each rollout is one episode from a seeded reset, ended by the env (success, protective stop,
leaving the workspace, or the task's timeout); its score is the rubric credit earned by the last
step. The table follows the paper's layout: one row per setting, tasks as columns, mean score in
percent, and the macro average over the row's tasks.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Callable, Sequence

from tensordict import TensorDictBase
from torchrl.envs import EnvBase

from retouch_rl.atomic import write_text_atomic
from retouch_rl.schema import Keys

# Rollout timeouts in seconds [SPEC 7]; the env truncates by itself, this bounds the loop.
TIMEOUT_S = {"CabinetRetrieval": 120.0, "LiquidTransfer": 120.0}
DEFAULT_TIMEOUT_S = 60.0


def resolve_tasks(tasks: str | Sequence[str], valid: Sequence[str]) -> list[str]:
    """``"all"``, a comma-separated string or a list -> task names, checked against ``valid``."""
    names = list(valid) if tasks == "all" else (tasks.split(",") if isinstance(tasks, str) else list(tasks))
    names = [n.strip() for n in names if n.strip()]
    bad = [n for n in names if n not in valid]
    if bad or not names:
        raise ValueError(f"tasks: unknown task(s) {bad or names}; valid: all, {', '.join(valid)}")
    return names


def resolve_settings(
    settings: str | Sequence[str], tasks: Sequence[str], valid: dict[str, Sequence[str]]
) -> dict[str, list[str]]:
    """``{setting: [tasks that have it]}``; a setting no chosen task has is an error listing the valid ones."""
    names = settings.split(",") if isinstance(settings, str) else list(settings)
    plan = {}
    for s in (n.strip() for n in names if n.strip()):
        have = [t for t in tasks if s in valid[t]]
        if not have:
            options = sorted({x for t in tasks for x in valid[t]})
            raise ValueError(
                f"settings: {s!r} is not a setting of {', '.join(tasks)}; valid: {', '.join(options)}"
            )
        plan[s] = have
    if not plan:
        raise ValueError("settings: expected at least one setting, e.g. standard")
    return plan


def max_rollout_steps(task: str, control_dt: float) -> int:
    """Control steps in the task's timeout, plus one for the terminal step."""
    return int(round(TIMEOUT_S.get(task, DEFAULT_TIMEOUT_S) / control_dt)) + 1


def rollout_score(rollout: TensorDictBase) -> float:
    """The rubric credit earned by the end of a (T,) rollout."""
    return float(rollout["next", Keys.SCORE][-1])


def run_rollouts(
    env: EnvBase,
    policy: Callable,
    *,
    rollouts: int,
    seed: int,
    max_steps: int,
    keep: int = 0,
    before_rollout: Callable[[int], None] | None = None,
    desc: str | None = None,
    bar_position: int = 0,
) -> tuple[list[float], list[TensorDictBase]]:
    """Run ``rollouts`` seeded episodes (seed + i); return their scores and the first ``keep`` rollouts.

    ``desc`` shows a progress bar with that label, on line ``bar_position`` (for concurrent bars).
    """
    from tqdm import tqdm

    scores, kept = [], []
    for i in tqdm(range(rollouts), desc=desc, disable=desc is None, unit="rollout", position=bar_position):
        env.set_seed(seed + i)
        if before_rollout is not None:
            before_rollout(seed + i)
        td = env.rollout(max_steps, policy, break_when_any_done=True)
        scores.append(rollout_score(td))
        if i < keep:
            kept.append(td)
    return scores, kept


@dataclass
class ScoreTable:
    """Per-rollout scores by setting and task, and their paper-style table."""

    label: str
    scores: dict[str, dict[str, list[float]]] = field(default_factory=dict)

    def add(self, setting: str, task: str, values: list[float]) -> None:
        self.scores.setdefault(setting, {})[task] = list(values)

    def means(self) -> dict[str, dict[str, float]]:
        return {s: {t: sum(v) / len(v) for t, v in row.items()} for s, row in self.scores.items()}

    def macro(self, setting: str) -> float:
        row = self.means()[setting]
        return sum(row.values()) / len(row)

    def markdown(self) -> str:
        """Tasks as columns, mean score in %, macro average; '-' where a task lacks the setting."""
        tasks = list(dict.fromkeys(t for row in self.scores.values() for t in row))
        head = ["policy", "setting", *tasks, "Avg"]
        lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for setting, row in self.means().items():
            cells = [f"{100 * row[t]:.1f}" if t in row else "-" for t in tasks]
            lines.append("| " + " | ".join([self.label, setting, *cells, f"{100 * self.macro(setting):.1f}"]) + " |")
        return "\n".join(lines)

    def save(self, out_dir: str | Path, name: str = "scores") -> tuple[Path, Path]:
        """Write ``<name>.md`` (the table) and ``<name>.json`` (every rollout's score), atomically."""
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        payload = {"label": self.label, "scores": self.scores, "mean": self.means(),
                   "macro": {s: self.macro(s) for s in self.scores}}
        paths = []
        for suffix, text in ((".md", self.markdown() + "\n"), (".json", json.dumps(payload, indent=2))):
            paths.append(write_text_atomic(out_dir / f"{name}{suffix}", text))
        return paths[0], paths[1]



@dataclass
class EvalPlan:
    """What to roll out: ``{setting: [tasks]}``, how many seeded rollouts, videos and sizes."""

    plan: dict[str, list[str]]
    rollouts: int = 20
    seed: int = 0
    image_size: int = 96
    videos: int = 2  # per (setting, task), the first rollouts
    max_steps: int | None = None  # None: the task's timeout
    out_dir: str | Path = "eval"
    env_kwargs: dict = field(default_factory=dict)  # SimConfig fields for make_env (e.g. sensor=...)
    setting_params: dict | None = None  # overrides of the settings' parameters, for every task or keyed by task


def evaluate(
    make_policy: Callable[[], Callable],
    plan: EvalPlan,
    *,
    label: str,
    expert: bool = False,
    needs_images: bool = True,
    progress: Callable[[str], None] | None = None,
    bar_position: int = 0,
) -> ScoreTable:
    """Roll ``make_policy()`` out on every (setting, task) of ``plan``; save the table and videos.

    A policy with ``make_tensordict_primer()`` (the multi-rate policy) gets its primer appended to
    each env and its noise stream restarted from the rollout's seed, so runs repeat exactly.
    ``expert=True`` builds the envs with ``expert_labels`` for ``retouch_rl.envs.expert_policy()``.
    """
    from torchrl.envs import TransformedEnv

    from retouch_rl.collectors.rollout_video import write_rollout_video
    from retouch_rl.envs import CONTROL_DT, make_env
    from retouch_rl.envs.task import task_setting_params

    if plan.rollouts < 1:
        raise ValueError(f"rollouts: expected >= 1, got {plan.rollouts}")
    table, out_dir = ScoreTable(label), Path(plan.out_dir)
    render = needs_images or plan.videos > 0
    for setting, tasks in plan.plan.items():
        for task in tasks:
            policy = make_policy()
            env = make_env(task, setting, render=render, image_size=plan.image_size, seed=plan.seed,
                           expert_labels=expert, setting_params=task_setting_params(plan.setting_params, task),
                           **plan.env_kwargs)
            reset_rng = getattr(policy, "reset_rng", None)
            if callable(getattr(policy, "make_tensordict_primer", None)):
                env = TransformedEnv(env, policy.make_tensordict_primer())
            dt = float(getattr(env, "control_dt", CONTROL_DT))
            steps = plan.max_steps or max_rollout_steps(task, dt)
            scores, kept = run_rollouts(env, policy, rollouts=plan.rollouts, seed=plan.seed, max_steps=steps,
                                        keep=plan.videos if render else 0, before_rollout=reset_rng,
                                        desc=f"{label} {task}/{setting}" if progress is not None else None,
                                        bar_position=bar_position)
            env.close()
            table.add(setting, task, scores)
            for i, td in enumerate(kept):
                write_rollout_video(td, out_dir / "videos" / f"{label}_{setting}_{task}_{i}.mp4", dt)
            if progress is not None:
                progress(f"{task}/{setting}: mean score {sum(scores) / len(scores):.3f} over {len(scores)} rollouts")
    table.save(out_dir)
    return table


def evaluate_checkpoint(checkpoint: str, schedule: str, plan: EvalPlan, latency: str, seed: int, label: str,
                        bar: int = 0) -> ScoreTable:
    """Score a trained policy (``load_policy``'s ``checkpoint``) under ``schedule`` with the
    ``latency`` preset, on one torch thread: a worker of a process pool, one per core."""
    import torch

    from retouch_rl.collectors.latency import LatencyConfig
    from retouch_rl.collectors.multirate_policy import MultiRatePolicy
    from retouch_rl.collectors.policy_loading import load_policy

    torch.set_num_threads(1)
    model = load_policy(checkpoint)
    make = partial(MultiRatePolicy, model, schedule, latency=LatencyConfig.preset(latency), seed=seed)
    return evaluate(make, plan, label=label, progress=print, bar_position=bar)
