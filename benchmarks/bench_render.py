"""Rendering and PNG speed: this tree against a baseline revision, in one process.

The baseline's ``retouch_rl/envs/render.py`` and ``retouch_rl/data/png.py`` are read from git
(``git show REV:path``), written to a temporary module and imported next to this tree's, so both
run on the same model, the same states and the same warm caches. The two renderers alternate
step by step; the table gives medians over ``--repeats`` of wall time and of CPU time (the latter
is the one to judge on a shared machine: waiting for a core does not count). Two copies of the
same renderer measured this way differ by 1-2 % on a loaded 2-core machine.

1. Rendering: the env's views (``schema.VIEWS``) of a recorded expert episode, at the env's
   image size (``SimConfig.image_size``) and the paper's 224 px. Both renderers must give the same
   pixels; the ratio new/old of the time per step must stay under 1.05.
2. PNG: encode and decode of one 224 px render with the baseline codec and this tree's. Each
   decodes its own bytes, and both decode a file written with PNG's predictive row filters
   (Pillow at zlib level 6, as other LeRobot writers produce).

    python benchmarks/bench_render.py [--baseline-rev f0795e7] [--task ButtonPress] [--steps 20]
                                      [--repeats 15] [--sizes 96,224]
"""
from __future__ import annotations

import argparse
import importlib.util
import io
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def module_at(rev: str, path: str, name: str):
    """The file ``path`` as it is at git revision ``rev``, imported as module ``name``."""
    src = subprocess.run(["git", "show", f"{rev}:{path}"], cwd=ROOT, capture_output=True, check=True).stdout
    tmp = Path(tempfile.mkdtemp(prefix="bench_render_")) / f"{name}.py"
    tmp.write_bytes(src)
    spec = importlib.util.spec_from_file_location(name, tmp)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


def expert_states(task: str, steps: int, seed: int = 0) -> tuple:
    """The model and ``steps`` copies of its data along an expert episode (contact included)."""
    import copy

    from retouch_rl.envs.sim import TactileHandSim

    sim = TactileHandSim(task)
    sim.reset(seed)
    states = []
    while len(states) < steps:
        if sim.termination is not None:
            sim.reset(seed + len(states))
        sim.step(sim.expert_action())
        states.append(copy.copy(sim.data))
    return sim.model, states


def time_render(renderer, data) -> tuple[float, float]:
    """Wall and CPU seconds of one step (all views). llvmpipe renders in the calling thread
    (LP_NUM_THREADS=0), so CPU time is the work itself, less disturbed by other processes."""
    t0, c0 = time.perf_counter(), time.process_time()
    renderer.render(data)
    return time.perf_counter() - t0, time.process_time() - c0


def bench_render(old, new, model, states, size: int, repeats: int) -> dict:
    """Per-step medians; the two renderers alternate step by step (which goes first, too), so a
    change in the machine's load falls on both."""
    rend = {"old": old.MultiViewRenderer(model, size), "new": new.MultiViewRenderer(model, size)}
    same = all((rend["old"].render(d)[v] == rend["new"].render(d)[v]).all()
               for d in states[:: max(1, len(states) // 5)] for v in rend["old"].views)
    trials = {"old": [], "new": []}
    for r in range(repeats):
        total = {k: np.zeros(2) for k in rend}
        for i, d in enumerate(states):
            for k in (("old", "new") if (r + i) % 2 == 0 else ("new", "old")):
                total[k] += time_render(rend[k], d)
        for k in rend:
            trials[k].append(total[k] / len(states))
    for r in rend.values():
        r.close()
    out = {"same_pixels": same}
    for k, v in trials.items():
        out[f"{k}_wall"], out[f"{k}_cpu"] = (statistics.median(t[j] for t in v) for j in (0, 1))
    return out


def time_call(fn, repeats: int, inner: int) -> float:
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(inner):
            fn()
        out.append((time.perf_counter() - t0) / inner)
    return statistics.median(out)


def bench_png(old_png, new_png, img: np.ndarray, repeats: int) -> list[tuple]:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG", compress_level=6)
    filtered = buf.getvalue()
    own = {"old": old_png.encode_png(img), "new": new_png.encode_png(img)}
    for codec, m in (("old", old_png), ("new", new_png)):
        assert (m.decode_png(own[codec]) == img).all() and (m.decode_png(filtered) == img).all(), codec
    rows = []
    for what, inner, fns in (
        ("encode", 10, {k: (lambda m=m: m.encode_png(img)) for k, m in (("old", old_png), ("new", new_png))}),
        ("decode (own bytes)", 10, {k: (lambda m=m, k=k: m.decode_png(own[k])) for k, m in (("old", old_png), ("new", new_png))}),
        ("encode + decode", 10, {k: (lambda m=m: m.decode_png(m.encode_png(img))) for k, m in (("old", old_png), ("new", new_png))}),
        ("decode (filtered rows)", 1, {k: (lambda m=m: m.decode_png(filtered)) for k, m in (("old", old_png), ("new", new_png))}),
    ):
        t = {k: time_call(f, repeats, inner) for k, f in fns.items()}
        rows.append((what, t["old"], t["new"]))
    return rows, {k: len(v) for k, v in own.items()}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--baseline-rev", default="f0795e7", help="git revision of the baseline render.py and png.py")
    p.add_argument("--task", default="ButtonPress")
    p.add_argument("--steps", type=int, default=20, help="expert states rendered per trial")
    p.add_argument("--repeats", type=int, default=15, help="interleaved trials; CPU rendering is noisy under load")
    p.add_argument("--sizes", default=None, help="image sizes, comma-separated (default: the env's and 224)")
    args = p.parse_args(argv)

    import retouch_rl.data.png as new_png
    import retouch_rl.envs.render as new_render
    from retouch_rl.envs.config import SimConfig

    rev = subprocess.run(["git", "rev-parse", "--short", args.baseline_rev], cwd=ROOT, capture_output=True,
                         text=True, check=True).stdout.strip()
    old_render = module_at(rev, "retouch_rl/envs/render.py", "baseline_render")
    old_png = module_at(rev, "retouch_rl/data/png.py", "baseline_png")
    sizes = [int(s) for s in args.sizes.split(",")] if args.sizes else sorted({SimConfig().image_size, 224})
    model, states = expert_states(args.task, args.steps)
    print(f"baseline = {rev} (git show {rev}:<path>), new = this working tree; backend {new_render.BACKEND}; "
          f"task {args.task}, {len(states)} expert states, {args.repeats} interleaved trials")

    print("\n1. Rendering, views " + ",".join(new_render.VIEWS))
    print(f"| size | baseline {rev} ms/step (wall, cpu) | new ms/step (wall, cpu) | new/old wall | new/old cpu | same pixels |")
    print("|---|---|---|---|---|---|")
    worst = 0.0
    for size in sizes:
        r = bench_render(old_render, new_render, model, states, size, args.repeats)
        print(f"| {size} | {r['old_wall'] * 1e3:.2f}, {r['old_cpu'] * 1e3:.2f} | {r['new_wall'] * 1e3:.2f}, "
              f"{r['new_cpu'] * 1e3:.2f} | {r['new_wall'] / r['old_wall']:.3f} | {r['new_cpu'] / r['old_cpu']:.3f} | "
              f"{r['same_pixels']} |")
        worst = max(worst, r["new_cpu"] / r["old_cpu"])
    print(f"worst new/old (cpu) {worst:.3f}: {'within' if worst <= 1.05 else 'OVER'} the 5 % budget")

    r = new_render.MultiViewRenderer(model, 224)
    img = r.render(states[-1])[new_render.VIEWS[1]].copy()
    r.close()
    print(f"\n2. PNG, one 224 px render ({new_render.VIEWS[1]} view)")
    print(f"| operation | baseline {rev} ms | new (Pillow) ms | new/old |")
    print("|---|---|---|---|")
    rows, sizes = bench_png(old_png, new_png, img, args.repeats)
    for what, t_old, t_new in rows:
        print(f"| {what} | {t_old * 1e3:.2f} | {t_new * 1e3:.2f} | {t_new / t_old:.3f} |")
    print(f"| bytes per image (zlib level 1) | {sizes['old']} | {sizes['new']} | {sizes['new'] / sizes['old']:.3f} |")


if __name__ == "__main__":
    main()
