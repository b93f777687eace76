"""Figures of BottleGrasp's ``pull`` setting: is the bottle dislodged, does the run stay clean?

For each pull rate (the default and multiples of it), over seeds 0..N-1, the full expert's episode:
the share in which the pull dislodged the bottle before the spring reached ``pull_max`` (the
expert holds its squeeze while the pull acts, so that is the pull's doing, not a correction's),
the mean peak spring force, the mean score, the endings, and whether every observation stayed
finite.

    python benchmarks/bench_pull.py [--seeds 20] [--rates 1 10]
"""
from __future__ import annotations

import argparse
from collections import Counter

import numpy as np

from retouch_rl.envs.sim import TactileHandSim
from retouch_rl.envs.tasks.bottle_grasp import BottleGrasp


def run(rate: float, seeds: int) -> dict:
    sim = TactileHandSim("BottleGrasp", setting="pull", setting_params={"pull_rate": rate})
    dislodged, peaks, scores, ends, finite = [], [], [], Counter(), True
    for seed in range(seeds):
        sim.reset(seed)
        while sim.termination is None:
            sim.step(sim.expert_action())
            finite &= bool(np.isfinite(sim.tactile_window).all() and np.isfinite(sim.proprio).all())
        pulled = sim.task.pull_state != "off"
        dislodged.append(pulled and sim.task.dislodged)
        peaks.append(sim.task.pull_peak)
        scores.append(sim.status.credit)
        ends[sim.reason or sim.termination] += 1  # a success has no reason
    return {"dislodged": np.mean(dislodged), "peak": np.mean(peaks), "score": np.mean(scores),
            "ends": dict(ends), "finite": finite}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--rates", type=float, nargs="+", default=[1.0, 10.0], help="multiples of the default rate")
    args = ap.parse_args()
    default = BottleGrasp.params["pull"]["pull_rate"].default
    print("| pull rate | episodes | dislodged | peak force (N) | mean score | all finite | endings |")
    print("|---|---|---|---|---|---|---|")
    for k in args.rates:
        r = run(k * default, args.seeds)
        ends = ", ".join(f"{n} {e}" for e, n in sorted(r["ends"].items(), key=lambda kv: -kv[1]))
        print(f"| {k:g}x ({k * default:.2f} m/s) | {args.seeds} | {r['dislodged']:.2f} | {r['peak']:.1f} | "
              f"{r['score']:.3f} | {r['finite']} | {ends} |")


if __name__ == "__main__":
    main()
