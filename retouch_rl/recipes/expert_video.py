"""Write an mp4 of a scripted-expert rollout, with the tactile pads and the score over time.

``retouch-rl expert-video task=ButtonPress [setting=standard seed=0 max_steps=1500 out_file=v.mp4]``:
each frame shows the wrist/front/side views, a heat-map of the five pads' taxel forces, and the
rubric credit so far as a curve (green once the task is complete).
"""
from __future__ import annotations

from pathlib import Path

import imageio.v2 as imageio
import numpy as np
from omegaconf import DictConfig

from retouch_rl.atomic import atomic_path
from retouch_rl.envs.gym_env import TactileHandEnv
from retouch_rl.envs.visualize import pad_to_width, score_strip, tactile_heatmaps, views_row
from retouch_rl.training.runtime import resolve_run_dir


def rollout_frames(env: TactileHandEnv, seed: int, max_steps: int, every: int):
    """Yield ``(frame (H, W, 3) uint8, info)`` every ``every`` control steps of the expert's episode."""
    env.reset(seed=seed)
    scores: list[float] = []
    step = 0
    while True:
        info = env._info()
        scores.append(info["score"])
        if step % every == 0 or env.sim.termination is not None:
            views = views_row(env.images())
            width = views.shape[1]
            heat = pad_to_width(tactile_heatmaps(env.sim.tactile, height=views.shape[0] // 3), width)
            yield np.concatenate([views, heat, score_strip(scores, width)], 0), info
        if env.sim.termination is not None or step >= max_steps:
            return
        env.step(env.expert_action())
        step += 1


def write_video(frames, out: Path, fps: int) -> dict:
    info: dict = {}
    with atomic_path(out) as tmp, imageio.get_writer(tmp, fps=fps, codec="libx264", macro_block_size=1) as writer:
        for frame, info in frames:  # noqa: B007  the last step's info is the episode's outcome
            writer.append_data(frame)
    return info


def main(cfg: DictConfig) -> Path:
    name = f"expert_{cfg.task}_{cfg.setting}_seed{cfg.seed}.mp4"
    out = Path(cfg.out_file) if cfg.out_file else resolve_run_dir(cfg, "expert_video") / name
    env = TactileHandEnv(cfg.task, cfg.setting, render=False, image_size=int(cfg.image_size))
    every = max(1, int(cfg.every))
    fps = max(1, round(1.0 / (env.control_dt * every)))
    info = write_video(rollout_frames(env, int(cfg.seed), int(cfg.max_steps), every), out, fps)
    env.close()
    print(f"final score {info.get('score', 0.0):.2f} ({info.get('termination') or 'max_steps'})")
    return out
