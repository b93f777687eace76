"""Training throughput beside another job: does `retouch-rl train` hold its share of the cores?

Each row trains the `small` preset for a few steps in a fresh process (`bench_train.py --one`),
once alone and once beside a competitor: one normal-priority, single-threaded process rendering
expert rollouts (what a rendered `evaluate` does). The ratio is loaded / alone steps/s, from the
same run. Rows vary the torch threads and the OpenMP wait policy the child starts with: unset
(libgomp spins at its barriers for a while before it sleeps), PASSIVE (it sleeps at once: what
`import retouch_rl` sets when torch is not loaded yet) and ACTIVE (it only spins). The child
imports torch before retouch_rl, so the policy is the one given here.

    python benchmarks/bench_train_load.py [--steps 30] [--threads 2]
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
COMPETITOR = """
from retouch_rl.envs.gym_env import TactileHandEnv
env = TactileHandEnv("ButtonPress", render=True, image_size=96)
while True:
    env.reset(seed=0)
    done = False
    while not done:
        _, _, terminated, truncated, _ = env.step(env.sim.expert_action())
        done = terminated or truncated
"""


def train_once(tmp: str, steps: int, threads: int, wait_policy: str | None) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    if wait_policy:
        env["OMP_WAIT_POLICY"] = wait_policy
    cmd = [sys.executable, str(HERE / "bench_train.py"), "--one", "train", "small", tmp, "--threads", str(threads),
           "--steps", str(steps)]
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, check=True, env=env).stdout
    finally:
        shutil.rmtree(Path(tmp) / "train_small", ignore_errors=True)  # the next run starts fresh
    return json.loads(out.split("RESULT ", 1)[1])


def measure(tmp: str, steps: int, threads: int, wait_policy: str | None) -> tuple[dict, dict]:
    alone = train_once(tmp, steps, threads, wait_policy)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    competitor = subprocess.Popen([sys.executable, "-c", COMPETITOR], env=env, stdout=subprocess.DEVNULL)
    try:
        loaded = train_once(tmp, steps, threads, wait_policy)
    finally:
        competitor.kill()
        competitor.wait()
    return alone, loaded


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--threads", type=int, nargs="+", default=[2, 1])
    ap.add_argument("--policies", nargs="+", default=["unset", "PASSIVE", "ACTIVE"],
                    help="OMP_WAIT_POLICY of the child (unset: none)")
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        train_once(tmp, 2, 1, None)  # writes the dataset once, outside the timings
        for threads in args.threads:
            for policy in args.policies:
                alone, loaded = measure(tmp, args.steps, threads, None if policy == "unset" else policy)
                rows.append((threads, policy, alone, loaded))
    print(f"\n`small` preset, {args.steps} steps, batch 8; competitor: one rendering expert rollout process")
    print("| threads | OMP_WAIT_POLICY | alone steps/s | loaded steps/s | ratio | alone wall s | loaded wall s |")
    print("|---|---|---|---|---|---|---|")
    for threads, policy, a, b in rows:
        ratio = b["time/steps_per_s"] / a["time/steps_per_s"]
        print(f"| {threads} | {policy} | {a['time/steps_per_s']:.2f} | {b['time/steps_per_s']:.2f} | {ratio:.2f} | "
              f"{a['wall_s']:.1f} | {b['wall_s']:.1f} |")


if __name__ == "__main__":
    main()
