"""Rubric evaluation [SPEC 7]: roll a policy out per task and setting, score, tabulate.

Each rollout is one episode from a seeded reset, ended by the env (success, protective stop,
leaving the workspace, or the task's timeout); its score is the rubric credit earned by the last
step. The table follows the paper's layout: one row per setting, tasks as columns, mean score in
percent, and the macro average over the row's tasks.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

from tensordict import TensorDictBase
from torchrl.envs import EnvBase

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
) -> tuple[list[float], list[TensorDictBase]]:
    """Run ``rollouts`` seeded episodes (seed + i); return their scores and the first ``keep`` rollouts."""
    scores, kept = [], []
    for i in range(rollouts):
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
            path = out_dir / f"{name}{suffix}"
            tmp = path.with_suffix(suffix + ".tmp")
            tmp.write_text(text)
            os.replace(tmp, path)
            paths.append(path)
        return paths[0], paths[1]

