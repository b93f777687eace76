"""What DAgger's labels cost: env steps with and without the counterfactual expert chunk, one core.

Rolls the scripted expert through the TorchRL env of each task (three views at ``--image-size``,
``expert_labels=True``), once plain and once with ``expert_chunks=True`` (every 16th step deep-copies
the simulation, calms the copy and runs the expert 16 steps in it: ``envs/counterfactual.py``),
interleaved over ``--repeats``, and prints ms per env step, the ratio from the same run, and ms per
label (the copy and the 16 counterfactual steps).

    python benchmarks/bench_dagger.py [--tasks BottleGrasp,ButtonPress] [--steps 320] [--repeats 3] [--image-size 64]
"""
from __future__ import annotations

import argparse
import copy
import time

import numpy as np
import torch


def env_ms_per_step(task: str, setting: str, steps: int, image_size: int, chunks: bool) -> float:
    from retouch_rl.envs import expert_policy, make_env

    env = make_env(task, setting, image_size=image_size, seed=0, expert_labels=True, expert_chunks=chunks)
    policy = expert_policy()
    env.rollout(16, policy)  # warm-up: renderer, numba kernels
    t0 = time.perf_counter()
    done = 0
    while done < steps:
        done += env.rollout(steps - done, policy, break_when_any_done=True).numel()
    ms = 1e3 * (time.perf_counter() - t0) / steps
    env.close()
    return ms


def label_ms(task: str, setting: str, labels: int = 20) -> tuple[float, float]:
    """(deep copy ms, whole label ms) at states along an expert episode."""
    from retouch_rl.envs.counterfactual import expert_chunk
    from retouch_rl.envs.sim import TactileHandSim

    sim = TactileHandSim(task, setting)
    sim.reset(0)
    copies, whole = [], []
    for _ in range(labels):
        for _ in range(16):
            if sim.termination is not None:
                sim.reset(len(whole))
            sim.step(sim.expert_action())
        t0 = time.perf_counter()
        copy.deepcopy(sim)
        t1 = time.perf_counter()
        expert_chunk(sim)
        t2 = time.perf_counter()
        copies.append(t1 - t0)
        whole.append(t2 - t1)
    return 1e3 * float(np.median(copies)), 1e3 * float(np.median(whole))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", default="BottleGrasp,ButtonPress")
    ap.add_argument("--steps", type=int, default=320)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--image-size", type=int, default=64)
    args = ap.parse_args()
    torch.set_num_threads(1)
    rows = []
    for task in args.tasks.split(","):
        setting = "pull" if task == "BottleGrasp" else "standard"
        plain, labelled = [], []
        for _ in range(args.repeats):
            plain.append(env_ms_per_step(task, setting, args.steps, args.image_size, False))
            labelled.append(env_ms_per_step(task, setting, args.steps, args.image_size, True))
        copy_ms, label = label_ms(task, setting)
        rows.append((f"{task}/{setting}", np.median(plain), np.median(labelled), copy_ms, label))
    print(f"\nenv step with three {args.image_size} px views, the expert driving, medians of {args.repeats} (ms)\n")
    print("| task/setting | plain ms/step | with labels ms/step | labelled/plain | deep copy ms | one label ms |")
    print("|---|---|---|---|---|---|")
    for name, p, lab, c, one in rows:
        print(f"| {name} | {p:.2f} | {lab:.2f} | {lab / p:.2f} | {c:.2f} | {one:.1f} |")


if __name__ == "__main__":
    main()
