"""Audit whether touch decides each task: full vs best force-blind expert, vision probe, shear field.

``retouch-rl touch-audit [tasks=...] [settings=own] [seeds=20]`` runs, per task and setting, the
full expert, the force-blind expert at each value of its swept force or travel parameter, and the
vision probe (``retouch_rl/envs/touch_audit.py``); prints the table and writes ``touch_audit.json``
and ``touch_audit.md`` to the run folder.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from retouch_rl.atomic import write_text_atomic
from retouch_rl.envs.touch_audit import THRESHOLDS, AuditRow, audit
from retouch_rl.training.runtime import resolve_run_dir


def plan(cfg: DictConfig) -> list[tuple[str, str]]:
    """``[(task, setting)]`` to audit; ``settings=own`` is each task's own (non-sensor-fault) settings."""
    from retouch_rl.collectors.evaluation import resolve_settings, resolve_tasks
    from retouch_rl.envs.task import registered_tasks, task_class

    listed = OmegaConf.to_object(cfg.tasks) if OmegaConf.is_list(cfg.tasks) else str(cfg.tasks)
    # The audit sweeps a force-blind expert: every registered task that declares one.
    tasks = resolve_tasks(listed, [t for t in registered_tasks() if task_class(t).blind is not None])
    if str(cfg.settings) == "own":
        return [(t, s) for t in tasks for s in task_class(t).settings]
    settings = OmegaConf.to_object(cfg.settings) if OmegaConf.is_list(cfg.settings) else str(cfg.settings)
    by_setting = resolve_settings(settings, tasks, {t: task_class(t).all_settings() for t in tasks})
    return [(t, s) for s, have in by_setting.items() for t in have]


def markdown(rows: list[AuditRow], vision: bool = True) -> str:
    t = THRESHOLDS
    lines = [
        f"Touch audit over {len(rows[0].seeds)} seeds. Pass: full >= {t['full_min']}, best blind <= "
        f"{t['blind_max']} and >= {t['gap_min']} below full, probe <= {t['vision_max_px']} grey levels, "
        f"parallel share <= {t['parallel_max']}.",
        "",
        "| task | setting | full | best blind (value) | gap | probe max px (changed) | parallel share | pass |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        blind = "-" if r.best_blind is None else f"{r.best_blind:.2f} ({r.blind_param}={r.best_blind_value:g} {r.blind_unit})"
        gap = "-" if r.gap is None else f"{r.gap:.2f}"
        probe = "-" if r.vision_max_px is None else f"{r.vision_max_px} ({r.vision_changed_px})"
        share = "-" if r.parallel_share is None else f"{r.parallel_share:.3f}"
        failed = [k for k, ok in r.passed(vision).items() if not ok]
        lines.append(f"| {r.task} | {r.setting} | {r.full:.2f} | {blind} | {gap} | {probe} | {share} | "
                     f"{'yes' if not failed else 'no: ' + ', '.join(failed)} |")
    return "\n".join(lines) + "\n"


def main(cfg: DictConfig) -> Path:
    from retouch_rl.envs.task import task_class
    from retouch_rl.training.logging import progress

    jobs = plan(cfg)
    seeds = int(cfg.seeds)
    if seeds < 1:
        raise ValueError(f"seeds: expected >= 1, got {seeds}")
    workers = min(2, os.cpu_count() or 1) if str(cfg.workers) == "auto" else int(cfg.workers)
    if workers < 1:
        raise ValueError(f"workers: expected >= 1 or auto, got {cfg.workers}")
    out = resolve_run_dir(cfg, "touch_audit")
    episodes = sum(seeds * (1 + len(task_class(t).blind.values if task_class(t).blind else ())) for t, _ in jobs)
    rows = []
    with progress(episodes, desc="touch audit", enabled=bool(cfg.progress)) as bar:
        for task, setting in jobs:
            bar.set_postfix_str(f"{task}/{setting}")
            rows.append(audit(task, setting, range(seeds), workers=workers, vision=bool(cfg.vision),
                              image_size=int(cfg.image_size), progress=lambda: bar.update(1)))
    table = markdown(rows, bool(cfg.vision))
    print(table)
    write_text_atomic(out / "touch_audit.md", table)
    write_text_atomic(out / "touch_audit.json", json.dumps([r.to_json(bool(cfg.vision)) for r in rows], indent=2))
    return out
