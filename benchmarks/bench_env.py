"""Env speed: 50 Hz control steps per second on one core, tactile on [issue 3, Speed].

Replays a recorded expert episode (so the hand makes and holds contact) and reports:
  - control steps/s of the bare simulation (render=False) and with three 96x96 views;
  - the share of step time spent in physics, taxel forces, the rubric and rendering;
  - the TorchRL side: the native batched env against ``SerialEnv`` over the same number of envs.

    python benchmarks/bench_env.py [--task BottleGrasp] [--steps 400] [--num-envs 4] [--parallel]

``--parallel`` adds ``ParallelEnv`` (one process per env; spawn start-up excluded).
"""
from __future__ import annotations

import argparse
import time

import mujoco
import numpy as np
import torch

from retouch_rl.envs import make_env
from retouch_rl.envs.render import MultiViewRenderer
from retouch_rl.envs.sim import TactileHandSim
from retouch_rl.schema import STATE_DIM


def record_expert(task: str, steps: int, seed: int = 0) -> np.ndarray:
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


def profile_sim(task: str, actions: np.ndarray, image_size: int, seed: int = 0) -> dict[str, float]:
    """Seconds spent per part over the replay: physics, taxels, rubric (+bookkeeping), rendering."""
    sim = TactileHandSim(task)
    renderer = MultiViewRenderer(sim.model, image_size)
    sim.reset(seed)
    m, d = sim.model, sim.data
    parts = dict(physics=0.0, taxels=0.0, rubric=0.0, render=0.0)
    off = int(mujoco.mjtDisableBit.mjDSBL_SENSOR)
    for a in actions:
        if sim.termination is not None:
            sim.reset(seed)
        t0 = time.perf_counter()
        d.ctrl[:STATE_DIM] = sim.check_action(a)
        sim.task.before_step(sim)
        m.opt.disableflags |= off
        for k in range(sim.cfg.substeps):
            if k == sim.cfg.substeps - 1:
                m.opt.disableflags &= ~off
            mujoco.mj_step(m, d)
        t1 = time.perf_counter()
        sim.tactile = sim.reader.read(d)
        sim._history.append(sim.tactile)
        t2 = time.perf_counter()
        sim.steps += 1
        sim.status = sim.task.evaluate(sim)
        sim.termination = sim._check_stop()
        t3 = time.perf_counter()
        renderer.render(d)
        t4 = time.perf_counter()
        parts["physics"] += t1 - t0
        parts["taxels"] += t2 - t1
        parts["rubric"] += t3 - t2
        parts["render"] += t4 - t3
    renderer.close()
    return parts


def time_env(env, actions: np.ndarray) -> float:
    """Control steps per second (summed over the batch) of a TorchRL env replaying ``actions``."""
    td = env.reset()
    n = env.batch_size[0] if env.batch_size else 1
    t0 = time.perf_counter()
    for a in actions:
        td["action"] = torch.as_tensor(a).expand(*env.batch_size, STATE_DIM).clone()
        td = env.step_and_maybe_reset(td)[1]
    return n * len(actions) / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="BottleGrasp")
    p.add_argument("--steps", type=int, default=400)
    p.add_argument("--num-envs", type=int, default=4)
    p.add_argument("--image-size", type=int, default=96)
    p.add_argument("--parallel", action="store_true", help="also time ParallelEnv (one process per env)")
    args = p.parse_args()
    torch.set_num_threads(1)
    actions = record_expert(args.task, args.steps)

    parts = profile_sim(args.task, actions, args.image_size)
    sim_only = parts["physics"] + parts["taxels"] + parts["rubric"]
    total = sim_only + parts["render"]
    n = len(actions)
    print(f"\n{args.task}: {n} control steps (10 x 2 ms each), one core, tactile on\n")
    print("| configuration | control steps/s |")
    print("|---|---|")
    print(f"| simulation, render=False | {n / sim_only:.0f} |")
    print(f"| simulation + three {args.image_size}x{args.image_size} views | {n / total:.0f} |")
    print("\n| part | share of a rendered step | us/step |")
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
        return make_env(self.task, render=False)


if __name__ == "__main__":
    main()
