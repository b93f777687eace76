"""Regenerate the paper's three tables in simulation: shared demos and TPE, a policy per method, rubric rollouts, probes.

``retouch-rl benchmark suite=<smoke|quick|full> [methods=...] [tasks=...] [seeds=...] [launcher=local|ray]``

1. ``demos``: scripted-expert demonstrations of the suite's tasks, once for every method;
2. ``tpe``: stage 1 of the Tactile-Patch Encoder on them, once;
3. ``train/<variant>/seed<s>``: one multi-task policy per trained variant and seed (per task for
   methods trained per task); methods that differ only in their schedule share the checkpoint;
4. ``eval/<method>/seed<s>/<setting>/<task>``: ``rollouts`` seeded rubric rollouts, the same
   reset seeds for every method;
5. ``probe/<probe>/seed<s>/<setting>/<task>``: ReTouch under each reliance probe;
6. after the first seed of every method, ``full`` and the strongest baseline are trained and
   evaluated on ``ci_seeds`` too, for the seed intervals.

Each step is a cell (``retouch_rl.benchmark.cells``): finished cells are never repeated, a killed
run resumes by rerunning the command. ``results/<suite>/`` gets the tables (Markdown, CSV, plots)
beside the paper's numbers, and every cell's config, seed and commit.
"""
from __future__ import annotations

import math
import time
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from retouch_rl.benchmark import report
from retouch_rl.benchmark import tables as T
from retouch_rl.benchmark.cells import Cell, Plan, cell_out, marker
from retouch_rl.benchmark.launcher import LAUNCHERS, run_local, run_ray
from retouch_rl.benchmark.methods import EXECUTION_ROWS, METHODS, REFERENCE, Method, baselines, resolve_methods

SUITE_KEYS = ("name", "tasks", "settings", "setting_params", "episodes", "image_size", "patch_size", "model", "optim",
              "collect_workers", "tpe_steps", "train_steps", "policy_steps", "batch_size", "task_weights", "freeze_tpe_steps", "ema", "augment", "seeds", "ci_seeds",
              "rollouts", "max_steps", "eval_seed", "latency", "probes", "probe_settings", "probe_tasks", "execution_settings", "execution_tasks",
              "num_threads")


# ---- configuration ------------------------------------------------------------------------------
def check_config(cfg: DictConfig) -> dict:
    """The run as plain data (the suite with ``tasks``/``seeds`` overridden), checked before anything runs."""
    from retouch_rl.collectors.builders import resolve_collector
    from retouch_rl.collectors.evaluation import resolve_settings, resolve_tasks
    from retouch_rl.collectors.latency import LatencyConfig
    from retouch_rl.envs import SETTINGS, TASKS
    from retouch_rl.training.runtime import check_choice, check_int

    missing = [k for k in SUITE_KEYS if k not in cfg.suite]
    if missing:
        raise ValueError(f"suite: missing key(s) {missing} (configs/suite/<name>.yaml needs {', '.join(SUITE_KEYS)})")
    s = OmegaConf.to_container(cfg.suite, resolve=True)
    for key in ("tasks", "seeds"):
        if cfg.get(key) is not None:
            s[key] = OmegaConf.to_object(cfg[key]) if OmegaConf.is_list(cfg[key]) else str(cfg[key]).split(",")
    s["tasks"] = resolve_tasks(s["tasks"], TASKS)
    # A suite lists the paper's settings; each task runs those it has, a name no task has is a typo.
    resolve_settings(s["settings"], list(TASKS), SETTINGS)
    s["settings"] = resolve_settings([x for x in s["settings"] if any(x in SETTINGS[t] for t in s["tasks"])],
                                     s["tasks"], SETTINGS)
    if "standard" not in s["settings"]:
        raise ValueError("suite.settings: must include standard (the main and ablation tables)")
    for key in ("seeds", "ci_seeds"):
        if not s[key] or any(isinstance(x, bool) or not isinstance(x, int) or x < 0 for x in s[key]):
            raise ValueError(f"{key}: expected a non-empty list of integer seeds >= 0, got {s[key]!r}")
    for key, minimum in (("episodes", 2), ("collect_workers", 1), ("image_size", 16), ("tpe_steps", 1),
                         ("train_steps", 1), ("batch_size", 1), ("freeze_tpe_steps", 0), ("rollouts", 1),
                         ("eval_seed", 0), ("num_threads", 1)):
        check_int(cfg, f"suite.{key}", minimum)
    for key in ("ema", "augment"):
        if not isinstance(s[key], bool):
            raise ValueError(f"suite.{key}: expected true or false, got {s[key]!r}")
    _check_max_steps(s)
    _check_policy_steps(s)
    check_int(cfg, "workers", 1)
    check_int(cfg, "ray.num_cpus", 1)
    check_choice(cfg, "launcher", LAUNCHERS)
    s["collector"], s["collector_workers"] = resolve_collector(str(cfg.eval.collector), cfg.eval.workers)
    LatencyConfig.preset(str(s["latency"]))
    _check_probes(s)
    _check_execution(s)
    s["methods"] = [m.name for m in resolve_methods(OmegaConf.to_object(cfg.methods) if OmegaConf.is_list(cfg.methods)
                                                    else str(cfg.methods))]
    check_stages(s)
    return s


def check_stages(s: dict) -> None:
    """Each stage's command line through that recipe's own ``check_config``, for every trained
    variant: a bad model preset or optimizer fails now, not after the demos are collected."""
    import importlib

    from hydra.errors import HydraException

    from retouch_rl.recipes.quickstart import compose

    plan = plan_cells(s, Path("work"), {m: s["seeds"][:1] for m in s["methods"]})
    for cell in plan.cells.values():
        if cell.stage in ("demos", "eval", "probe") or (cell.stage == "train" and not cell.name.endswith(
                f"seed{s['seeds'][0]}")):
            continue
        recipe = {"tpe": "pretrain_tpe", "train": "train"}[cell.stage]
        try:
            importlib.import_module(f"retouch_rl.recipes.{recipe}").check_config(compose(recipe, stage_command(cell, Path("work"))))
        except (ValueError, HydraException) as err:  # Hydra's own message lists the valid options over lines
            reason = " ".join(str(err).split("Config search path")[0].split())
            raise ValueError(f"suite: the {cell.name} stage refuses its config: {reason}") from err


def _check_max_steps(s: dict) -> None:
    """``max_steps``: null (the task's timeout), one cap, or a cap per task ({ButtonPress: 300, ...})."""
    value = s["max_steps"]
    caps = value if isinstance(value, dict) else {t: value for t in s["tasks"]}
    bad = {t: v for t, v in caps.items() if t not in s["tasks"] or not (v is None or (type(v) is int and v >= 1))}
    if bad:
        raise ValueError(f"suite.max_steps: expected null, an integer >= 1 or {{task: integer >= 1}} over the suite's "
                         f"tasks {s['tasks']}, got {bad}")
    s["max_steps"] = {t: caps.get(t) for t in s["tasks"]}


def _check_policy_steps(s: dict) -> None:
    """``policy_steps``: null, or training steps per policy family in place of ``train_steps``
    ({rdp: 6000}): a family whose step is cheaper gets its own budget, named in the table's config."""
    from retouch_rl.recipes.train import FAMILIES

    steps = s["policy_steps"] or {}
    bad = {k: v for k, v in steps.items() if k not in FAMILIES or type(v) is not int or v < 1} \
        if isinstance(steps, dict) else steps
    if bad:
        raise ValueError(f"suite.policy_steps: expected null or {{family: integer >= 1}} over the families "
                         f"{list(FAMILIES)}, got {bad or steps!r}")
    s["policy_steps"] = dict(steps)


def _check_probes(s: dict) -> None:
    from retouch_rl.collectors.reliance_probes import PROBES

    bad = [p for p in s["probes"] or [] if p not in PROBES]
    if bad:
        raise ValueError(f"suite.probes: unknown probe(s) {bad}; valid: {', '.join(PROBES)}")
    off = [x for x in s["probe_settings"] or [] if x not in s["settings"]]
    if off:
        raise ValueError(f"suite.probe_settings: {off} not among the evaluated settings {list(s['settings'])}")
    s["probe_tasks"] = s["tasks"] if s["probe_tasks"] is None else [t for t in s["probe_tasks"] if t in s["tasks"]]


def _check_execution(s: dict) -> None:
    """Where the execution baselines run: ``s["execution"]`` ``{setting: [tasks]}``, the evaluated
    settings' tasks among ``execution_tasks`` (null: the suite's tasks)."""
    tasks = s["tasks"] if s["execution_tasks"] is None else list(s["execution_tasks"])
    off = [t for t in tasks if t not in s["tasks"]]
    if off:
        raise ValueError(f"suite.execution_tasks: {off} not among the suite's tasks {s['tasks']}")
    off = [x for x in s["execution_settings"] or [] if x not in s["settings"]]
    if off:
        raise ValueError(f"suite.execution_settings: {off} not among the evaluated settings {list(s['settings'])}")
    plan = {x: [t for t in s["settings"][x] if t in tasks] for x in s["execution_settings"] or []}
    s["execution"] = {x: ts for x, ts in plan.items() if ts}


def folders(cfg: DictConfig, s: dict) -> tuple[Path, Path]:
    work = Path(cfg.work_dir) if cfg.get("work_dir") else Path("runs") / "benchmark" / s["name"]
    results = Path(cfg.results_dir) if cfg.get("results_dir") else Path("results") / s["name"]
    return work, results


# ---- the plan -----------------------------------------------------------------------------------
def model_overrides(s: dict, seed: int) -> list[str]:
    return [f"seed={seed}", "logger=none", "progress=false", f"model={s['model']}", f"model.image_size={s['image_size']}",
            f"num_threads={s['num_threads']}", *([f"model.patch_size={s['patch_size']}"] if s["patch_size"] else [])]


def loop_overrides(steps: int, keep_best: bool = False) -> list[str]:
    """Logging and checkpoints of a training cell: a kill loses at most a quarter of its steps.
    ``keep_best`` (a family that deploys its lowest validation loss): an evaluation at every checkpoint."""
    log = math.gcd(10, steps)
    ckpt = max(log, steps // 4 // log * log)
    return [f"steps={steps}", f"log_every={log}", f"ckpt_every={ckpt}", f"eval_every={ckpt if keep_best else steps}"]


def uses_tpe(m: Method) -> bool:
    from retouch_rl.modules.configuration import VARIANTS

    return m.policy == "retouch" and VARIANTS[m.variant].tactile == "tpe"


def train_cell_name(m: Method, seed: int, task: str | None) -> str:
    return f"train/{m.trained}/{task}/seed{seed}" if task else f"train/{m.trained}/seed{seed}"


def plan_cells(s: dict, work: Path, seeds_of: dict[str, list[int]]) -> Plan:
    """Every cell of the run for ``seeds_of[method]`` training seeds, in dependency order."""
    plan = Plan()
    demos = plan.add(Cell("demos", "demos", {"tasks": s["tasks"], "episodes": s["episodes"], "image_size": s["image_size"],
                                             "setting_params": s["setting_params"], "seed": s["eval_seed"],
                                             "workers": s["collect_workers"]}, cpus=s["collect_workers"]))
    tpe = plan.add(Cell("tpe", "tpe", {"steps": s["tpe_steps"], "overrides": model_overrides(s, s["eval_seed"])},
                        deps=(demos.name,), cpus=s["num_threads"]))
    for name, seeds in seeds_of.items():
        m = METHODS[name]
        for seed in seeds:
            for task in s["tasks"] if m.training == "per_task" else [None]:
                train = train_cell_name(m, seed, task)
                if train not in plan.cells:
                    plan.add(Cell(train, "train", {
                        "variant": m.variant, **({} if m.policy == "retouch" else {"policy": m.policy}),
                        "tasks": [task] if task else None, "steps": s["policy_steps"].get(m.policy, s["train_steps"]),
                        "batch_size": s["batch_size"], "task_weights": s["task_weights"], "optim": s["optim"], "ema": s["ema"], "augment": s["augment"],
                        "freeze_tpe_steps": s["freeze_tpe_steps"] if uses_tpe(m) else 0,
                        "tpe_init": uses_tpe(m), "overrides": model_overrides(s, seed)},
                        deps=(demos.name, *([tpe.name] if uses_tpe(m) else [])), cpus=s["num_threads"]))
            for setting, tasks in eval_settings(s, m).items():
                for task in tasks:
                    train = train_cell_name(m, seed, task if m.training == "per_task" else None)
                    plan.add(eval_cell(s, m, seed, train, setting, task))
                    if (name == REFERENCE and seed == seeds_of[REFERENCE][0] and setting in (s["probe_settings"] or [])
                            and task in s["probe_tasks"]):
                        for probe in s["probes"] or []:
                            plan.add(eval_cell(s, m, seed, train, setting, task, probe=probe))
    return plan


def eval_settings(s: dict, m: Method) -> dict[str, list[str]]:
    """Where a method is evaluated: the main table's methods on every setting (the challenging
    table is theirs), the ablations on the standard setting (as the paper's table), the execution
    baselines on the suite's ``execution`` cells; ``nonblocking`` and ``no_intra_chunk``, rows of the
    execution table too, on both."""
    if m.table == "execution":
        return s["execution"]
    if m.table == "main":
        return s["settings"]
    where = {"standard": list(s["settings"]["standard"])}
    for setting, tasks in (s["execution"].items() if m.name in EXECUTION_ROWS else ()):
        where[setting] = list(dict.fromkeys([*where.get(setting, []), *tasks]))
    return where


def eval_cell(s: dict, m: Method, seed: int, train: str, setting: str, task: str, probe: str | None = None) -> Cell:
    """``eval/<method>/seed<s>/<setting>/<task>``, or ``probe/<probe>/...`` for the method under a probe."""
    params = (s["setting_params"] or {}).get(task)
    name = f"{'probe/' + probe if probe else 'eval/' + m.name}/seed{seed}/{setting}/{task}"
    return Cell(name, "probe" if probe else "eval", {
        "method": m.name, "train_seed": seed, "checkpoint": train, "schedule": m.schedule, "setting": setting,
        "task": task, "probe": probe,
        "rollouts": s["rollouts"], "max_steps": s["max_steps"][task], "seed": s["eval_seed"], "latency": s["latency"],
        "image_size": s["image_size"], "setting_params": params,
        # Collector rollouts are seeded per worker, so they are part of what decides the scores.
        **({"collector": s["collector"], "workers": s["collector_workers"]} if s["collector"] != "single" else {})},
        deps=(train,), cpus=s["collector_workers"])


# ---- running one cell -----------------------------------------------------------------------------
def run_cell(cell: Cell, work: Path) -> None:
    """What a cell does, by its stage (the launcher calls this here, in a worker process or in a Ray task)."""
    {"demos": run_demos, "tpe": run_tpe, "train": run_train, "eval": run_eval, "probe": run_eval}[cell.stage](cell, work)


def run_demos(cell: Cell, work: Path) -> None:
    from retouch_rl.recipes.quickstart import hydra_value, run_stage

    spec = cell.spec
    for task in spec["tasks"]:  # collect resumes a dataset folder up to `episodes`, task by task
        params = (spec["setting_params"] or {}).get(task)
        run_stage("collect", [f"task={task}", f"episodes={spec['episodes']}", f"out_dir={cell.out(work)}",
                              f"image_size={spec['image_size']}", f"seed={spec['seed']}", "progress=false",
                              f"workers={spec['workers']}",
                              f"setting_params={hydra_value(params)}"])


def _resume(out: Path) -> list[str]:
    """A killed training cell continues step for step from its last checkpoint."""
    return ["resume=true"] if (out / "checkpoints" / "last.pt").is_file() else []


def stage_command(cell: Cell, work: Path) -> list[str]:
    """The overrides of a ``tpe`` or ``train`` cell's recipe (``pretrain_tpe``, ``train``)."""
    from retouch_rl.recipes.quickstart import hydra_value

    spec, data = cell.spec, f"data.dir={cell_out(work, 'demos')}"
    common = [data, f"out_dir={cell.out(work)}", *loop_overrides(spec["steps"], keep_best="policy" in spec),
              *spec["overrides"]]
    if cell.stage == "tpe":
        return common
    tpe = cell_out(work, "tpe") / "encoder.safetensors"
    return [*common, *([f"policy={spec['policy']}"] if "policy" in spec else []), f"variant={spec['variant']}",
            f"tasks={hydra_value(spec['tasks'])}",
            f"batch_size={spec['batch_size']}", f"data.task_weights={hydra_value(spec['task_weights'])}",
            f"optim={spec['optim']}", f"freeze_tpe_steps={spec['freeze_tpe_steps']}",
            f"ema.enabled={str(spec['ema']).lower()}", f"data.augment.enabled={str(spec['augment']).lower()}",
            *([f"tpe_init={tpe}"] if spec["tpe_init"] else [])]


def run_tpe(cell: Cell, work: Path) -> None:
    from retouch_rl.recipes.quickstart import run_stage

    run_stage("pretrain_tpe", [*stage_command(cell, work), *_resume(cell.out(work))])


def run_train(cell: Cell, work: Path) -> None:
    from retouch_rl.recipes.quickstart import run_stage

    run_stage("train", [*stage_command(cell, work), *_resume(cell.out(work))])


def run_eval(cell: Cell, work: Path) -> None:
    from retouch_rl.collectors.deployment import policy_maker
    from retouch_rl.collectors.evaluation import EvalPlan, evaluate
    from retouch_rl.collectors.latency import LatencyConfig
    from retouch_rl.collectors.policy_loading import load_policy

    spec = cell.spec
    model = load_policy(cell_out(work, spec["checkpoint"]) / "policy.safetensors")
    make = policy_maker(model, spec["schedule"], latency=LatencyConfig.preset(spec["latency"]), seed=spec["seed"])
    if spec["probe"]:
        from retouch_rl.collectors.reliance_probes import probed_factory

        make = probed_factory(make, spec["probe"])
    plan = EvalPlan(plan={spec["setting"]: [spec["task"]]}, rollouts=spec["rollouts"], seed=spec["seed"],
                    image_size=spec["image_size"], videos=0, max_steps=spec["max_steps"], out_dir=cell.out(work),
                    setting_params={spec["task"]: spec["setting_params"]} if spec["setting_params"] else None,
                    collector=spec.get("collector", "single"), workers=spec.get("workers", 1))
    evaluate(make, plan, label=cell.name)


# ---- results ------------------------------------------------------------------------------------
def gather(plan: Plan, work: Path, stage: str) -> dict:
    """``{method or probe: {seed: {setting: {task: [scores]}}}}`` of the finished cells of ``stage``."""
    from retouch_rl.data import format as fmt

    out: dict = {}
    for c in plan.cells.values():
        path = c.out(work) / "scores.json"
        if c.stage != stage or not path.is_file() or not (c.folder(work) / "cell.json").is_file():
            continue
        key, seed = c.spec["probe"] or c.spec["method"], c.spec["train_seed"]
        scores = fmt.parse_json(path, "evaluation scores")["scores"]
        out.setdefault(key, {}).setdefault(seed, {}).setdefault(c.spec["setting"], {}).update(scores[c.spec["setting"]])
    return out


def gather_metrics(plan: Plan, work: Path, seed_of: dict[str, int]) -> dict:
    """``{method: {setting: {task: [per-rollout contact metrics]}}}`` of each method's first seed."""
    from retouch_rl.data import format as fmt

    out: dict = {}
    for c in plan.cells.values():
        path = c.out(work) / "metrics.json"
        if c.stage != "eval" or c.spec["train_seed"] != seed_of.get(c.spec["method"]) or not path.is_file() or not (c.folder(work) / "cell.json").is_file():
            continue
        rows = fmt.parse_json(path, "contact metrics")["rollouts"][c.spec["setting"]][c.spec["task"]]
        out.setdefault(c.spec["method"], {}).setdefault(c.spec["setting"], {})[c.spec["task"]] = rows
    return out


def strongest_baseline(results: dict, methods: list[Method], s: dict) -> str | None:
    """The baseline with the highest standard macro average on its first seed (ties: the listed order)."""
    tasks = s["settings"]["standard"]
    best, name = -1.0, None
    for m in baselines(methods):
        row = T.row(results, m.name, "standard") if m.name in results else {}
        if row:
            first = min(row)
            macro = T.estimate({first: row[first]}, tasks).mean
            if macro > best:
                best, name = macro, m.name
    return name


def build_tables(results: dict, probes: dict, methods: list[Method], s: dict) -> list[T.Table]:
    names = [m.name for m in methods]
    main = [n for n in names if METHODS[n].table == "main"]
    ablation = [REFERENCE, *(n for n in names if METHODS[n].table == "ablation")]
    out = [T.score_table(results, main, "main", T.columns(results, lambda x: x == "standard"), "paper_standard")]
    hard = T.columns(results, lambda x: x != "standard")
    if hard:
        out.append(T.score_table(results, main, "challenging", hard, "paper_challenging"))
    out.append(T.score_table(results, ablation, "ablation", T.columns(results, lambda x: x == "standard"),
                             "paper_standard"))
    execution = [n for n in EXECUTION_ROWS if n in names]
    if any(METHODS[n].table == "execution" for n in execution) and REFERENCE in results:
        # One checkpoint under every schedule: the first seed of full, which all of these share.
        seed = min(results[REFERENCE])
        first = {n: {seed: results[n][seed]} for n in execution if seed in results.get(n, {})}
        cols = [(x, t) for x, ts in s["execution"].items() for t in ts]
        out.append(T.score_table(first, execution, "execution", cols, "paper_standard"))
    if probes and REFERENCE in results:
        base = results[REFERENCE]
        for setting in s["probe_settings"] or []:
            tasks = [t for t in s["settings"][setting] if t in s["probe_tasks"]]
            if not tasks:
                continue
            seed = min(base)
            out.append(T.reliance_table({seed: base[seed][setting]},
                                        {p: {seed: r[seed][setting]} for p, r in probes.items() if seed in r},
                                        tasks))
    return out


def write_results(cfg: DictConfig, s: dict, plan: Plan, work: Path, results_dir: Path, note: str) -> list[T.Table]:
    methods = [METHODS[n] for n in s["methods"]]
    results, probes = gather(plan, work, "eval"), gather(plan, work, "probe")
    tables = build_tables(results, probes, methods, s)
    tables.append(T.contact_table(gather_metrics(plan, work, {m: min(r) for m, r in results.items()})))
    header = (f"# retouch-rl benchmark, suite `{s['name']}`\n\nSimulation, not the paper's real robot: the paper's "
              f"numbers are printed beside ours for reference only. {note}\n"
              f"Intervals: 95 % percentile bootstrap over rollouts (and training seeds where a method has several); "
              f"deltas are paired over the same reset seeds.\n")
    report.write_tables(tables, results_dir, header)
    for t in tables:
        if t.name != "contact":  # no intervals to draw
            report.plot_table(t, results_dir / f"{t.name}.png")
    markers = {c.name: marker(c, work) for c in plan.cells.values() if (c.folder(work) / "cell.json").is_file()}
    report.write_provenance(markers, OmegaConf.to_yaml(cfg, resolve=True), results_dir)
    return tables


def launch(cfg: DictConfig, cells: list[Cell], work: Path) -> None:
    if not cells or cfg.get("report_only"):
        return
    print(f"benchmark: {len(cells)} cell(s) to run: " + ", ".join(c.name for c in cells[:6])
          + (" ..." if len(cells) > 6 else ""), flush=True)
    if cfg.launcher == "ray":
        run_ray(cells, run_cell, work, cfg.ray.address, int(cfg.ray.num_cpus), log_to_driver=bool(cfg.ray.log_to_driver))
    else:
        run_local(cells, run_cell, work, int(cfg.workers))


def main(cfg: DictConfig) -> Path:
    s = check_config(cfg)
    work, results_dir = folders(cfg, s)
    start = time.monotonic()
    seeds_of = {m: list(s["seeds"]) for m in s["methods"]}
    launch(cfg, plan_cells(s, work, seeds_of).todo(work), work)  # every method's first seeds
    first = gather(plan_cells(s, work, seeds_of), work, "eval")
    strongest = strongest_baseline(first, [METHODS[n] for n in s["methods"]], s)
    for name in filter(None, (REFERENCE, strongest)):
        seeds_of[name] = list(dict.fromkeys([*s["seeds"], *s["ci_seeds"]]))
    plan = plan_cells(s, work, seeds_of)
    launch(cfg, plan.todo(work), work)  # the seed intervals of full and the strongest baseline
    note = f"Strongest baseline (first seed, standard): {strongest or 'none run'}; seeds {seeds_of}."
    todo = plan.todo(work)
    if todo:  # report_only=true, on a run still under way
        if REFERENCE not in first:
            raise ValueError(f"report_only: no evaluation of {REFERENCE} has finished in {work} yet; nothing to tabulate")
        note += (f" Partial: {len(plan.cells) - len(todo)} of {len(plan.cells)} cells finished; the rest "
                 f"({', '.join(c.name for c in todo[:4])}{' ...' if len(todo) > 4 else ''}) are still to run.")
    tables = write_results(cfg, s, plan, work, results_dir, note)
    for t in tables:
        print(f"\n{report.TITLES.get(t.name, t.name)}\n{t.markdown()}")
    print(f"\nbenchmark {s['name']}: {len(plan.cells)} cells, {time.monotonic() - start:.0f} s this run")
    return results_dir
