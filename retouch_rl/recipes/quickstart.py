"""Run the whole main job on a 2-core CPU: collect, pretrain the TPE, train, evaluate, print the table.

``retouch-rl quickstart [task=ButtonPress] [seed=0] [out_dir=...]`` runs, each stage with its
progress bar:

1. ``collect``: scripted-expert demonstrations of ``task`` (``episodes`` successes);
2. ``pretrain-tpe``: stage 1 of the Tactile-Patch Encoder on them;
3. ``train``: the ``small`` policy from that encoder, at the quickstart's image size;
4. evaluation by the rubric over ``rollouts`` seeded rollouts, with the ``blocking`` schedule and
   with ``no_intra_chunk`` for contrast, one process each (fixed paper latency, so the numbers
   repeat by seed);
5. the paper-style table of both, saved as ``quickstart_scores.md``.

Every size is in ``configs/quickstart.yaml``. The stages are the repository's own recipes, found by
name as the CLI finds them and run with their own configs composed with the overrides below.
"""
from __future__ import annotations

import importlib
import multiprocessing
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from omegaconf import DictConfig

from retouch_rl.atomic import write_text_atomic
from retouch_rl.collectors.evaluation import EvalPlan, ScoreTable, evaluate_checkpoint
from retouch_rl.training.runtime import resolve_run_dir, save_config, setting_params

CONFIG_MODULE = "retouch_rl.configs"


def compose(recipe: str, overrides: list[str]) -> DictConfig:
    """A recipe's Hydra config with ``overrides``, inside or outside a running Hydra app."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_module
    from hydra.core.global_hydra import GlobalHydra

    if GlobalHydra.instance().is_initialized():
        return hydra_compose(config_name=recipe, overrides=overrides)
    with initialize_config_module(config_module=CONFIG_MODULE, version_base="1.3"):
        return hydra_compose(config_name=recipe, overrides=overrides)


def run_stage(recipe: str, overrides: list[str]) -> float:
    """Run recipe ``recipe`` (module ``retouch_rl.recipes.<recipe>``) and return its wall time."""
    print(f"\n== {recipe.replace('_', '-')} " + " ".join(overrides), flush=True)
    cfg = compose(recipe, overrides)
    start = time.monotonic()
    importlib.import_module(f"retouch_rl.recipes.{recipe}").main(cfg)
    return time.monotonic() - start


def check_config(cfg: DictConfig, out: Path) -> dict[str, list[str]]:
    """Every stage's composed config through that recipe's own ``check_config``, and the evaluation's
    numbers, before the first stage writes anything: a bad value fails in seconds, not after the
    collection. Returns the stages' overrides."""
    from retouch_rl.training.runtime import check_int

    stages = stage_overrides(cfg, out)
    for recipe, overrides in stages.items():
        try:
            importlib.import_module(f"retouch_rl.recipes.{recipe}").check_config(compose(recipe, overrides))
        except ValueError as err:
            raise ValueError(f"stage {recipe.replace('_', '-')}: {err}") from err
    for key, minimum in (("rollouts", 1), ("videos", 0), ("num_threads", 1)):
        check_int(cfg, key, minimum)
    check_int(cfg, "max_steps", 1, optional=True)
    return stages


def stage_overrides(cfg: DictConfig, out: Path) -> dict[str, list[str]]:
    """The command line of each training stage."""
    demos, tpe, train = out / "demos", out / "pretrain_tpe", out / "train"
    common = [f"seed={cfg.seed}", "logger=none", f"progress={str(cfg.progress).lower()}", "device=cpu",
              f"model={cfg.preset}", f"model.image_size={cfg.image_size}", f"num_threads={cfg.num_threads}",
              *([f"model.patch_size={cfg.patch_size}"] if cfg.get("patch_size") else [])]
    return {
        "collect": [f"task={cfg.task}", f"episodes={cfg.episodes}", f"out_dir={demos}", f"image_size={cfg.image_size}",
                    f"workers={cfg.collect_workers}", f"seed={cfg.seed}", f"progress={str(cfg.progress).lower()}",
                    f"setting_params={params_override(cfg)}"],
        "pretrain_tpe": [f"data.dir={demos}", f"steps={cfg.tpe_steps}", f"out_dir={tpe}",
                         f"ckpt_every={cfg.tpe_steps}", f"eval_every={cfg.tpe_steps}", "log_every=10", *common],
        "train": [f"data.dir={demos}", f"steps={cfg.train_steps}", f"out_dir={train}",
                  f"batch_size={cfg.batch_size}", f"tpe_init={tpe / 'encoder.safetensors'}",
                  f"freeze_tpe_steps={cfg.freeze_tpe_steps}", f"ckpt_every={cfg.train_steps}",
                  f"eval_every={cfg.train_steps}", "log_every=10", f"optim={cfg.optim_preset}",
                  f"data.augment.enabled={str(cfg.augment).lower()}", f"ema.enabled={str(cfg.ema).lower()}", *common],
    }


def params_override(cfg: DictConfig) -> str:
    """``cfg.setting_params`` as a Hydra override value (``null``, ``{key:value,...}``, nested per task)."""
    return hydra_value(setting_params(cfg))


def hydra_value(value) -> str:
    if value is None:
        return "null"
    if isinstance(value, dict):
        return "{" + ",".join(f"{k}:{hydra_value(v)}" for k, v in value.items()) + "}"
    if isinstance(value, (list, tuple)):
        return "[" + ",".join(hydra_value(v) for v in value) + "]"
    return str(value)


def eval_plan(cfg: DictConfig, out: Path, schedule: str) -> EvalPlan:
    """The quickstart's rollouts of ``cfg.task`` under ``schedule``, saved in ``out/eval/<schedule>``."""
    return EvalPlan(plan={"standard": [str(cfg.task)]}, rollouts=int(cfg.rollouts), seed=int(cfg.seed),
                    image_size=int(cfg.image_size), videos=int(cfg.videos), max_steps=cfg.max_steps,
                    out_dir=out / "eval" / schedule, setting_params=setting_params(cfg))


def evaluate_schedules(cfg: DictConfig, out: Path) -> list[ScoreTable]:
    """Both schedules at once, one process each: a rollout is single-threaded, and there are 2 cores."""
    schedules = ("blocking", "no_intra_chunk")
    checkpoint = str(out / "train" / "policy.safetensors")
    print(f"\n== evaluate schedule={','.join(schedules)} rollouts={cfg.rollouts} max_steps={cfg.max_steps}", flush=True)
    with ProcessPoolExecutor(len(schedules), mp_context=multiprocessing.get_context("spawn")) as pool:
        jobs = [pool.submit(evaluate_checkpoint, checkpoint, schedule, eval_plan(cfg, out, schedule), str(cfg.latency),
                            int(cfg.seed), f"{cfg.preset}-{schedule}", bar)
                for bar, schedule in enumerate(schedules)]
        return [job.result() for job in jobs]


def main(cfg: DictConfig) -> Path:
    import torch

    out = resolve_run_dir(cfg, "quickstart")  # out_dir, else the run folder: never the current directory
    stages = check_config(cfg, out)
    torch.set_num_threads(int(cfg.num_threads))
    out.mkdir(parents=True, exist_ok=True)
    times = {}
    for recipe, overrides in stages.items():
        times[recipe] = run_stage(recipe, overrides)
    start = time.monotonic()
    tables = evaluate_schedules(cfg, out)
    times["evaluate"] = time.monotonic() - start
    lines = tables[0].markdown().splitlines() + tables[1].markdown().splitlines()[2:]
    text = "\n".join(lines)
    write_text_atomic(out / "quickstart_scores.md", text + "\n")
    print("\n" + text)
    print("\nstage times (s): " + ", ".join(f"{k} {v:.0f}" for k, v in times.items()))
    blocking = tables[0].macro("standard")
    print(f"mean score, blocking, {cfg.rollouts} rollouts, seed {cfg.seed}: {blocking:.3f}")
    save_config(cfg, out)
    return out
