"""A policy family: what ``retouch-rl train policy=<family>`` builds around the shared ``Trainer``.

The train recipe looks ``policy`` up in its ``FAMILIES`` table and runs the same steps for every
family (check, open the data, build, resume or start, train, finish); a family supplies only the
pieces that differ, as the fields of a ``PolicyFamily``:

| field | ``fn(...) ->`` | ReTouch | ViTacFormer |
|---|---|---|---|
| ``check_config`` | ``(cfg) -> None`` | ``PolicyConfig`` fields, TPE freeze | preset and shared vision fields |
| ``make_policy`` | ``(cfg, dataset) -> module`` | ``ReTouchPolicy`` + stats | ``ViTacFormerPolicy`` + stats + ``touch_stats`` |
| ``identity`` | ``(policy, dataset) -> dict`` | what a checkpoint must match to be resumed (``Trainer.identity``) | same, ``model_config`` carries ``family`` |
| ``make_trainer`` | ``(cfg, ctx, dataset, policy, run_dir, logger, resolved) -> Trainer`` | loss, optimizer, ``WindowLoader``, eval | loss, optimizer, ``HistoryLoader``, ``validation_loss`` |
| ``finish`` | ``(trainer, policy, run_dir) -> None`` | plots, export of the final weights | plots, export of ``best.pt``'s weights |
| ``run_name`` | ``(policy) -> str`` | ``train-<model>-<variant>`` | ``train-vitacformer-<model>`` |

A third family is a module with its ``PolicyFamily`` and one entry in ``recipes/train.FAMILIES``.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from omegaconf import DictConfig

from retouch_rl.training.trainer import LoopConfig


@dataclass(frozen=True)
class PolicyFamily:
    """The family-specific steps of the train recipe (module table)."""

    check_config: Callable[[DictConfig], None]
    make_policy: Callable[[DictConfig, Any], Any]
    identity: Callable[[Any, Any], dict]
    make_trainer: Callable[..., Any]
    finish: Callable[[Any, Any, Any], None]
    run_name: Callable[[Any], str]


def loop_config(cfg: DictConfig, best_metric: str | None) -> LoopConfig:
    """The loop fields every family reads from the train config; ``best_metric`` is the family's."""
    return LoopConfig(total_steps=cfg.steps, log_every=cfg.log_every, ckpt_every=cfg.ckpt_every,
                      eval_every=cfg.eval_every, grad_clip=cfg.optim.grad_clip, precision=cfg.precision,
                      progress=cfg.progress, find_unused_parameters=cfg.find_unused_parameters,
                      check_ranks_every=cfg.check_ranks_every, best_metric=best_metric,
                      snapshot_every=int(cfg.get("snapshot_every") or 0))


def check_run_config(cfg: DictConfig) -> None:
    """The fields every family reads the same way (one-line errors naming the field)."""
    from retouch_rl.envs.task import load_task_modules
    from retouch_rl.training.logging import check_backends
    from retouch_rl.training.runtime import check_float, check_int, check_loop_config

    load_task_modules(cfg.get("task_modules"))  # a task of your own, for the run's record and its checks
    check_loop_config(cfg)
    check_int(cfg, "snapshot_every", 0, optional=True)
    check_float(cfg, "ema.decay", 0.0, 1.0, high_open=True)
    check_backends(cfg.logger)


# --- what the baselines' families share --------------------------------------------------------
# The ``model`` group's fields the baselines share with ReTouch (their image tokenizer's).
SHARED_MODEL_FIELDS = ("views", "image_size", "vision", "patch_size", "keypoints", "conv_channels")


def baseline_model_overrides(cfg: DictConfig, family: str, presets, dataset: Any = None,
                             also: str = "") -> tuple[str, dict[str, Any]]:
    """``(preset name, overrides)`` of a baseline ``family`` from ReTouch's ``model`` group: the
    preset of ``model=<name>`` (one of ``presets``), the shared vision fields given on it (those
    that differ from ReTouch's preset), and with ``dataset`` its task list. Any other ``model.*``
    field is refused in one line (``also``: what else the family reads, for the message)."""
    from omegaconf import OmegaConf

    from retouch_rl.envs.task import TASKS
    from retouch_rl.modules.configuration import PRESETS

    model = OmegaConf.to_container(cfg.model, resolve=True)
    name = model.get("name")
    if name not in presets:
        raise ValueError(f"model: policy={family} has the presets {sorted(presets)}, got {name!r}")
    preset = PRESETS[name].to_dict() if name in PRESETS else {}
    given = {k: v for k, v in model.items() if k != "name" and preset.get(k, object()) != v}
    foreign = sorted(set(given) - set(SHARED_MODEL_FIELDS))
    if foreign:
        raise ValueError(f"model.{foreign[0]}: not a field of policy={family}; it reads model=<preset>, "
                         f"model.{{{','.join(SHARED_MODEL_FIELDS)}}}{also}, got overrides {foreign}")
    overrides = {k: tuple(v) if isinstance(v, list) else v for k, v in given.items()}
    if dataset is not None:
        tasks = tuple(dataset.meta.tasks)
        overrides.update(num_tasks=len(tasks), tasks=() if tasks == TASKS else tasks)
    return name, overrides


def check_baseline_config(cfg: DictConfig, family: str, reads: str) -> None:
    """A baseline ``family``'s run refuses ReTouch-only settings it would ignore (``reads``: what it
    reads instead of ReTouch's tactile windows, for the message), then the shared fields."""
    from omegaconf import OmegaConf

    if cfg.variant.name != "full":
        raise ValueError(f"variant: policy={family} has no variants (they are ReTouch's), got {cfg.variant.name!r}")
    for key, off in (("tpe_init", None), ("state_noise", 0.0)):
        if OmegaConf.select(cfg, key) not in (off, 0):
            raise ValueError(f"{key}: a ReTouch option; policy={family} expects {off}, got {OmegaConf.select(cfg, key)!r}")
    if cfg.data.get("key_names", "ours") != "ours":
        raise ValueError(f"data.key_names: policy={family} reads its windows in our names, got {cfg.data.key_names!r}")
    tactile = cfg.data.get("tactile_augment") or {}
    if any(v for v in tactile.values()):
        raise ValueError(f"data.tactile_augment: acts on ReTouch's tactile windows; policy={family} reads {reads}, "
                         f"so set every field to 0, got {dict(tactile)}")
    check_run_config(cfg)


def baseline_identity(policy: Any, dataset: Any) -> dict:
    """What a checkpoint must match to be resumed; ``model_config`` records the family, which
    ``collectors/policy_loading`` reads."""
    from retouch_rl.training.checkpoint import plain

    return {"model_config": plain({**policy.cfg.to_dict(), "family": policy.FAMILY}),
            "layout": dataset.layout.fingerprint(), "split_id": dataset.split_id,
            "layout_spec": dataset.layout.to_dict()}


def baseline_run_name(policy: Any) -> str:
    return f"train-{policy.FAMILY}-{policy.cfg.name}"
