"""Env speed: 50 Hz control steps per second on one core, tactile on, against a baseline commit.

Replays a recorded expert episode of each task (so the hand makes and holds contact) and reports:
  - control steps/s of the simulation (render=False) and with three 96x96 views, for this tree
    and, with ``--baseline REV``, for that git revision in a fresh process (interleaved, medians
    of ``--repeats``), with the ratio from the same run;
  - where a rendered step's time goes: physics, taxel mechanics, the sensor model, the rubric and
    rendering (this tree);
  - the TorchRL side: the native batched env against ``SerialEnv`` over the same number of envs.

    python benchmarks/bench_env.py [--tasks BottleGrasp,CobGrasp] [--steps 300] [--baseline 7fc0180]
                                   [--repeats 3] [--num-envs 4] [--parallel]

``--parallel`` adds ``ParallelEnv`` (one process per env; spawn start-up excluded).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def record_expert(task: str, steps: int, seed: int = 0) -> np.ndarray:
    from retouch_rl.envs.sim import TactileHandSim

    sim = TactileHandSim(task)
    sim.reset(seed)
    actions = []
    while len(actions) < steps:
        if sim.termination is not None:
            sim.reset(seed + len(actions))
        a = sim.expert_action()
        actions.append(a)
        sim.step(a)
    return np.stack(actions)


def replay_rate(task: str, actions: np.ndarray, image_size: int | None, seed: int = 0) -> float:
    """Control steps/s of ``TactileHandSim.step`` replaying ``actions`` (plus three views per step
    with ``image_size``). Only the API every revision has: reset, step, the renderer."""
    from retouch_rl.envs.render import MultiViewRenderer
    from retouch_rl.envs.sim import TactileHandSim

    sim = TactileHandSim(task)
    renderer = MultiViewRenderer(sim.model, image_size) if image_size else None
    sim.reset(seed)
    t0 = time.perf_counter()
    for a in actions:
        if sim.termination is not None:
            sim.reset(seed)
        sim.step(a)
        if renderer is not None:
            renderer.render(sim.data)
    rate = len(actions) / (time.perf_counter() - t0)
    if renderer is not None:
        renderer.close()
    return rate


def measure(tasks: list[str], steps: int, image_size: int) -> dict:
    """``{task: [steps/s without rendering, steps/s with views]}`` for the code on ``sys.path``."""
    out = {}
    for task in tasks:
        actions = record_expert(task, steps)
        out[task] = [replay_rate(task, actions, None), replay_rate(task, actions, image_size)]
    return out


def measure_in(tree: str | None, tasks: list[str], steps: int, image_size: int) -> dict:
    """``measure`` in a fresh process importing ``retouch_rl`` from ``tree`` (None: this tree)."""
    env = dict(os.environ)
    if tree is not None:
        env["PYTHONPATH"] = tree
        env["NUMBA_CACHE_DIR"] = str(Path(tree) / ".numba")
    cmd = [sys.executable, __file__, "--measure", ",".join(tasks), "--steps", str(steps), "--image-size", str(image_size)]
    res = subprocess.run(cmd, env=env, cwd=tree or os.getcwd(), capture_output=True, text=True, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def checkout(rev: str) -> str:
    """A temporary copy of the repository's files at ``rev``."""
    root = subprocess.run(["git", "rev-parse", "--show-toplevel"], capture_output=True, text=True, check=True,
                          cwd=Path(__file__).parent).stdout.strip()
    tmp = tempfile.mkdtemp(prefix="bench_env_base_")
    archive = subprocess.run(["git", "archive", rev], cwd=root, capture_output=True, check=True).stdout
    subprocess.run(["tar", "-x", "-C", tmp], input=archive, check=True)
    return tmp


def profile_parts(task: str, actions: np.ndarray, image_size: int, seed: int = 0) -> dict[str, float]:
    """Seconds spent per part of a rendered step over the replay (this tree)."""
    from retouch_rl.envs.render import MultiViewRenderer
    from retouch_rl.envs.sim import TactileHandSim

    sim = TactileHandSim(task)
    renderer = MultiViewRenderer(sim.model, image_size)
    parts = dict(taxels=0.0, sensor=0.0, rubric=0.0)

    def timed(name, fn):
        def run(*a, **kw):
            t = time.perf_counter()
            out = fn(*a, **kw)
            parts[name] += time.perf_counter() - t
            return out
        return run

    sim.reader.read = timed("taxels", sim.reader.read)
    sim.sensor._report = timed("sensor", sim.sensor._report)
    sim.task.evaluate = timed("rubric", sim.task.evaluate)
    sim.reset(seed)
    step = render = 0.0
    for a in actions:
        if sim.termination is not None:
            sim.reset(seed)
        t0 = time.perf_counter()
        sim.step(a)
        t1 = time.perf_counter()
        renderer.render(sim.data)
        step += t1 - t0
        render += time.perf_counter() - t1
    renderer.close()
    parts["physics and bookkeeping"] = step - sum(parts.values())
    parts["render"] = render
    return parts


def time_env(env, actions: np.ndarray) -> float:
    """Control steps per second (summed over the batch) of a TorchRL env replaying ``actions``."""
    import torch

    from retouch_rl.schema import STATE_DIM

    td = env.reset()
    n = env.batch_size[0] if env.batch_size else 1
    t0 = time.perf_counter()
    for a in actions:
        td["action"] = torch.as_tensor(a).expand(*env.batch_size, STATE_DIM).clone()
        td = env.step_and_maybe_reset(td)[1]
    return n * len(actions) / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", default="all", help="comma list, or all")
    p.add_argument("--task", default="BottleGrasp", help="the task of the part profile and the TorchRL rows")
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--baseline", default=None, help="a git revision to compare with (e.g. 7fc0180)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--num-envs", type=int, default=4)
    p.add_argument("--image-size", type=int, default=96)
    p.add_argument("--parallel", action="store_true", help="also time ParallelEnv (one process per env)")
    p.add_argument("--measure", default=None, help=argparse.SUPPRESS)  # child mode: print measure() as JSON
    args = p.parse_args()
    import torch

    torch.set_num_threads(1)
    if args.measure:
        print(json.dumps(measure(args.measure.split(","), args.steps, args.image_size)))
        return
    from retouch_rl.envs import TASKS, make_env

    tasks = list(TASKS) if args.tasks == "all" else args.tasks.split(",")
    trees = {"this tree": None}
    if args.baseline:
        trees[f"baseline {args.baseline}"] = checkout(args.baseline)
    runs: dict[str, list[dict]] = {name: [] for name in trees}
    for _ in range(args.repeats):  # interleaved, so a burst of load hits both alike
        for name, tree in trees.items():
            runs[name].append(measure_in(tree, tasks, args.steps, args.image_size))
    med = {name: {t: np.median([r[t] for r in rs], 0) for t in tasks} for name, rs in runs.items()}
    s = args.image_size
    print(f"\ncontrol steps/s, one core, tactile on, {args.steps} replayed expert steps, median of {args.repeats}\n")
    head = " | ".join(f"{n}: render=False | {n}: 3 x {s}px" for n in trees)
    print(f"| task | {head} |" + (" ratio render=False | ratio rendered |" if args.baseline else ""))
    print("|---" * (1 + 2 * len(trees) + (2 if args.baseline else 0)) + "|")
    for t in tasks:
        cells = " | ".join(f"{med[n][t][0]:.0f} | {med[n][t][1]:.0f}" for n in trees)
        ratio = ""
        if args.baseline:
            base = med[f"baseline {args.baseline}"][t]
            ratio = f" {med['this tree'][t][0] / base[0]:.2f} | {med['this tree'][t][1] / base[1]:.2f} |"
        print(f"| {t} | {cells} |{ratio}")

    actions = record_expert(args.task, args.steps)
    parts = profile_parts(args.task, actions, s)
    total, n = sum(parts.values()), len(actions)
    print(f"\n{args.task} (this tree): where a rendered step's time goes\n")
    print("| part | share | us/step |")
    print("|---|---|---|")
    for k, v in parts.items():
        print(f"| {k} | {100 * v / total:.1f} % | {1e6 * v / n:.0f} |")

    from torchrl.envs import SerialEnv

    k = args.num_envs
    native = make_env(args.task, num_envs=k, render=False)
    serial = SerialEnv(k, lambda: make_env(args.task, render=False))
    short = actions[: max(50, n // 4)]
    r_native, r_serial = time_env(native, short), time_env(serial, short)
    single = time_env(make_env(args.task, render=False), short)
    print(f"\n| TorchRL env ({k} envs, render=False) | env steps/s |")
    print("|---|---|")
    print(f"| make_env(num_envs=1) | {single:.0f} |")
    print(f"| make_env(num_envs={k}) native batch | {r_native:.0f} |")
    print(f"| SerialEnv({k}) of make_env | {r_serial:.0f} |")
    if args.parallel:
        from torchrl.envs import ParallelEnv

        parallel = ParallelEnv(k, _ParallelFactory(args.task))
        print(f"| ParallelEnv({k}) of make_env | {time_env(parallel, short):.0f} |")
        parallel.close()
    print(f"\nnative / SerialEnv speed ratio (same run): {r_native / r_serial:.2f}")
    native.close()
    serial.close()


class _ParallelFactory:
    """A picklable env factory for ParallelEnv's spawned workers."""

    def __init__(self, task: str):
        self.task = task

    def __call__(self):
        from retouch_rl.envs import make_env

        return make_env(self.task, render=False)


if __name__ == "__main__":
    main()
