"""Offline refinement diagnostic on held-out demos: One-shot vs ReTouch latents and actions (SPEC 8).

``retouch-rl diagnose-refinement checkpoint=<train checkpoint> data.dir=<demo folder>``

For held-out chunks, at offsets 4, 8 and 12 it compares

- One-shot: re-infer the actions with the offset-0 latents kept fixed;
- ReTouch: recursively refined latents (offset 4 from 0, 8 from 4, 12 from 8),

each with the newest tactile window ``T_{t+o}`` and the chunk's noise. Metrics, split before and
after contact onset (the episode's first frame where any taxel's force norm exceeds 1.0):

- latent cosine: token-wise cosine between the projected FAE latents and the HAE targets, over the
  tokens whose interval starts at or after ``o``;
- action-suffix MSE in joint units over ``16 - o`` steps, for the 18 joints, the 6 arm and the
  12 hand joints apart.

Prints the paper's table, writes it as markdown + JSON and plots it like the paper's Fig. 6.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig

from retouch_rl.atomic import atomic_path, write_text_atomic
from retouch_rl.collectors.policy_loading import load_policy
from retouch_rl.modules.policy import ReTouchPolicy
from retouch_rl.schema import HORIZON, REFINE_OFFSETS
from retouch_rl.training.runtime import check_data_dir, resolve_run_dir
from retouch_rl.training.validation import diagnose_batch

CONTACT_ONSET_N = 1.0  # [SPEC 8]
METHODS = ("one_shot", "retouch")
PHASES = ("pre_contact", "in_contact")


def contact_onset(tactile: np.ndarray) -> int | None:
    """First frame of a ``(T, 5, 120, 3)`` episode where any taxel's force norm exceeds 1 N."""
    hit = np.nonzero(np.linalg.norm(np.asarray(tactile), axis=-1).max(axis=(1, 2)) > CONTACT_ONSET_N)[0]
    return int(hit[0]) if hit.size else None


def held_out_chunks(dataset, stride: int, max_chunks: int | None) -> tuple[list[int], list[int], list[int | None]]:
    """(episode, chunk start, contact onset) of every ``stride``-th start of the test episodes."""
    eps, starts, onsets = [], [], []
    for ep in dataset.split.ids("test"):
        arrays = dataset.arrays(ep)
        onset = contact_onset(arrays["tactile"])
        for t in range(0, len(arrays["tactile"]), stride):
            eps.append(ep), starts.append(t), onsets.append(onset)
    if max_chunks is not None:
        eps, starts, onsets = eps[:max_chunks], starts[:max_chunks], onsets[:max_chunks]
    if not eps:
        raise ValueError("dataset: the held-out split has no episodes; write the dataset with a test fraction > 0")
    return eps, starts, onsets


@torch.no_grad()
def run_diagnostic(policy: ReTouchPolicy, dataset, *, offsets=REFINE_OFFSETS, batch_size=16, stride=HORIZON,
                   max_chunks=None, seed=0) -> dict:
    """Mean metrics ``{offset: {phase: {method: {metric: value}, "count": n}}}`` over held-out chunks."""
    from retouch_rl.data import read_windows

    if policy.hae is None or policy.projector is None:
        raise ValueError(
            f"checkpoint: variant {policy.cfg.variant!r} has no HAE/projector; "
            "the diagnostic compares foresight latents with HAE targets"
        )
    bad = [o for o in offsets if o not in REFINE_OFFSETS]
    if bad:
        raise ValueError(f"offsets: expected a subset of {REFINE_OFFSETS} (the offset windows of the data), got {bad}")
    offsets = tuple(sorted(offsets))
    eps, starts, onsets = held_out_chunks(dataset, stride, max_chunks)
    gen = torch.Generator().manual_seed(seed)
    sums = {o: {p: {m: {} for m in METHODS} for p in PHASES} for o in offsets}
    counts = {o: {p: 0 for p in PHASES} for o in offsets}
    for lo in range(0, len(eps), batch_size):
        sl = slice(lo, lo + batch_size)
        td = read_windows(dataset, eps[sl], starts[sl])
        metrics = diagnose_batch(policy, td, gen, offsets)
        for o in offsets:
            contact = torch.tensor([on is not None and s + o >= on for s, on in zip(starts[sl], onsets[sl])])
            for phase, sel in (("pre_contact", ~contact), ("in_contact", contact)):
                counts[o][phase] += int(sel.sum())
                for m in METHODS:
                    for k, v in metrics[o][m].items():
                        sums[o][phase][m][k] = sums[o][phase][m].get(k, 0.0) + float(v[sel].sum())
    return {o: {p: {"count": counts[o][p], **{m: {k: v / max(counts[o][p], 1) for k, v in sums[o][p][m].items()}
                                              for m in METHODS}} for p in PHASES} for o in offsets}


def change(new: float, old: float) -> str:
    return f"{100.0 * (new - old) / abs(old):+.3f}%" if old else "n/a"


def table(results: dict) -> str:
    """The paper's layout: per phase and offset, One-shot vs ReTouch and the relative change."""
    head = ["phase", "offset", "n", "cos one-shot", "cos ReTouch", "d cos", "MSE one-shot", "MSE ReTouch", "d MSE",
            "arm MSE os/rt", "hand MSE os/rt"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for phase in PHASES:
        for o, row in results.items():
            r = row[phase]
            if not r["count"]:
                lines.append(f"| {phase} | {o} | 0 |" + " - |" * (len(head) - 3))
                continue
            a, b = r["one_shot"], r["retouch"]
            lines.append("| " + " | ".join([
                phase, str(o), str(r["count"]), f"{a['cos']:.4f}", f"{b['cos']:.4f}", change(b["cos"], a["cos"]),
                f"{a['mse_all']:.5f}", f"{b['mse_all']:.5f}", change(b["mse_all"], a["mse_all"]),
                f"{a['mse_arm']:.5f}/{b['mse_arm']:.5f}", f"{a['mse_hand']:.5f}/{b['mse_hand']:.5f}",
            ]) + " |")
    return "\n".join(lines)


def plot(results: dict, path: Path) -> Path:
    """Like the paper's Fig. 6: relative change of ReTouch over One-shot per offset, per phase."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    offsets = list(results)
    fig, axes = plt.subplots(1, 2, figsize=(8, 3.2))
    for ax, (metric, title) in zip(axes, (("cos", "latent cosine"), ("mse_all", "action-suffix MSE"))):
        for phase, style in zip(PHASES, ("o--", "s-")):
            ys = []
            for o in offsets:
                r = results[o][phase]
                old = r["one_shot"].get(metric, 0.0) if r["count"] else 0.0
                ys.append(100.0 * (r["retouch"][metric] - old) / abs(old) if old else np.nan)
            ax.plot(offsets, ys, style, label=phase.replace("_", "-"))
        ax.axhline(0.0, color="grey", lw=0.8)
        ax.set(title=f"ReTouch vs One-shot: {title}", xlabel="offset", ylabel="relative change (%)", xticks=offsets)
        ax.legend()
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120)
    plt.close(fig)
    return path


def main(cfg: DictConfig) -> Path:
    from retouch_rl.data import DemoDataset

    if cfg.checkpoint is None:
        raise ValueError("checkpoint: required, e.g. checkpoint=runs/train/<run>/checkpoints/last.pt")
    torch.manual_seed(int(cfg.seed))
    policy = load_policy(cfg.checkpoint, training=True)
    dataset = DemoDataset(check_data_dir(cfg.data.dir))
    results = run_diagnostic(policy, dataset, offsets=tuple(cfg.offsets), batch_size=int(cfg.batch_size),
                             stride=int(cfg.stride), max_chunks=cfg.max_chunks, seed=int(cfg.seed))
    text = table(results)
    print(text)
    out = resolve_run_dir(cfg, "diagnose_refinement")  # out_dir, else the run folder: never the current directory
    out.mkdir(parents=True, exist_ok=True)
    for name, body in (("refinement_diagnostic.md", text + "\n"),
                       ("refinement_diagnostic.json", json.dumps({str(k): v for k, v in results.items()}, indent=2))):
        write_text_atomic(out / name, body)
    plot(results, out / "refinement_diagnostic.png")
    return out
