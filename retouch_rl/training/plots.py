"""End-of-run PNGs: loss curves, the encoder's patch reconstruction like the paper's Fig. 5, learning curves.

Fig. 5 shows, per finger, the ground-truth patch-wise magnitudes of the contact-gated mean forces
next to the ones the force head reconstructs from the finger token. :func:`plot_patch_reconstruction`
draws one panel per finger with grouped bars over the five patches.
"""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only; never a display
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

from retouch_rl.atomic import atomic_path
from retouch_rl.training.logging import MetricHistory  # noqa: E402


def _save(fig, path: Path) -> Path:
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def plot_loss_curves(history: MetricHistory, path: str | Path, prefix: str = "loss") -> Path:
    """One panel per loss term: the training curve and, when logged, the held-out ``eval/<term>``."""
    names = sorted(k for k in history.points if k.startswith(prefix))
    names += sorted(k[5:] for k in history.points if k.startswith(f"eval/{prefix}") and k[5:] not in names)
    if not names:
        raise ValueError(f"plot_loss_curves: no metric starting with {prefix!r} in {sorted(history.points)}")
    cols = min(3, len(names))
    rows = (len(names) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.0 * rows), squeeze=False)
    for ax, name in zip(axes.flat, names):
        positive = True
        for label, key, style in (("train", name, "-"), ("held-out", f"eval/{name}", "o--")):
            steps, values = history.series(key)
            if steps:
                ax.plot(steps, values, style, lw=1.2, ms=3, label=label)
                positive = positive and all(v > 0 for v in values)
        if positive:
            ax.set_yscale("log")
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    for ax in list(axes.flat)[len(names):]:
        ax.axis("off")
    fig.tight_layout()
    return _save(fig, path)


def plot_validation(history: MetricHistory, path: str | Path) -> Path:
    """The deployed FAE on held-out chunks against the step: action MSE and latent cosine to the
    HAE, at offset 0 and at each refinement offset (``eval/fae_mse``, ``eval/fae_mse@4``, ...)."""
    metrics = [m for m in ("fae_mse", "latent_cos") if f"eval/{m}" in history.points]
    if not metrics:
        raise ValueError(f"plot_validation: no eval/fae_mse in {sorted(history.points)}")
    fig, axes = plt.subplots(1, len(metrics), figsize=(4.6 * len(metrics), 3.2), squeeze=False)
    for ax, metric in zip(axes.flat, metrics):
        for key in sorted((k for k in history.points if k.split("@")[0] == f"eval/{metric}"),
                          key=lambda k: int(k.split("@")[1]) if "@" in k else 0):
            steps, values = history.series(key)
            ax.plot(steps, values, "o-", lw=1.2, ms=3, label=f"offset {key.split('@')[1] if '@' in key else 0}")
        ax.set(title={"fae_mse": "held-out action MSE", "latent_cos": "latent cosine to HAE"}[metric], xlabel="step")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, path)


def plot_patch_reconstruction(
    truth: torch.Tensor,
    predicted: torch.Tensor,
    path: str | Path,
    fingers: Sequence[str],
    patches: Sequence[str],
    title: str = "patch force magnitude: ground truth vs predicted",
) -> Path:
    """``truth``/``predicted``: ``(F, P)`` patch force magnitudes of one tactile frame."""
    f, p = len(fingers), len(patches)
    for name, t in (("truth", truth), ("predicted", predicted)):
        if tuple(t.shape) != (f, p):
            raise ValueError(f"plot_patch_reconstruction: {name} expected shape ({f}, {p}), got {tuple(t.shape)}")
    truth, predicted = truth.detach().float().cpu(), predicted.detach().float().cpu()
    top = float(max(truth.max(), predicted.max(), 1e-6)) * 1.1
    fig, axes = plt.subplots(1, f, figsize=(2.6 * f, 2.8), sharey=True)
    x = list(range(p))
    for i, ax in enumerate(axes):
        ax.bar([v - 0.2 for v in x], truth[i].tolist(), width=0.4, label="ground truth", color="#4c72b0")
        ax.bar([v + 0.2 for v in x], predicted[i].tolist(), width=0.4, label="predicted", color="#dd8452")
        ax.set_xticks(x, list(patches), rotation=45, fontsize=8)
        ax.set_title(fingers[i], fontsize=10)
        ax.set_ylim(0, top)
    axes[0].set_ylabel("|mean force| (normalized)")
    axes[-1].legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def plot_learning_curve(rows: list[dict], path: str | Path) -> Path:
    """Mean score against training minutes (``learning-curve``'s rows: label, step, minutes, task,
    score): one line per (run, task), and a multi-task run's mean over its tasks in bold."""
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for label in dict.fromkeys(r["label"] for r in rows):
        mine = [r for r in rows if r["label"] == label]
        tasks = list(dict.fromkeys(r["task"] for r in mine))
        steps = sorted({r["step"] for r in mine})
        minutes = [next(r["minutes"] for r in mine if r["step"] == s) for s in steps]
        single = len(tasks) == 1
        for task in tasks:
            scores = [next(r["score"] for r in mine if r["step"] == s and r["task"] == task) for s in steps]
            ax.plot(minutes, scores, "o-" if single else "-", lw=1.0, ms=4, alpha=1.0 if single else 0.45,
                    label=label if single else f"{label}: {task}")
        if not single:
            mean = [sum(r["score"] for r in mine if r["step"] == s) / len(tasks) for s in steps]
            ax.plot(minutes, mean, "o-", lw=2.4, ms=5, label=f"{label}: mean of {len(tasks)} tasks")
    ax.set(xlabel="training minutes (wall clock)", ylabel="mean score", ylim=(-0.03, 1.03))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, path)
