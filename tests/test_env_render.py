"""Offscreen rendering: several renderers may live side by side in one process."""
import gc

import gymnasium as gym

import retouch_rl.envs  # noqa: F401  (registers the gymnasium ids)
from retouch_rl.envs.render import MultiViewRenderer


def test_closing_one_renderer_leaves_another_rendering():
    env = gym.make("retouch_rl/ButtonPress-v0", render=False).unwrapped
    env.reset(seed=0)
    model, data = env.sim.model, env.sim.data
    first, second = MultiViewRenderer(model, 32), MultiViewRenderer(model, 32)
    before = second.render(data)
    first.close()
    del first
    gc.collect()
    after = second.render(data)
    for view in before:
        assert before[view].mean() > 10.0, f"{view} rendered black"
        assert (after[view] == before[view]).all(), f"{view} changed after another renderer closed"
    second.close()
    env.close()
