"""Score a policy (or the scripted experts) by the rubric; write the paper's table and videos.

``retouch-rl evaluate checkpoint=<path> tasks=all settings=[standard,pull] rollouts=20 schedule=blocking``
rolls the checkpoint (of any family the train recipe writes; a ViTacFormer one, which never refines,
needs a schedule without refinement: ``schedule=temporal_ensemble`` is ACT's) out under the multi-rate schedule on every task and setting, prints and saves
``scores.md`` / ``scores.json`` (tasks as columns, mean score in %, macro average, per setting) and
a few mp4s with the tactile heat-map and the score overlaid. ``policy=expert`` scores the scripted
closed-loop experts through the same path. Latency is simulated (``latency.*``), so with fixed
latency a run repeats exactly by seed. ``collector=multi_sync|multi_async|distributed|ray workers=N``
runs each task's rollouts on N envs through that TorchRL collector, seeded per worker
(``retouch_rl.collectors.evaluation``; docs/execution.md). ``probes=[zero_taxels,shuffle_fingers,
mask_finger,blank_images]`` also scores the checkpoint under each reliance probe on the same seeds
(``<out>/probes/<probe>/``) and prints and saves the drops (``reliance.md`` / ``reliance.json``;
``retouch_rl.collectors.reliance_probes``).
"""
from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from retouch_rl.collectors.builders import resolve_collector
from retouch_rl.collectors.deployment import OWN_CLOCK, policy_maker
from retouch_rl.collectors.evaluation import EvalPlan, evaluate, resolve_settings, resolve_tasks
from retouch_rl.collectors.latency import LatencyConfig
from retouch_rl.collectors.policy_loading import load_policy
from retouch_rl.collectors.reliance_probes import evaluate_probes, reliance_table, resolve_probes
from retouch_rl.collectors.schedules import make_schedule
from retouch_rl.envs.sensor import SensorConfig
from retouch_rl.modules.policy_compile import InferenceOptions
from retouch_rl.training.runtime import check_int, resolve_run_dir, setting_params

POLICIES = ("retouch", "expert")


def latency_config(node: DictConfig | str) -> LatencyConfig:
    """``latency.preset`` (paper | zero), its shorthand ``latency=<preset>``, or ``latency.mode`` +
    ``full_ms`` / ``refine_ms``."""
    if isinstance(node, str):
        return LatencyConfig.preset(node)
    if node.get("preset"):
        return LatencyConfig.preset(str(node.preset))
    return LatencyConfig(str(node.mode), float(node.full_ms), float(node.refine_ms))


def policy_factory(cfg: DictConfig):
    """A function building a fresh policy module per (task, setting), the table label, and the
    policy's task list (None for the experts)."""
    if cfg.policy == "expert":
        from retouch_rl.envs import expert_policy

        return expert_policy, "expert", None
    if cfg.checkpoint is None:
        raise ValueError("checkpoint: required with policy=retouch, e.g. checkpoint=runs/train/<run>/policy.safetensors")
    options = OmegaConf.to_container(cfg.schedule_options) if cfg.get("schedule_options") else None
    make_schedule(str(cfg.schedule), cfg.offsets, options)  # a bad schedule fails before anything loads
    model = load_policy(cfg.checkpoint)
    if probe_names(cfg) and getattr(model, "observation_keys", ()):
        raise ValueError(f"probes: change the observations before the policy reads them, but {type(model).__name__} "
                         f"reads {list(model.observation_keys)}, which the env derives earlier; run it without probes")
    latency = latency_config(cfg.latency)
    offsets = tuple(cfg.offsets) if cfg.offsets is not None else None

    inference = InferenceOptions(str(cfg.precision), str(cfg.compile))
    make = policy_maker(model, str(cfg.schedule), offsets=offsets, latency=latency, seed=int(cfg.seed),
                        schedule_options=options, inference=inference)
    own_clock = getattr(model, "FAMILY", "retouch") in OWN_CLOCK
    return make, policy_label(model) if own_clock else f"{policy_label(model)}-{cfg.schedule}", model.cfg.task_names


def policy_label(model) -> str:
    """A ReTouch policy's variant, or a baseline's family (``vitacformer``)."""
    return getattr(model.cfg, "variant", None) or model.FAMILY


def check_config(cfg: DictConfig) -> None:
    """The numbers, before anything loads or is written (one-line errors naming the field)."""
    if cfg.policy not in POLICIES:
        raise ValueError(f"policy: expected one of {', '.join(POLICIES)}, got {cfg.policy!r}")
    for key, minimum in (("rollouts", 1), ("seed", 0), ("image_size", 16), ("videos", 0)):
        check_int(cfg, key, minimum)
    check_int(cfg, "max_steps", 1, optional=True)
    collector_choice(cfg)
    InferenceOptions(str(cfg.precision), str(cfg.compile))
    if probe_names(cfg) and cfg.policy == "expert":
        raise ValueError("probes: need policy=retouch and a checkpoint; the scripted experts read the simulator's "
                         "state, not the observations a probe changes")


def probe_names(cfg: DictConfig) -> list[str]:
    """``probes``: a list or a comma-separated string of ``reliance_probes.PROBES`` names."""
    probes = cfg.get("probes")
    return resolve_probes(OmegaConf.to_object(probes) if OmegaConf.is_list(probes) else probes)


def collector_choice(cfg: DictConfig) -> tuple[str, int]:
    """``collector`` and ``workers`` -> (kind, workers); evaluate's default is ``single`` (``env.rollout``)."""
    return resolve_collector(str(cfg.get("collector", "single")), cfg.get("workers", "auto"))


def main(cfg: DictConfig) -> Path:
    from retouch_rl.collectors.policy_loading import evaluable_tasks
    from retouch_rl.envs import SETTINGS

    check_config(cfg)
    make, label, trained = policy_factory(cfg)  # the checkpoint is loaded (and verified) once, here
    tasks = resolve_tasks(OmegaConf.to_object(cfg.tasks) if OmegaConf.is_list(cfg.tasks) else str(cfg.tasks),
                          evaluable_tasks(cfg, trained))  # after task_modules; a checkpoint's: its tasks
    settings = OmegaConf.to_object(cfg.settings) if OmegaConf.is_list(cfg.settings) else str(cfg.settings)
    plan = EvalPlan(
        plan=resolve_settings(settings, tasks, SETTINGS), rollouts=int(cfg.rollouts), seed=int(cfg.seed),
        image_size=int(cfg.image_size), videos=int(cfg.videos), max_steps=cfg.max_steps,
        out_dir=resolve_run_dir(cfg, "evaluate"),  # out_dir, else the run folder
        env_kwargs={"sensor": SensorConfig.from_dict(cfg.sensor)},
        setting_params=setting_params(cfg),
    )
    plan.collector, plan.workers = collector_choice(cfg)
    if probe_names(cfg):
        table, probed = evaluate_probes(make, plan, label=label, probes=probe_names(cfg),
                                        probe_finger=cfg.get("probe_finger"), progress=print)
        print(table.markdown())
        print(reliance_table(table, probed))
        return plan.out_dir
    table = evaluate(make, plan, label=label, expert=cfg.policy == "expert",
                     needs_images=cfg.policy != "expert", progress=print)
    print(table.markdown())
    return plan.out_dir
