"""List a task setting's parameters; write a PNG of its three views and a tactile heat-map per finger.

``retouch-rl show-env task=BottleGrasp [setting=pull seed=0 expert_steps=200 out_file=show.png]``:
prints the setting's parameters (defaults, training and test ranges; pass ``setting_params`` to
change them), resets the task with ``seed``, lets the scripted expert act for ``expert_steps``
control steps (so the picture shows contact), then draws the wrist/front/side views and the five
pads' taxel force norms (12 x 10 grid each, fingertip row at the top). ``image=false`` only lists.
"""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from omegaconf import DictConfig  # noqa: E402

from retouch_rl.atomic import atomic_path
from retouch_rl.envs.gym_env import TactileHandEnv  # noqa: E402
from retouch_rl.layout import builtin_layout  # noqa: E402
from retouch_rl.schema import FINGERS, VIEWS  # noqa: E402
from retouch_rl.training.runtime import resolve_run_dir  # noqa: E402


def params_table(task: str, setting: str) -> str:
    """The setting's parameters as a markdown table."""
    from retouch_rl.envs.params import describe
    from retouch_rl.envs.task import task_class

    rows = describe(task_class(task).param_spec(setting))
    if not rows:
        return f"{task} ({setting}): no parameters\n"
    lines = [f"{task} ({setting}) parameters (setting_params=...):", "",
             "| name | default | train | test | meaning |", "|---|---|---|---|---|"]
    lines += [f"| {' | '.join(r)} |" for r in rows]
    return "\n".join(lines) + "\n"


def snapshot(task: str, setting: str, seed: int, expert_steps: int, image_size: int, setting_params=None):
    """``(images, tactile (5, 120, 3), info)`` after ``expert_steps`` expert steps from reset."""
    env = TactileHandEnv(task, setting, render=False, image_size=image_size, setting_params=setting_params)
    env.reset(seed=seed)
    for _ in range(int(expert_steps)):
        if env.sim.termination is not None:
            break
        env.step(env.expert_action())
    images = env.images()
    info = env._info()
    tactile = env.sim.tactile.copy()
    env.close()
    return images, tactile, info


def draw(images: dict, tactile: np.ndarray, title: str, out: Path) -> None:
    rows, cols = builtin_layout().grid
    norm = np.linalg.norm(tactile, axis=-1).reshape(len(FINGERS), rows, cols)
    fig = plt.figure(figsize=(12, 6.5))
    grid = fig.add_gridspec(2, 15, height_ratios=[1.3, 1])
    for k, v in enumerate(VIEWS):
        ax = fig.add_subplot(grid[0, 5 * k: 5 * k + 5])
        ax.imshow(images[v])
        ax.set_title(v)
        ax.axis("off")
    vmax = max(float(norm.max()), 1e-3)
    for f, finger in enumerate(FINGERS):
        ax = fig.add_subplot(grid[1, 3 * f: 3 * f + 3])
        im = ax.imshow(norm[f], cmap="hot", vmin=0.0, vmax=vmax)
        ax.set_title(f"{finger}: {norm[f].sum():.2f} N")
        ax.set_xticks([])
        ax.set_yticks([0, rows - 1], ["tip", "base"])
    fig.colorbar(im, ax=fig.axes[-5:], fraction=0.02, label="taxel |f| (N)")
    fig.suptitle(title)
    with atomic_path(out) as tmp:
        fig.savefig(tmp, dpi=90)
    plt.close(fig)


def main(cfg: DictConfig) -> Path:
    from omegaconf import OmegaConf

    print(params_table(cfg.task, cfg.setting))
    if not cfg.image:
        return
    name = f"show_env_{cfg.task}_{cfg.setting}.png"
    out = Path(cfg.out_file) if cfg.out_file else resolve_run_dir(cfg, "show_env") / name
    given = OmegaConf.to_object(cfg.setting_params) if cfg.setting_params else None
    images, tactile, info = snapshot(cfg.task, cfg.setting, int(cfg.seed), int(cfg.expert_steps), int(cfg.image_size),
                                     given)
    title = f"{cfg.task} ({cfg.setting}, seed {cfg.seed}) after {cfg.expert_steps} expert steps: score {info['score']:.2f}"
    draw(images, tactile, title, out)
    return out
