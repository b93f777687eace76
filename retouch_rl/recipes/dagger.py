"""DAgger-style online finetuning under disturbances, with the scripted experts as labellers.

``retouch-rl dagger checkpoint=<train run> data.dir=<its demos> tasks=[...] settings=[pull,height,position,sensor_drift] rounds=R episodes_per_round=N beta.schedule=linear|exponential``

Round 0 scores the starting checkpoint. Round ``r = 1..R`` then runs four stages, each written
atomically and skipped when a rerun finds it done, so a killed run resumes at the stage it reached:

1. **rollouts**: ``episodes_per_round`` episodes per task and setting through the TorchRL collector
   (``collector``/``workers``), the latest policy under the multi-rate schedule with the expert
   driving a chunk with probability ``beta_r`` (``collectors/expert_mixing.py``), in the round's
   curriculum (``setting_params`` and ``disturbance``: pushes and friction drops through
   ``xfrc_applied``, ``envs/disturbance.py``). The envs label every chunk start with the expert's
   counterfactual chunk from a calm copy of the simulation (``envs/counterfactual.py``); the
   collector's batches go, as training windows tagged with round, beta and who drove, into a
   TorchRL replay buffer on disk (``data/label_buffer.py``): ``round_<r>/labels``.
2. **finetune**: ``steps_per_round`` steps from the latest checkpoint on batches that mix the
   demonstrations with every round's labels so far (``mix``); ``round_<r>/train`` is an ordinary
   train run folder (``checkpoints/{last,final}.pt``, ``policy.safetensors``).
3. **evaluate** at beta = 0 on ``standard`` and every evaluation setting, the same seeded episodes
   every round: ``round_<r>/eval/<setting>/scores.json``.
4. **best**: the round with the highest mean over the evaluated settings is ``best.json`` and its
   export is copied to ``best_policy.safetensors/``.

At the end ``dagger_scores.md`` tabulates every round's scores with 95 % bootstrap intervals and
``dagger_scores.png`` plots them per setting against the starting checkpoint (round 0).
"""
from __future__ import annotations

import contextlib
import json
import multiprocessing
import shutil
import time
import zlib
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from omegaconf import DictConfig, OmegaConf

from retouch_rl.atomic import write_text_atomic
from retouch_rl.collectors.builders import EnvConfig, resolve_collector
from retouch_rl.collectors.confidence import bootstrap_ci
from retouch_rl.collectors.dagger_rollouts import RolloutSpec, RoundCollectors
from retouch_rl.collectors.evaluation import EvalPlan, evaluate_checkpoint
from retouch_rl.data import format as fmt
from retouch_rl.data.label_buffer import MixedBatches, label_windows, load_round, new_buffer, save_round
from retouch_rl.envs.disturbance import DisturbanceConfig
from retouch_rl.schema import HORIZON
from retouch_rl.training.runtime import (
    check_float,
    check_int,
    resolve_run_dir,
    save_config,
    seed_everything,
    set_threads,
)

STATE = "dagger_state.json"
BETA_SCHEDULES = ("linear", "exponential")
# What a resumed run may change: everything else must equal the stored config.
FREE_KEYS = ("rounds", "progress", "out_dir", "eval_workers", "num_threads")


# ---- configuration --------------------------------------------------------------------------
def beta_for(cfg: DictConfig, r: int) -> float:
    """The expert's share of chunks in round ``r`` (1-based)."""
    b = cfg.beta
    if b.schedule == "linear":
        frac = (r - 1) / max(int(cfg.rounds) - 1, 1)
        return float(b.start + (b.end - b.start) * frac)
    return float(b.start * b.decay ** (r - 1))


def curriculum_for(cfg: DictConfig, r: int) -> tuple[dict | None, DisturbanceConfig]:
    """Round ``r``'s setting parameters (the run's ``setting_params`` under the round's) and disturbances."""
    entries = list(cfg.curriculum)
    entry = entries[min(r, len(entries)) - 1]
    base = OmegaConf.to_container(cfg.setting_params) if cfg.get("setting_params") else {}
    extra = OmegaConf.to_container(entry.setting_params) if entry.get("setting_params") else {}
    merged = {**base, **extra}
    pushes = entry.get("disturbance")
    return (merged or None), DisturbanceConfig.from_dict(OmegaConf.to_container(pushes) if pushes else {})


def rollout_plan(cfg: DictConfig, trained: tuple[str, ...]) -> tuple[dict[str, list[str]], dict[str, list[str]]]:
    """``{task: [rollout settings it has]}`` and the evaluation plan ``{setting: [tasks]}``."""
    from retouch_rl.collectors.evaluation import resolve_tasks
    from retouch_rl.envs.task import SETTINGS

    tasks = resolve_tasks(cfg.tasks if isinstance(cfg.tasks, str) else list(cfg.tasks), list(trained))
    wanted = [cfg.settings] if isinstance(cfg.settings, str) else list(cfg.settings)
    wanted = [s.strip() for w in wanted for s in str(w).split(",") if s.strip()]
    known = sorted({s for t in SETTINGS for s in SETTINGS[t]})
    unknown = [s for s in wanted if s not in known]
    if unknown or not wanted:
        raise ValueError(f"settings: unknown {unknown or wanted}; valid: {known}")
    plan = {t: [s for s in wanted if s in SETTINGS[t] and s != "standard"] for t in tasks}
    plan = {t: s for t, s in plan.items() if s}
    if not plan:
        raise ValueError(f"settings: none of {wanted} is a disturbance setting of {tasks}; their settings: "
                         f"{ {t: list(SETTINGS[t]) for t in tasks} }")
    evaluated = wanted if cfg.get("eval_settings") is None else list(cfg.eval_settings)
    evaluation = {"standard": list(plan)}
    for s in evaluated:
        if s != "standard":
            evaluation[s] = [t for t in plan if s in SETTINGS[t]]
    return plan, {s: ts for s, ts in evaluation.items() if ts}


def check_config(cfg: DictConfig) -> None:
    """Every number and choice, before anything is read or written."""
    for key, minimum in (("rounds", 1), ("episodes_per_round", 1), ("max_steps", 16), ("steps_per_round", 1),
                         ("batch_size", 2), ("eval.rollouts", 1), ("eval.seed", 0), ("seed", 0), ("log_every", 1),
                         ("frames_per_batch", 1), ("eval_workers", 1)):
        check_int(cfg, key, minimum)
    if cfg.beta.schedule not in BETA_SCHEDULES:
        raise ValueError(f"beta.schedule: expected one of {list(BETA_SCHEDULES)}, got {cfg.beta.schedule!r}")
    for key in ("beta.start", "beta.end", "mix.new_fraction"):
        check_float(cfg, key, 0.0, 1.0)
    check_float(cfg, "beta.decay", 0.0, 1.0)
    check_float(cfg, "mix.round_decay", 0.0, 1.0, low_open=True)
    check_float(cfg, "ema.decay", 0.0, 1.0, high_open=True)
    if not cfg.get("curriculum"):
        raise ValueError("curriculum: expected a list of >= 1 entries {setting_params: ..., disturbance: ...}")
    for r in range(1, len(cfg.curriculum) + 1):
        try:
            curriculum_for(cfg, r)
        except ValueError as err:
            raise ValueError(f"curriculum[{r - 1}].{err}") from None
    resolve_collector(str(cfg.collector), cfg.workers)
    if not cfg.get("checkpoint"):
        raise ValueError("checkpoint: expected the imitation-trained run folder or its training checkpoint (*.pt)")


def check_resume(cfg: DictConfig, out: Path) -> None:
    """A rerun into an existing out_dir continues it only with the same config (``FREE_KEYS`` aside)."""
    stored_path = out / "config.yaml"
    if not stored_path.exists():
        return
    stored = OmegaConf.to_container(OmegaConf.load(stored_path), resolve=True)
    now = OmegaConf.to_container(cfg, resolve=True)
    diff = sorted(k for k in set(stored) | set(now) if k not in FREE_KEYS and stored.get(k) != now.get(k))
    if diff:
        raise ValueError(f"out_dir: {out} holds a DAgger run with other values of {diff}; resume with its config "
                         "(only rounds, progress, eval_workers and num_threads may change) or choose another out_dir")


# ---- stage 1: rollouts into the replay buffer -------------------------------------------------
def round_seed(seed: int, r: int, task: str, setting: str) -> int:
    """The env and stream seed of one task and setting in round ``r``: rounds never replay each other."""
    ss = np.random.SeedSequence([seed, r, zlib.crc32(task.encode()), zlib.crc32(setting.encode())])
    return int(ss.generate_state(1)[0] % (2**31))


def rollout_spec(cfg: DictConfig) -> RolloutSpec:
    kind, workers = resolve_collector(str(cfg.collector), cfg.workers)
    return RolloutSpec(kind=kind, workers=workers, frames_per_batch=int(cfg.frames_per_batch),
                       max_steps=int(cfg.max_steps), episodes=int(cfg.episodes_per_round),
                       schedule=str(cfg.eval.schedule), latency=str(cfg.eval.latency))


def collect_round(cfg: DictConfig, out: Path, r: int, pool: RoundCollectors, weights: dict,
                  plan: dict[str, list[str]]) -> dict:
    """Roll round ``r`` out with ``weights``, label it, and seal its windows in ``round_<r>/labels``;
    returns its summary."""
    from retouch_rl.collectors.expert_mixing import EXPERT_DROVE
    from retouch_rl.envs.task import task_setting_params

    beta, (params, disturbance) = beta_for(cfg, r), curriculum_for(cfg, r)
    tmp = out / f"round_{r}" / f"{fmt.TMP_PREFIX}labels"
    shutil.rmtree(tmp, ignore_errors=True)
    n_jobs = sum(len(s) for s in plan.values())
    buffer = new_buffer(tmp, n_jobs * cfg.episodes_per_round * (cfg.max_steps // HORIZON + 1))
    summary = {"round": r, "beta": beta, "setting_params": params, "disturbance": disturbance.to_dict(), "episodes": {}}

    def store(_worker: int, seg) -> None:
        windows = label_windows(seg, r, beta, EXPERT_DROVE)
        if windows is not None:
            buffer.extend(windows)

    start = time.monotonic()
    for task, settings in plan.items():
        for setting in settings:
            env_cfg = EnvConfig(task=task, setting=setting, render=True, image_size=pool.model.cfg.image_size,
                                expert_labels=True,
                                kwargs={"setting_params": task_setting_params(params, task),
                                        "task_names": pool.model.cfg.task_names, "disturbance": disturbance,
                                        "expert_chunks": True})
            scores = pool.roll(weights, env_cfg, beta, round_seed(int(cfg.seed), r, task, setting), store)
            summary["episodes"][f"{task}/{setting}"] = scores
            print(f"round {r} rollouts {task}/{setting}: beta {beta:.2f}, mean score {np.mean(scores):.3f} over "
                  f"{len(scores)} episodes, {len(buffer)} labelled chunk starts so far", flush=True)
    summary["labels"], summary["seconds"] = len(buffer), time.monotonic() - start
    save_round(buffer, tmp, out / f"round_{r}" / "labels", {"round": r, "beta": beta})
    return summary


# ---- stage 2: finetune --------------------------------------------------------------------------
def finetune_round(cfg: DictConfig, out: Path, r: int, start: Path, dataset) -> Path:
    """Finetune the policy of ``start`` on demos + rounds 1..r; returns the round's final checkpoint."""
    from retouch_rl.collectors.policy_loading import load_training_checkpoint
    from retouch_rl.data.window_sampler import loader_from_config
    from retouch_rl.objectives.policy_loss import ReTouchLoss
    from retouch_rl.recipes.train import export, identity, param_groups
    from retouch_rl.training import distributed as D
    from retouch_rl.training.ema import EMA
    from retouch_rl.training.logging import RunLogger
    from retouch_rl.training.optim import build_optimizer
    from retouch_rl.training.trainer import LoopConfig, Trainer

    run_dir = out / f"round_{r}" / "train"
    seed_everything(int(cfg.seed) + r)
    policy = load_training_checkpoint(start).train()
    n_new = min(max(int(round(cfg.batch_size * cfg.mix.new_fraction)), 1), cfg.batch_size - 1)
    demos = loader_from_config(cfg.data, split="train", dataset=dataset, batch_size=cfg.batch_size - n_new,
                               seed=int(cfg.seed) + r)
    rounds = [load_round(out / f"round_{k}" / "labels")[0] for k in range(1, r + 1)]
    instructions = [dataset.meta.instruction(t) for t in dataset.meta.tasks]
    batches = MixedBatches(demos, rounds, n_new=n_new, round_decay=float(cfg.mix.round_decay),
                           seed=int(cfg.seed) + r, instructions=instructions)
    loss = ReTouchLoss(policy, seed=int(cfg.seed) + r)
    optimizer, scheduler = build_optimizer(param_groups(policy), cfg.optim, int(cfg.steps_per_round))
    ctx = D.init_distributed("cpu")
    ema = EMA(policy, cfg.ema.decay) if cfg.ema.enabled else None
    resolved = OmegaConf.to_container(cfg, resolve=True)
    logger = RunLogger(cfg.logger, run_dir, f"dagger-round-{r}", config=resolved)
    try:
        trainer = Trainer(
            LoopConfig(total_steps=int(cfg.steps_per_round), log_every=int(cfg.log_every),
                       ckpt_every=int(cfg.log_every) * max(1, int(cfg.steps_per_round) // (4 * int(cfg.log_every))),
                       grad_clip=cfg.optim.grad_clip, progress=bool(cfg.progress)),
            model=policy, loss=loss, optimizer=optimizer, scheduler=scheduler, make_batches=batches, ctx=ctx,
            run_dir=run_dir, logger=logger, identity=identity(policy, dataset), ema=ema,
            generators={"loss": loss.generator}, batch_size=int(cfg.batch_size),
            extra_state=lambda: {"config": resolved, "start": str(start)})
        if trainer.last_path.is_file():  # a killed finetune continues step for step
            trainer.resume()
        trainer.run()
        export(policy, ema, run_dir / "policy.safetensors")
    finally:
        logger.close()
    return run_dir / "checkpoints" / "final.pt"


# ---- stage 3: evaluate ----------------------------------------------------------------------------
def evaluate_round(cfg: DictConfig, out: Path, r: int, checkpoint: Path, evaluation: dict[str, list[str]]) -> dict:
    """Scores of ``checkpoint`` at beta = 0 on every evaluation setting, one process per setting."""
    folder = out / f"round_{r}" / "eval"
    todo = [s for s in evaluation if not (folder / s / "scores.json").is_file()]
    size = image_size_of(checkpoint) if todo else 0
    plans = {s: EvalPlan(plan={s: evaluation[s]}, rollouts=int(cfg.eval.rollouts), seed=int(cfg.eval.seed),
                         image_size=size, videos=0, max_steps=int(cfg.max_steps),
                         out_dir=folder / s, setting_params=OmegaConf.to_container(cfg.setting_params)
                         if cfg.get("setting_params") else None) for s in todo}
    if todo:
        with ProcessPoolExecutor(min(len(todo), int(cfg.eval_workers)), mp_context=multiprocessing.get_context("spawn")) as pool:
            jobs = [pool.submit(evaluate_checkpoint, str(checkpoint), cfg.eval.schedule, plans[s], cfg.eval.latency,
                                int(cfg.eval.seed), f"round{r}-{s}") for s in todo]
            for job in jobs:
                job.result()
    return {s: fmt.parse_json(folder / s / "scores.json", "scores")["scores"][s] for s in evaluation}


def image_size_of(checkpoint: Path) -> int:
    from retouch_rl.collectors.policy_loading import load_policy

    return int(load_policy(checkpoint).cfg.image_size)


# ---- results ------------------------------------------------------------------------------------------
def pooled(by_task: dict[str, list[float]]) -> list[float]:
    """One setting's rollout scores over all its tasks (``evaluate_round``'s ``{task: [scores]}``)."""
    return [v for scores in by_task.values() for v in scores]


def summarize(out: Path, scores: dict[int, dict]) -> str:
    """The per-round table (mean score in % with its 95 % bootstrap interval) and the plot."""
    settings = list(scores[0])
    head = ["round", *settings, "mean"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r, row in sorted(scores.items()):
        cells, means = [], []
        for s in settings:
            values = pooled(row[s])
            m, lo, hi = bootstrap_ci(values)
            cells.append(f"{100 * m:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]")
            means.append(m)
        lines.append("| " + " | ".join([str(r), *cells, f"{100 * np.mean(means):.1f}"]) + " |")
    text = "\n".join(lines)
    write_text_atomic(out / "dagger_scores.md", text + "\n")
    plot_rounds(scores, out / "dagger_scores.png")
    return text


def plot_rounds(scores: dict[int, dict], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    rounds = sorted(scores)
    for s in scores[0]:
        stats = [bootstrap_ci(pooled(scores[r][s])) for r in rounds]
        mean = [100 * m for m, _, _ in stats]
        ax.errorbar(rounds, mean, yerr=[[100 * (m - lo) for m, lo, _ in stats], [100 * (hi - m) for m, _, hi in stats]],
                    marker="o", capsize=3, label=s)
        ax.axhline(mean[0], ls=":", lw=0.8, color=ax.lines[-1].get_color())
    ax.set(xlabel="DAgger round (0: the imitation-only checkpoint)", ylabel="score, % (95 % CI)", xticks=rounds)
    ax.legend()
    fig.tight_layout()
    tmp = path.with_name(f"{fmt.TMP_PREFIX}{path.name}")
    fig.savefig(tmp, format="png", dpi=120)
    plt.close(fig)
    tmp.replace(path)
    return path


def update_best(out: Path, scores: dict[int, dict], checkpoints: dict[int, Path]) -> dict:
    """The round with the highest mean over the evaluated settings (ties: the earlier)."""
    means = {r: float(np.mean([np.mean(pooled(row[s])) for s in row])) for r, row in scores.items()}
    best = max(sorted(means), key=lambda r: means[r])
    info = {"round": best, "mean": means[best], "checkpoint": str(checkpoints[best]), "means": means}
    export = checkpoints[best].parent.parent / "policy.safetensors"
    if best > 0 and export.is_dir():
        tmp = out / f"{fmt.TMP_PREFIX}best_policy"
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.copytree(export, tmp)
        with contextlib.suppress(FileNotFoundError):
            shutil.rmtree(out / "best_policy.safetensors")
        tmp.replace(out / "best_policy.safetensors")
    fmt.write_json_atomic(out / "best.json", info, seal=True)
    return info


# ---- the run ------------------------------------------------------------------------------------------
def start_checkpoint(path: str) -> Path:
    """The training checkpoint file of ``checkpoint=`` (a run folder is searched for it)."""
    from retouch_rl.collectors.policy_loading import find_in_run

    p = Path(path)
    if p.is_dir():
        found = find_in_run(p, training=True)
        if found is None:
            raise ValueError(f"checkpoint: folder {str(p)!r} holds no training checkpoint (*.pt); DAgger finetunes "
                             "the HAE too, so it needs the train run, not the deployable export")
        p = found
    if not p.is_file():
        raise ValueError(f"checkpoint: {str(p)!r} does not exist")
    return p


def main(cfg: DictConfig) -> Path:
    from retouch_rl.collectors.policy_loading import load_training_checkpoint
    from retouch_rl.training.data import open_dataset

    check_config(cfg)
    out = resolve_run_dir(cfg, "dagger")
    check_resume(cfg, out)
    start = start_checkpoint(str(cfg.checkpoint))
    model = load_training_checkpoint(start)
    plan, evaluation = rollout_plan(cfg, model.cfg.task_names)
    dataset = open_dataset(cfg.data)
    if tuple(dataset.meta.tasks) != tuple(model.cfg.task_names):
        raise ValueError(f"data.dir: {dataset.root} numbers its tasks {list(dataset.meta.tasks)}, the checkpoint "
                         f"{list(model.cfg.task_names)}; pass the demonstrations the policy was trained on")
    out.mkdir(parents=True, exist_ok=True)
    save_config(cfg, out)
    set_threads(cfg.get("num_threads"))
    checkpoints, scores = {0: start}, {0: evaluate_round(cfg, out, 0, start, evaluation)}
    state_path = out / STATE
    state = fmt.read_json(state_path, "DAgger state") if state_path.exists() else {"rounds": {}}
    pool = RoundCollectors(model, rollout_spec(cfg))  # its collectors start when a round first rolls out
    try:
        run_rounds(cfg, out, pool, plan, evaluation, dataset, checkpoints, scores, state)
    finally:
        pool.shutdown()
    print("\n" + summarize(out, scores))
    write_text_atomic(out / "dagger_rounds.json", json.dumps(state["rounds"], indent=1))
    return out


def run_rounds(cfg: DictConfig, out: Path, pool: RoundCollectors, plan: dict, evaluation: dict, dataset,
               checkpoints: dict[int, Path], scores: dict[int, dict], state: dict) -> None:
    """Rounds 1..R, each stage skipped when its output exists (module docstring)."""
    from retouch_rl.collectors.policy_loading import load_training_checkpoint

    state_path = out / STATE
    for r in range(1, int(cfg.rounds) + 1):
        labels, final = out / f"round_{r}" / "labels", out / f"round_{r}" / "train" / "checkpoints" / "final.pt"
        if not labels.is_dir():
            weights = load_training_checkpoint(checkpoints[r - 1]).state_dict()
            state["rounds"][str(r)] = collect_round(cfg, out, r, pool, weights, plan)
            fmt.write_json_atomic(state_path, state, seal=True)
        if not final.is_file():
            t0 = time.monotonic()
            finetune_round(cfg, out, r, checkpoints[r - 1], dataset)
            state["rounds"].setdefault(str(r), {})["train_seconds"] = time.monotonic() - t0
            fmt.write_json_atomic(state_path, state, seal=True)
        checkpoints[r] = final
        t0 = time.monotonic()
        scores[r] = evaluate_round(cfg, out, r, final, evaluation)
        state["rounds"].setdefault(str(r), {}).setdefault("eval_seconds", time.monotonic() - t0)
        fmt.write_json_atomic(state_path, state, seal=True)
        best = update_best(out, scores, checkpoints)
        print(f"round {r}: " + ", ".join(f"{s} {100 * np.mean(pooled(row)):.1f}"
                                          for s, row in scores[r].items()) + f" (best: round {best['round']})", flush=True)
