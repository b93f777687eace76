"""Wall-clock runtime on the simulated robot: deadline misses, call latency and command jitter [issue 17].

    python benchmarks/bench_runtime.py --seconds 60                          # small preset, local and via the server
    python benchmarks/bench_runtime.py --seconds 60 --via server --latency fixed
    python benchmarks/bench_runtime.py --seconds 10 --schedule nonblocking --checkpoint runs/x/policy.safetensors

Each run drives ``SimRobot`` (the MuJoCo env on its own 50 Hz clock, three rendered views) with the
``RealtimeExecutor`` for ``--seconds`` of wall time, once per ``--via`` (``local``: the policy in this
process; ``server``: the same policy behind a ``PolicyServer`` on loopback, through ``PolicyClient``).
The table has one column per run: deadline misses (calls whose compute exceeded the latency budget,
the paper's 52.25 / 19.54 ms unless ``--full-ms`` / ``--refine-ms``), late commands (sent after their
20 ms period), p50 / p99 of the full-pass and refinement times as the executor waits for them (for
``server`` the round trip; the log's ``server_ms`` is the server's own compute), command jitter (``|interval - 20 ms|``,
p50 / p99 / max) and the robot's ticks that repeated a command. The 1-minute load average before
and after is printed: on a loaded machine the figures say more about the load than the runtime.
Without ``--checkpoint`` the policy has random weights of ``--preset`` (the timing does not depend
on the weights; the episodes, which the robot resets as they end, do).
"""
from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

import torch


def build_policy(args):
    from retouch_rl.collectors.policy_loading import load_policy
    from retouch_rl.modules.configuration import PolicyConfig
    from retouch_rl.modules.policy import ReTouchPolicy

    if args.checkpoint:
        return load_policy(args.checkpoint)
    torch.manual_seed(0)
    return ReTouchPolicy(PolicyConfig.preset(args.preset)).eval()


def run_once(policy, via: str, args, log_dir: Path) -> dict:
    from retouch_rl.collectors.latency import LatencyConfig
    from retouch_rl.runtime import ChunkLog, PolicyClient, PolicyServer, RealtimeExecutor, RuntimeConfig, SimRobot

    latency = LatencyConfig(args.latency, args.full_ms, args.refine_ms)
    robot = SimRobot(args.task, image_size=args.image_size or policy.cfg.image_size, seed=args.seed, realtime=True,
                     task_names=policy.cfg.task_names)
    server = PolicyServer(policy).start() if via == "server" else None
    driver = PolicyClient(server.url) if server else policy
    try:
        executor = RealtimeExecutor(driver, robot, RuntimeConfig(args.schedule, latency=latency, seed=args.seed),
                                    log=ChunkLog(log_dir / f"latency_{via}.jsonl"))
        summary = executor.run(round(args.seconds / robot.control_dt))
    finally:
        robot.close()
        if server:
            driver.close()
            server.stop()
    summary["stale_robot_ticks"], summary["robot_steps"] = robot.stale_ticks, robot.steps
    return summary


def table(results: dict[str, dict], args) -> str:
    def ms(x):
        return "-" if x is None else f"{x:.2f}"

    rows = [
        ("control ticks (wall s)", lambda s: f"{s['ticks']} ({s['wall_s']:.1f})"),
        ("deadline misses: full / refine", lambda s: f"{s['missed_full']} / {s['missed_refine']}"),
        ("late commands (after their period)", lambda s: str(s["late_ticks"])),
        ("full pass p50 / p99 ms", lambda s: f"{ms(s['full_p50_ms'])} / {ms(s['full_p99_ms'])} ({s['full_calls']})"),
        ("refine p50 / p99 ms", lambda s: f"{ms(s['refine_p50_ms'])} / {ms(s['refine_p99_ms'])} ({s['refine_calls']})"),
        ("command jitter p50 / p99 / max ms",
         lambda s: f"{ms(s['jitter_p50_ms'])} / {ms(s['jitter_p99_ms'])} / {ms(s['jitter_max_ms'])}"),
        ("results discarded (non-blocking)", lambda s: str(s["discarded"])),
        ("robot ticks without a fresh command", lambda s: f"{s['stale_robot_ticks']} of {s['robot_steps']}"),
    ]
    head = ["measure", *results]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join([name, *(fmt(s) for s in results.values())]) + " |" for name, fmt in rows]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--preset", default="small", help="policy size preset (random weights)")
    parser.add_argument("--checkpoint", default=None, help="an export / checkpoint instead of random weights")
    parser.add_argument("--via", default="local,server", help="comma list of local, server")
    parser.add_argument("--schedule", default="blocking")
    parser.add_argument("--latency", default="measured", choices=("fixed", "measured"))
    parser.add_argument("--full-ms", type=float, default=52.25)
    parser.add_argument("--refine-ms", type=float, default=19.54)
    parser.add_argument("--task", default="ButtonPress")
    parser.add_argument("--image-size", type=int, default=None, help="camera size (default: the policy's)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--log-dir", default=None, help="where the latency_<via>.jsonl logs go (default: a temp dir)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    policy = build_policy(args)
    log_dir = Path(args.log_dir or tempfile.mkdtemp(prefix="bench_runtime_"))
    load_before = os.getloadavg()[0]
    results = {via: run_once(policy, via, args, log_dir) for via in args.via.split(",")}
    load_after = os.getloadavg()[0]
    print(f"{policy.cfg.name} preset, {args.schedule}, latency {args.latency} (budget {args.full_ms} / "
          f"{args.refine_ms} ms), {args.seconds:g} s at 50 Hz, {args.threads} torch thread(s), "
          f"load average {load_before:.2f} before, {load_after:.2f} after; logs in {log_dir}")
    print(table(results, args))


if __name__ == "__main__":
    main()
