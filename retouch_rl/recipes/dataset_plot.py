"""Plot per-task tactile force per finger over time, with contact-onset marks, as PNG files.

``retouch-rl dataset-plot data.dir=<dataset folder> out_dir=<folder> episodes_per_task=3``: one figure per
task, one panel per episode, the norm of each finger's resultant force over time and a dashed line
at the contact onset (first frame where any taxel's force norm exceeds 1.0, SPEC 8).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from omegaconf import DictConfig

from retouch_rl.data import DemoDataset
from retouch_rl.data.contact import CONTACT_THRESHOLD, contact_onset, finger_force_norm
from retouch_rl.training.runtime import check_data_dir


def plot_task(ds: DemoDataset, task: str, episodes: list[int], path: Path, threshold: float) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(episodes), 1, figsize=(8, 2.2 * len(episodes)), squeeze=False, sharex=False)
    fingers = ds.layout.fingers
    for ax, e in zip(axes[:, 0], episodes):
        tactile = ds.arrays(e)["tactile"]
        t = np.arange(len(tactile)) / ds.meta.fps
        norms = finger_force_norm(tactile)
        for f, name in enumerate(fingers):
            ax.plot(t, norms[:, f], label=name, lw=1.2)
        onset = contact_onset(tactile, threshold)
        if onset is not None:
            ax.axvline(t[onset], color="k", ls="--", lw=1, label=f"contact onset ({t[onset]:.2f} s)")
        ax.set_title(f"{task} - episode {e} (score {ds.episodes[e].score:.2f})", fontsize=9)
        ax.set_ylabel("|sum f| (N)")
        ax.legend(fontsize=7, ncol=3, loc="best")
    axes[-1, 0].set_xlabel("time (s)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def main(cfg: DictConfig) -> Path:
    root = check_data_dir(cfg.data.dir)
    ds = DemoDataset(root)
    out = Path(cfg.out_dir) if cfg.out_dir else root.with_name(root.name + "_plots")
    rng = np.random.default_rng(int(cfg.seed))
    written = []
    for task in ds.meta.tasks:
        ids = [e.index for e in ds.episodes if e.task == task]
        if not ids:
            continue
        pick = sorted(rng.choice(ids, size=min(int(cfg.episodes_per_task), len(ids)), replace=False).tolist())
        written.append(plot_task(ds, task, pick, out / f"{task}_tactile.png", float(cfg.get("threshold", CONTACT_THRESHOLD))))
    return out
