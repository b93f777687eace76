"""Training throughput beside another job: does `retouch-rl train` hold its share of the cores?

Each row trains the `small` preset for a few steps in a fresh process (`bench_train.py --one`),
once alone and once beside a competitor: one normal-priority, single-threaded process rendering
expert rollouts (what a rendered `evaluate` does). The ratio is loaded / alone steps/s, from the
same run. Rows vary the torch threads and how libgomp waits at its barriers in the child: unset
(it spins 300k rounds before it sleeps), PASSIVE (it sleeps at once), ACTIVE (it only spins) and
spin:N (``GOMP_SPINCOUNT=N``: N rounds, then sleep; what `import retouch_rl` sets when torch is not
loaded yet, see ``retouch_rl/__init__.py``). The child imports torch before retouch_rl, so the
policy is the one given here.

    python benchmarks/bench_train_load.py [--steps 30] [--threads 2] [--policies unset PASSIVE spin:30000]
    python benchmarks/bench_train_load.py --model image_size=64 patch_size=16   # the quickstart's shape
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


def policy_env(policy: str) -> dict[str, str]:
    """The environment of one row's wait policy: unset | PASSIVE | ACTIVE | spin:N."""
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")}
    if policy.startswith("spin:"):
        env["GOMP_SPINCOUNT"] = str(int(policy[5:]))
    elif policy in ("PASSIVE", "ACTIVE"):
        env["OMP_WAIT_POLICY"] = policy
    elif policy != "unset":
        raise ValueError(f"--policies: expected unset, PASSIVE, ACTIVE or spin:N, got {policy!r}")
    return env


def train_once(tmp: str, steps: int, threads: int, policy: str, model: list[str]) -> dict:
    cmd = [sys.executable, str(HERE / "bench_train.py"), "--one", "train", "small", tmp, "--threads", str(threads),
           "--steps", str(steps), "--model", *model]
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, check=True, env=policy_env(policy)).stdout
    finally:
        shutil.rmtree(Path(tmp) / "train_small", ignore_errors=True)  # the next run starts fresh
    return json.loads(out.split("RESULT ", 1)[1])


def measure(tmp: str, steps: int, threads: int, policy: str, model: list[str]) -> tuple[dict, dict]:
    alone = train_once(tmp, steps, threads, policy, model)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    competitor = subprocess.Popen([sys.executable, "-c", COMPETITOR], env=env, stdout=subprocess.DEVNULL)
    try:
        loaded = train_once(tmp, steps, threads, policy, model)
    finally:
        competitor.kill()
        competitor.wait()
    return alone, loaded


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--threads", type=int, nargs="+", default=[2, 1])
    ap.add_argument("--policies", nargs="+", default=["unset", "PASSIVE", "ACTIVE", "spin:30000"],
                    help="how the child's OpenMP threads wait: unset | PASSIVE | ACTIVE | spin:N (GOMP_SPINCOUNT)")
    ap.add_argument("--model", nargs="*", default=[], metavar="KEY=VALUE", help="PolicyConfig overrides of `small`")
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for policy in args.policies:
            policy_env(policy)  # a bad name fails before any timing
        train_once(tmp, 2, 1, "unset", args.model)  # writes the dataset once, outside the timings
        for threads in args.threads:
            for policy in args.policies:
                alone, loaded = measure(tmp, args.steps, threads, policy, args.model)
                rows.append((threads, policy, alone, loaded))
    print(f"\n`small` preset ({' '.join(args.model) or 'as is'}), {args.steps} steps, batch 8; "
          "competitor: one rendering expert rollout process")
    print("| threads | wait policy | alone steps/s | loaded steps/s | ratio | alone wall s | loaded wall s |")
    print("|---|---|---|---|---|---|---|")
    for threads, policy, a, b in rows:
        ratio = b["time/steps_per_s"] / a["time/steps_per_s"]
        print(f"| {threads} | {policy} | {a['time/steps_per_s']:.2f} | {b['time/steps_per_s']:.2f} | {ratio:.2f} | "
              f"{a['wall_s']:.1f} | {b['wall_s']:.1f} |")


if __name__ == "__main__":
    main()
