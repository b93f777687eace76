"""Collector speed and the sim-time cost of each execution schedule [issues 7, 20].

    python benchmarks/bench_collector.py [--steps 600] [--repeats 8] [--task ButtonPress] [--workers]
    python benchmarks/bench_collector.py --baseline HEAD --skip-schedules   # before / after, same run

Prints three tables:
1. frames/s of the multi-rate policy (tiny preset, fixed paper latency, 1 env, no rendering: the
   views are blank primed frames) under ``Collector`` (TorchRL's defaults, and its lean options)
   vs hand-written loops making the same env and policy calls (one keeping nothing, one stacking
   its batches as a collector delivers them), and the ratios (target: collector with defaults /
   stacking loop >= 0.9). The four are timed in rounds, interleaved (each round in a rotated
   order), so a burst of load lands on all alike; the table gives ms/step min and median over the
   rounds, and the 1-minute load average before and after;
2. with ``--workers``: frames/s with 2 workers (``MultiSyncCollector``) vs 1 (``Collector``);
3. the full model's sim-time cost per 16-step chunk under each schedule, with the paper's fixed
   latency and with the ``small`` preset's measured latency on this machine.
   Then the execution baselines' (``--stream-costs`` alone): calls and held steps per 16 executed
   actions, tiny preset, paper latency.

``--baseline <git ref>`` exports that ref's ``retouch_rl`` package (``git archive``, the checkout
is left alone) into a temporary folder and runs table 1 of this same script against it in a
subprocess (``PYTHONPATH``), alternating blocks of rounds with the current tree's, and prints both
side by side.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

import torch
from baseline import alternate, package_path
from torchrl.collectors import Collector
from torchrl.data import Composite, Unbounded
from torchrl.envs import TensorDictPrimer, TransformedEnv

from retouch_rl.collectors.builders import CollectorConfig, EnvConfig, make_collector
from retouch_rl.collectors.latency import LatencyConfig
from retouch_rl.collectors.multirate_policy import MultiRatePolicy
from retouch_rl.collectors.schedules import CHUNK_SCHEDULES, STREAM_SCHEDULES
from retouch_rl.modules.configuration import PolicyConfig
from retouch_rl.modules.policy import ReTouchPolicy
from retouch_rl.schema import HORIZON, VIEWS, Keys


def blank_views(size: int) -> TensorDictPrimer:
    """Constant black camera frames, so the policy runs without rendering."""
    spec = Composite({Keys.IMAGES: Composite({v: Unbounded((size, size, 3), dtype=torch.uint8) for v in VIEWS})})
    return TensorDictPrimer(spec, expand_specs=True)


def make_policy(preset: str, schedule: str = "blocking", latency: LatencyConfig | None = None) -> MultiRatePolicy:
    torch.manual_seed(0)
    model = ReTouchPolicy(PolicyConfig.preset(preset)).eval()
    return MultiRatePolicy(model, schedule, latency=latency or LatencyConfig.preset("paper"))


def make_unrendered_env(task: str, policy: MultiRatePolicy, image_size: int, seed: int = 0):
    from retouch_rl.envs import make_env

    env = make_env(task, render=False, seed=seed)
    return TransformedEnv(env, blank_views(image_size)).append_transform(policy.make_tensordict_primer())


def hand_loop(env, policy, steps: int, keep: int = 0) -> float:
    """The same env and policy calls as a collector; ``keep > 0`` also stacks every ``keep`` steps
    into a batch, as a collector must deliver them."""
    td, kept = env.reset(), []
    start = time.perf_counter()
    for _ in range(steps):
        td = policy(td)
        step, td = env.step_and_maybe_reset(td)
        if keep:
            kept.append(step)
            if len(kept) == keep:
                torch.stack(kept)
                kept = []
    return steps / (time.perf_counter() - start)


# TorchRL's documented speed options for a consumer that copies each batch into its buffer
# (``return_same_td``), needs no next-step copy of the observations (``compact_obs``) and no
# trajectory ids (``track_traj_ids``).
LEAN = dict(return_same_td=True, compact_obs=True, track_traj_ids=False)
BARE, STACKING, DEFAULTS = "hand-written loop, keeps nothing", "hand-written loop, stacks its batches", "Collector, defaults"


def collector_run(env, policy, steps: int, frames_per_batch: int, **options) -> float:
    c = Collector(env, policy, frames_per_batch=frames_per_batch, total_frames=steps,
                  auto_register_policy_transforms=False, **options)
    start = time.perf_counter()
    for _ in c:
        pass
    fps = steps / (time.perf_counter() - start)
    c.shutdown(close_env=False)
    return fps


def collector_vs_loop(task: str, steps: int, repeats: int, frames_per_batch: int = 150) -> dict[str, list[float]]:
    """frames/s of each run, ``repeats`` rounds; round ``r`` runs the four in an order rotated by ``r``."""
    policy = make_policy("tiny")
    env = make_unrendered_env(task, policy, policy.policy.cfg.image_size)
    hand_loop(env, policy, 50)  # warm-up
    collector_run(env, policy, frames_per_batch, frames_per_batch)
    runs = {
        BARE: lambda: hand_loop(env, policy, steps),
        STACKING: lambda: hand_loop(env, policy, steps, keep=frames_per_batch),
        DEFAULTS: lambda: collector_run(env, policy, steps, frames_per_batch),
        "Collector, lean options": lambda: collector_run(env, policy, steps, frames_per_batch, **LEAN),
    }
    names = list(runs)
    fps = {name: [] for name in names}
    for r in range(repeats):
        for name in names[r % len(names):] + names[:r % len(names)]:
            fps[name].append(runs[name]())
    return fps


def loop_rows(fps: dict[str, list[float]]) -> list[tuple[str, float, float, float, float]]:
    """(name, ms/step min, ms/step median, / bare loop, / stacking loop), ratios of median frames/s."""
    med = {name: statistics.median(v) for name, v in fps.items()}
    return [(name, 1e3 / max(v), 1e3 / med[name], med[name] / med[BARE], med[name] / med[STACKING])
            for name, v in fps.items()]


def print_loop_table(fps: dict[str, list[float]], frames_per_batch: int, load: tuple[float, float]) -> None:
    n = len(fps[BARE])
    print(f"\ntiny, fixed latency, 1 env, no rendering, {frames_per_batch} frames/batch, {n} interleaved rounds, "
          f"load_avg_1min before={load[0]:.2f} after={load[1]:.2f}")
    print("| run | ms/step min | ms/step median | frames/s (median) | / bare loop | / stacking loop |")
    print("|---|---|---|---|---|---|")
    for name, lo, med, bare, kept in loop_rows(fps):
        print(f"| {name} | {lo:.3f} | {med:.3f} | {1e3 / med:.1f} | {bare:.3f} | {kept:.3f} |")


def side_by_side(args, blocks: int = 2) -> tuple[dict, dict]:
    """The current tree and ``args.baseline``, alternating ``blocks`` subprocess runs of each."""
    flags = ["--loop-json", "--task", args.task, "--steps", str(args.steps), "--repeats", str(max(1, -(-args.repeats // blocks)))]
    now, before = alternate(__file__, args.baseline, flags, blocks)
    merge = lambda parts: {k: [x for p in parts for x in p["fps"][k]] for k in parts[0]["fps"]}  # noqa: E731
    return merge(now), merge(before)


def print_side_by_side(args, now: dict, before: dict, load: tuple[float, float]) -> None:
    ref = args.baseline
    print(f"\ntiny, fixed latency, 1 env, no rendering, 150 frames/batch, {len(now[BARE])} rounds each, "
          f"{ref} and this tree alternating, load_avg_1min before={load[0]:.2f} after={load[1]:.2f}")
    print(f"| run | {ref} ms/step min | median | / bare | / stacking | this tree ms/step min | median | / bare "
          f"| / stacking | frames/s after / before |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for (name, blo, bmed, bbare, bkept), (_, lo, med, bare, kept) in zip(loop_rows(before), loop_rows(now)):
        print(f"| {name} | {blo:.3f} | {bmed:.3f} | {bbare:.3f} | {bkept:.3f} | {lo:.3f} | {med:.3f} | {bare:.3f} "
              f"| {kept:.3f} | {bmed / med:.3f} |")


def worker_fps(kind: str, workers: int, task: str, frames: int) -> float:
    """Frames/s of one collector kind with rendered envs, start-up and first batch excluded."""
    policy = make_policy("tiny")
    env_cfg = EnvConfig(task=task, render=True, image_size=policy.policy.cfg.image_size)
    # 26 steps per worker and batch: the first batch (sent through a queue, not shared memory)
    # must not hold an episode reset, see docs/execution.md "Known limits".
    cfg = CollectorConfig(kind=kind, num_workers=workers, frames_per_batch=26 * workers,
                          total_frames=max(frames, 26 * 4) * workers)
    c = make_collector(cfg, env_cfg, policy)
    it = iter(c)
    next(it)
    start, n = time.perf_counter(), 0
    for batch in it:
        n += batch.numel()
    fps = n / (time.perf_counter() - start)
    c.shutdown()
    return fps


def workers_scaling(task: str, frames: int) -> None:
    """Rendered envs: ``Collector`` (1 env in this process) vs ``MultiSyncCollector`` with 2 workers.

    Each runs in a fresh process: after an in-process collector has run, TorchRL 0.14's
    multi-process collector could not send its first batch here. (A 1-worker multi-process collector
    cannot run with string observations at all, so the in-process collector is the reference.)
    """
    rows = []
    for kind, workers in (("single", 1), ("multi_sync", 2)):
        out = subprocess.run([sys.executable, __file__, "--only-workers", kind, "--task", task, "--steps", str(frames)],
                             capture_output=True, text=True, timeout=300, check=True).stdout
        rows.append((f"{kind}, {workers} worker{'s' if workers > 1 else ''}", float(out.strip().splitlines()[-1])))
    print("\n| tiny, rendered 32x32, fixed latency | frames/s |")
    print("|---|---|")
    for name, fps in rows:
        print(f"| {name} | {fps:.1f} |")
    print(f"| ratio 2 workers / 1 | {rows[1][1] / rows[0][1]:.3f} |")


def chunk_cost(task: str, preset: str, latency: LatencyConfig, chunks: int = 3) -> dict[str, float]:
    """Per schedule: mean control steps per complete chunk (16 executed + held), from episode start."""
    out = {}
    for schedule in CHUNK_SCHEDULES:
        policy = make_policy(preset, schedule, latency)
        env = make_unrendered_env(task, policy, policy.policy.cfg.image_size)
        td, costs, steps, prev = env.reset(), [], 0, 0
        while len(costs) < chunks:
            td = policy(td)
            steps += 1
            phase = int(td[Keys.PHASE])
            if prev == HORIZON - 1 and phase == 0:  # the clock rolled over: a chunk is complete
                costs.append(steps)
                steps = 0
            prev = phase
            _, td = env.step_and_maybe_reset(td)
            if int(td[Keys.PHASE]) != phase:
                steps, prev = 0, 0  # the episode reset mid-chunk: that chunk does not count
        out[schedule] = statistics.mean(costs)
    return out


def schedule_costs(task: str) -> None:
    dt_ms = 20.0
    paper = chunk_cost(task, "small", LatencyConfig.preset("paper"))
    measured = chunk_cost(task, "small", LatencyConfig(mode="measured"))
    print("\n| schedule | steps/chunk (paper latency) | sim ms/chunk | steps/chunk (small, measured) | sim ms/chunk |")
    print("|---|---|---|---|---|")
    for s in CHUNK_SCHEDULES:
        a, b = paper[s], measured[s]
        print(f"| {s} | {a:.1f} | {a * dt_ms:.0f} | {b:.1f} | {b * dt_ms:.0f} |")
    print(f"(a chunk executes {HORIZON} actions = {HORIZON * dt_ms:.0f} ms; the rest is held while inference runs)")
    stream_costs(task, "tiny", LatencyConfig.preset("paper"))


def stream_cost(task: str, preset: str, latency: LatencyConfig, schedule: str, steps: int = 160) -> dict[str, float]:
    """An execution baseline's sim-time cost in one run of ``steps`` env steps: calls and held steps
    per 16 executed actions once an episode's first chunk has landed, and the steps held before it.
    The untrained policy's targets are kept near the start pose (its statistics), so that a
    protective stop does not cut the episode short; a reset would start a new count."""
    policy = make_policy(preset, schedule, latency)
    env = make_unrendered_env(task, policy, policy.policy.cfg.image_size)
    td, started = env.reset(), False
    home = td[Keys.PROPRIO]
    policy.policy.set_normalization({"action_mean": home, "action_std": torch.full_like(home, 0.05),
                                     "proprio_mean": home, "proprio_std": torch.ones_like(home)})
    calls = held = executed = startup = 0
    prev_calls = prev_held = 0
    for _ in range(steps):
        td = policy(td)
        now_calls, now_held = int(td[Keys.POLICY, "calls"]), int(td[Keys.POLICY, "held"])
        new_call, hold = now_calls - prev_calls, now_held - prev_held
        started = started or not hold
        if started:
            calls, held, executed = calls + new_call, held + hold, executed + (1 - hold)
        else:
            startup += hold
        prev_calls, prev_held = now_calls, now_held
        _, td = env.step_and_maybe_reset(td)
        if int(td[Keys.POLICY, "calls"]) != now_calls:  # the episode reset: a fresh clock
            prev_calls = prev_held = 0
            started = False
    per = HORIZON / max(executed, 1)
    return {"calls": calls * per, "held": held * per, "startup": startup, "executed": executed, "steps": steps}


def stream_costs(task: str, preset: str, latency: LatencyConfig) -> None:
    dt_ms = 20.0
    print(f"\n| schedule ({preset}, paper latency) | calls per 16 executed steps | held per 16 | sim ms per 16 | "
          "held before the first chunk | executed / steps |")
    print("|---|---|---|---|---|---|")
    for s in STREAM_SCHEDULES:
        c = stream_cost(task, preset, latency, s)
        print(f"| {s} | {c['calls']:.2f} | {c['held']:.2f} | {(HORIZON + c['held']) * dt_ms:.0f} | "
              f"{c['startup']} | {c['executed']} / {c['steps']} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="ButtonPress")
    parser.add_argument("--steps", type=int, default=600, help="env steps per timed run (4 batches of 150)")
    parser.add_argument("--repeats", type=int, default=8, help="interleaved rounds")
    parser.add_argument("--baseline", default=None, help="a git ref whose package is timed side by side, same run")
    parser.add_argument("--workers", action="store_true", help="also time 2 workers vs 1 (see docs/execution.md)")
    parser.add_argument("--skip-loop", action="store_true")
    parser.add_argument("--skip-schedules", action="store_true")
    parser.add_argument("--stream-costs", action="store_true",
                        help="only the execution baselines' sim-time cost (tiny preset, paper latency)")
    parser.add_argument("--only-workers", choices=("single", "multi_sync"), help=argparse.SUPPRESS)
    parser.add_argument("--loop-json", action="store_true", help=argparse.SUPPRESS)  # one tree's raw figures
    args = parser.parse_args()
    torch.set_num_threads(1)
    if args.only_workers:
        print(worker_fps(args.only_workers, 1 if args.only_workers == "single" else 2, args.task, args.steps))
        return
    if args.stream_costs:
        stream_costs(args.task, "tiny", LatencyConfig.preset("paper"))
        return
    if args.loop_json:
        fps = collector_vs_loop(args.task, args.steps, args.repeats)
        print(json.dumps({"package": package_path(), "fps": fps}))
        return
    if not args.skip_loop:
        load0 = os.getloadavg()[0]
        if args.baseline:
            now, before = side_by_side(args)
            print_side_by_side(args, now, before, (load0, os.getloadavg()[0]))
        else:
            fps = collector_vs_loop(args.task, args.steps, args.repeats)
            print_loop_table(fps, 150, (load0, os.getloadavg()[0]))
    if args.workers:
        workers_scaling(args.task, args.steps)
    if not args.skip_schedules:
        schedule_costs(args.task)


if __name__ == "__main__":
    main()
