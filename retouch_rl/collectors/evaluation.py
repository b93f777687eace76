"""Rubric evaluation [SPEC 7]: roll a policy out per task and setting, score, tabulate.

Each rollout is one episode from a seeded reset, ended by the env (success, protective stop,
leaving the workspace, or the task's timeout); its score is the rubric credit earned by the last
step. The table follows the paper's layout: one row per setting, tasks as columns, mean score in
percent, and the macro average over the row's tasks.

The rollouts of a task and setting run in one of two ways (``EvalPlan.collector``):

- ``single`` (default): ``env.rollout`` in this process, rollout ``i`` from an env reset with seed
  ``seed + i`` and the policy's noise restarted from ``seed + i`` (``run_rollouts``);
- any other TorchRL collector kind, on ``workers`` envs (``collector_rollouts``): worker ``w``'s
  env is seeded ``seed + w`` once and plays its episodes back to back, each reset drawing the next
  episode from that env's stream, with the policy's noise stream started from ``seed`` in every
  worker. Worker ``w`` contributes its first ``rollouts // workers`` episodes (one more for the
  first ``rollouts % workers`` workers), numbered worker-major, so the scores are a function of
  ``(seed, workers)`` and not of which worker's batch arrives first.

Every rollout also yields its contact metrics (``contact_metrics.rollout_metrics``: grip force,
slip events, reaction latency, jerk at chunk seams), from the privileged contact state the envs
emit (``make_env(contact_state=True)``); the collector path keeps only those few keys of each
episode (``METRIC_KEYS``), never its images. ``evaluate`` saves them as ``metrics.md``/``.json``
beside ``scores.md``/``.json`` and returns them as ``ScoreTable.metrics``.
"""
from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase

from retouch_rl.atomic import write_text_atomic
from retouch_rl.collectors.builders import FINITE_KINDS, CollectorConfig, EnvConfig, make_collector, segments
from retouch_rl.collectors.confidence import bootstrap_ci
from retouch_rl.collectors.contact_metrics import METRIC_KEYS, MetricTable, metric_line, rollout_metrics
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
    on_rollout: Callable[[int, TensorDictBase], None] | None = None,
) -> tuple[list[float], list[TensorDictBase]]:
    """Run ``rollouts`` seeded episodes (seed + i); return their scores and the first ``keep`` rollouts.

    ``desc`` shows a progress bar with that label, on line ``bar_position`` (for concurrent bars).
    ``on_rollout(i, rollout)`` sees every rollout as it ends (the contact metrics).
    """
    from tqdm import tqdm

    scores, kept = [], []
    for i in tqdm(range(rollouts), desc=desc, disable=desc is None, unit="rollout", position=bar_position):
        env.set_seed(seed + i)
        if before_rollout is not None:
            before_rollout(seed + i)
        td = env.rollout(max_steps, policy, break_when_any_done=True)
        scores.append(rollout_score(td))
        if on_rollout is not None:
            on_rollout(i, td)
        if i < keep:
            kept.append(td)
    return scores, kept


def worker_quotas(rollouts: int, workers: int) -> list[int]:
    """Episodes each worker contributes: an even share, the first ``rollouts % workers`` one more."""
    return [rollouts // workers + (w < rollouts % workers) for w in range(workers)]


def collector_rollouts(
    policy: Callable,
    env_cfg: EnvConfig,
    *,
    kind: str,
    workers: int,
    rollouts: int,
    seed: int,
    max_steps: int,
    keep: int = 0,
    batch_steps: int = 200,
    on_rollout: Callable[[int, TensorDictBase], None] | None = None,
) -> tuple[list[float], list[TensorDictBase]]:
    """``rollouts`` episodes of at most ``max_steps`` on ``workers`` envs through the collector ``kind``.

    Returns the scores in rollout order (worker-major: worker 0's episodes first) and the first
    ``keep`` rollouts. Episodes past a worker's quota, and the unfinished ones at the end, are
    dropped. ``batch_steps`` is the steps each worker runs per batch. ``on_rollout(i, episode)``
    sees every counted episode as it ends, holding only ``METRIC_KEYS`` (memory stays flat).
    """
    quotas = worker_quotas(rollouts, workers)
    first = [sum(quotas[:w]) for w in range(workers)]
    per_worker = min(batch_steps, max_steps)
    frames = per_worker if kind == "multi_async" else per_worker * workers
    # The synchronous distributed and Ray collectors need an end: enough batches for the longest quota.
    total = -1 if kind not in FINITE_KINDS else math.ceil(max(quotas) * max_steps / per_worker) * frames
    cfg = CollectorConfig(kind=kind, num_workers=workers, frames_per_batch=frames, total_frames=total, seed=seed,
                          max_frames_per_traj=max_steps)
    scores: list[float | None] = [None] * rollouts
    finished, parts, kept, small = [0] * workers, {}, {}, {}
    collector = make_collector(cfg, env_cfg, policy)
    try:
        for batch in collector:
            for w, traj, seg in segments(batch):
                if finished[w] >= quotas[w]:
                    continue
                i = first[w] + finished[w]
                if i < keep:
                    parts.setdefault((w, traj), []).append(seg.clone())
                if on_rollout is not None:
                    small.setdefault((w, traj), []).append(seg.select(*METRIC_KEYS, strict=False).clone())
                if bool(seg["next", "done"][-1].all()):
                    scores[i] = rollout_score(seg)
                    finished[w] += 1
                    if i < keep:
                        kept[i] = torch.cat(parts.pop((w, traj)))
                    if on_rollout is not None:
                        on_rollout(i, torch.cat(small.pop((w, traj))))
            if finished == quotas:
                break
    finally:
        collector.shutdown()
    if finished != quotas:
        raise RuntimeError(f"collector={kind}: the collector stopped after {sum(finished)} of {rollouts} episodes "
                           f"(per worker {finished}, wanted {quotas})")
    return [float(x) for x in scores], [kept[i] for i in sorted(kept)]


def _control_dt(env_kwargs: dict) -> float:
    """The control period ``make_env(**env_kwargs)`` runs at, without building an env."""
    from retouch_rl.envs.config import SimConfig

    rest = {k: v for k, v in env_kwargs.items() if k != "cfg"}
    cfg = env_kwargs.get("cfg") or SimConfig()
    return float((cfg.with_(**rest) if rest else cfg).control_dt)


@dataclass
class ScoreTable:
    """Per-rollout scores by setting and task, and their paper-style table."""

    label: str
    scores: dict[str, dict[str, list[float]]] = field(default_factory=dict)
    metrics: MetricTable | None = None  # the contact metrics of the same rollouts (``evaluate`` fills it)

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
    collector: str = "single"  # single: env.rollout here; else a TorchRL collector kind (module docstring)
    workers: int = 1  # envs of that collector (single: 1)
    # The envs' task-id order. None: the policy's own (``policy.cfg.task_names``, also through a
    # ``MultiRatePolicy``), else the built-in tasks, then user tasks (the experts).
    task_names: tuple[str, ...] | None = None


def _task_names_of(policy) -> tuple[str, ...] | None:
    """The task list a policy numbers its tasks by (a ``ReTouchPolicy``, or one wrapped in
    ``.policy``); None for policies without one (the scripted experts)."""
    model = getattr(policy, "policy", policy)
    return getattr(getattr(model, "cfg", None), "task_names", None)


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

    Returns the ``ScoreTable`` with its ``metrics`` (a ``MetricTable`` of every rollout's contact
    metrics), saved as ``scores.md/json`` and ``metrics.md/json`` in ``plan.out_dir``.

    A policy with ``make_tensordict_primer()`` (the multi-rate policy) gets its primer appended to
    each env, after the transforms adding its ``observation_keys`` (``env_transforms``), and its
    noise stream restarted from the rollout's seed, so runs repeat exactly.
    ``expert=True`` builds the envs with ``expert_labels`` for ``retouch_rl.envs.expert_policy()``.
    """
    from torchrl.envs import Compose, TransformedEnv

    from retouch_rl.collectors.rollout_video import write_rollout_video
    from retouch_rl.envs import CONTROL_DT, make_env
    from retouch_rl.envs.task import task_setting_params

    if plan.rollouts < 1:
        raise ValueError(f"rollouts: expected >= 1, got {plan.rollouts}")
    table, out_dir = ScoreTable(label, metrics=MetricTable(label)), Path(plan.out_dir)
    render = needs_images or plan.videos > 0
    keep = plan.videos if render else 0
    for setting, tasks in plan.plan.items():
        for task in tasks:
            policy = make_policy()
            names = plan.task_names or _task_names_of(policy)
            params = task_setting_params(plan.setting_params, task)
            rows: list[dict | None] = [None] * plan.rollouts
            if plan.collector != "single":
                # The env factories of the collector add the policy's primer in every worker.
                dt = _control_dt(plan.env_kwargs)
                steps = plan.max_steps or max_rollout_steps(task, dt)
                env_cfg = EnvConfig(task=task, setting=setting, render=render, image_size=plan.image_size,
                                    expert_labels=expert,
                                    kwargs={"setting_params": params, "task_names": names, "contact_state": True,
                                            **plan.env_kwargs})
                scores, kept = collector_rollouts(policy, env_cfg, kind=plan.collector, workers=plan.workers,
                                                  rollouts=plan.rollouts, seed=plan.seed, max_steps=steps, keep=keep,
                                                  on_rollout=partial(_record_metrics, rows, dt))
            else:
                env = make_env(task, setting, render=render, image_size=plan.image_size, seed=plan.seed,
                               expert_labels=expert, setting_params=params, task_names=names,
                               contact_state=True, **plan.env_kwargs)
                reset_rng = getattr(policy, "reset_rng", None)
                transforms = env_transforms(policy)
                if transforms:
                    env = TransformedEnv(env, Compose(*transforms))
                dt = float(getattr(env, "control_dt", CONTROL_DT))
                steps = plan.max_steps or max_rollout_steps(task, dt)
                scores, kept = run_rollouts(env, policy, rollouts=plan.rollouts, seed=plan.seed, max_steps=steps,
                                            keep=keep, before_rollout=reset_rng,
                                            desc=f"{label} {task}/{setting}" if progress is not None else None,
                                            bar_position=bar_position,
                                            on_rollout=partial(_record_metrics, rows, dt))
                env.close()
            table.add(setting, task, scores)
            table.metrics.add(setting, task, rows)
            for i, td in enumerate(kept):
                write_rollout_video(td, out_dir / "videos" / f"{label}_{setting}_{task}_{i}.mp4", dt)
            if progress is not None:
                mean, low, high = bootstrap_ci(scores)
                progress(f"{task}/{setting}: mean score {mean:.3f} over {len(scores)} rollouts "
                         f"(95% bootstrap interval {low:.3f} .. {high:.3f})")
                progress(f"{task}/{setting}: {metric_line(rows)}")
    table.save(out_dir)
    table.metrics.save(out_dir)
    return table


def env_transforms(policy) -> list:
    """The transforms an env needs for ``policy``: ``MultiRatePolicy.env_transforms`` (its
    observation keys' transforms, then its state primer), a bare primer, or none."""
    if callable(getattr(policy, "env_transforms", None)):
        return policy.env_transforms()
    if callable(getattr(policy, "make_tensordict_primer", None)):
        return [policy.make_tensordict_primer()]
    return []


def _record_metrics(rows: list, dt: float, i: int, rollout: TensorDictBase) -> None:
    """Store rollout ``i``'s contact metrics in ``rows[i]``."""
    rows[i] = rollout_metrics(rollout, dt)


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
