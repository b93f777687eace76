"""Load a trained policy (any family) for rollouts and diagnostics, without unpickling anything.

``checkpoint=`` may name:

- a deployable export folder (``config.json`` + ``model.safetensors``, written by
  ``ReTouchPolicy.export_deployable``; the train recipe writes ``<run>/policy.safetensors/``);
- a training checkpoint file (``torch.save`` of plain tensors, read with ``weights_only=True``),
  which also holds the HAE and the projector the refinement diagnostic needs; its EMA weights are
  used when it has them, as the train recipe's export does;
- a train run folder, which is searched for one of the above (hidden files, such as the temp
  file a killed save leaves, are never picked).

Every file is checked against its stored sha256; every failure is one ``ValueError`` naming it.
The policy's family (``FAMILIES``: ``retouch``, ``vitacformer``, ``rdp``) is what the export's
``config.json`` or the checkpoint's ``model_config`` records (``family``; none: ReTouch).

A policy numbers tasks by its ``cfg.task_names`` (the task list of the data it was trained on);
``evaluable_tasks`` is what a recipe may roll it out on, and an env built with
``task_names=policy.cfg.task_names`` hands it its own ids.
"""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from retouch_rl.integrity import load_state_checked
from retouch_rl.layout import TactileLayout
from retouch_rl.modules.configuration import PolicyConfig
from retouch_rl.modules.policy import ReTouchPolicy
from retouch_rl.modules.policy_export import RETOUCH, export_family, stored_family
from retouch_rl.modules.rdp import RDPConfig, RDPPolicy
from retouch_rl.modules.vitacformer import ViTacFormerConfig, ViTacFormerPolicy
from retouch_rl.training.checkpoint import CheckpointMismatchError, load_checkpoint

CHECKPOINT_SUFFIXES = (".pt", ".pth", ".ckpt")
# family -> (policy class, its config from a stored dict): the class has ``load_deployable(path)``
# and is built as ``cls(config, layout=...)`` from a training checkpoint.
FAMILIES = {
    RETOUCH: (ReTouchPolicy, PolicyConfig.from_stored),
    ViTacFormerPolicy.FAMILY: (ViTacFormerPolicy, ViTacFormerConfig.from_stored),
    RDPPolicy.FAMILY: (RDPPolicy, RDPConfig.from_stored),
}


def family_entry(name: str, source: Path):
    """``FAMILIES[name]``, or a one-line error naming ``source`` and the known families."""
    if name not in FAMILIES:
        raise ValueError(f"{source}: a policy of family {name!r}, which this version cannot load; "
                         f"known: {', '.join(FAMILIES)}")
    return FAMILIES[name]


def _is_export(path: Path) -> bool:
    return path.is_dir() and (path / "config.json").is_file() and (path / "model.safetensors").is_file()


def find_in_run(run: Path, training: bool) -> Path | None:
    """The newest training checkpoint in a run folder, or (deploy only) its export."""
    files = sorted((p for p in run.rglob("*") if p.suffix in CHECKPOINT_SUFFIXES and p.is_file()
                    and not any(part.startswith(".") for part in p.relative_to(run).parts)),
                   key=lambda p: p.stat().st_mtime)
    if not training and _is_export(run / "policy.safetensors"):
        return run / "policy.safetensors"
    return files[-1] if files else None


def load_training_checkpoint(path: Path):
    """The full policy (for ReTouch with HAE and projector) from a training checkpoint file."""
    ckpt = load_checkpoint(path)
    if not isinstance(ckpt.get("model"), dict) or not isinstance(ckpt.get("model_config"), dict):
        raise CheckpointMismatchError(f"checkpoint {path}: not a policy training checkpoint "
                                      "(expected 'model' and 'model_config')")
    cls, stored = family_entry(export_family(ckpt["model_config"]), path)
    try:
        spec = ckpt.get("layout_spec")  # absent from checkpoints written before it was stored: the built-in hand
        policy = cls(stored(ckpt["model_config"]), layout=TactileLayout.from_dict(spec) if spec else None)
    except (TypeError, ValueError) as e:
        raise CheckpointMismatchError(f"checkpoint {path}: its model_config does not build a policy ({e})") from e
    ema = ckpt.get("ema") or {}
    weights = ema.get("shadow") if isinstance(ema, dict) and ema.get("shadow") else ckpt["model"]
    load_state_checked(policy, weights, path)
    return policy.eval()


def load_policy(path: str | Path, *, training: bool = False):
    """Load a policy from an export, a training checkpoint or a run folder (see module doc).

    ``training=True`` requires the HAE and projector, i.e. a training checkpoint.
    """
    path = Path(path)
    if not path.exists():
        raise ValueError(f"checkpoint: {str(path)!r} does not exist")
    if path.is_dir() and not _is_export(path):
        found = find_in_run(path, training)
        if found is None:
            want = "a training checkpoint (*.pt)" if training else "policy.safetensors/ or a training checkpoint"
            raise ValueError(f"checkpoint: folder {str(path)!r} holds no {want}")
        path = found
    if _is_export(path):
        if training:
            raise ValueError(
                f"checkpoint: {str(path)!r} is a deployable export without the HAE and projector; "
                "the refinement diagnostic needs the training checkpoint file"
            )
        cls, _ = family_entry(stored_family(path), path / "config.json")
        return cls.load_deployable(path)
    return load_training_checkpoint(path)


def policy_task_names(path: str | Path) -> tuple[str, ...]:
    """The task list (task-id order) of the policy ``load_policy(path)`` loads; it is loaded, so a
    damaged file is named before any task is checked against it."""
    return load_policy(path).cfg.task_names


def evaluable_tasks(cfg, trained: Sequence[str] | None = None) -> list[str]:
    """The registered tasks a recipe may roll ``cfg``'s policy out on, after importing
    ``cfg.task_modules``: every one for ``policy=expert`` (or before a checkpoint is named), else
    those the checkpoint was trained on (``trained``, when the caller has loaded it already).
    Asking by name for a task it was not trained on is a one-line ``ValueError`` naming the
    checkpoint and its tasks."""
    from retouch_rl.envs.task import load_task_modules, registered_tasks

    load_task_modules(cfg.get("task_modules"))
    valid = list(registered_tasks())
    if cfg.get("policy", "retouch") == "expert" or cfg.get("checkpoint") is None:
        return valid
    trained = policy_task_names(cfg.checkpoint) if trained is None else trained
    asked = cfg.tasks if not isinstance(cfg.tasks, str) else [t.strip() for t in cfg.tasks.split(",")]
    untrained = [t for t in asked if t in valid and t not in trained]
    if untrained:
        raise ValueError(f"tasks: the policy {cfg.checkpoint} was not trained on {untrained}; its tasks: {list(trained)}")
    return [t for t in valid if t in trained]
