"""Offscreen rendering: several renderers may live side by side in one process."""
import gc

import gymnasium as gym
import numpy as np
import pytest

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


def _button_press():
    env = gym.make("retouch_rl/ButtonPress-v0", render=False).unwrapped
    env.reset(seed=0)
    return env


def test_renders_headless_when_mujoco_bound_glfw_before_the_backend_was_chosen(monkeypatch):
    # `import mujoco` before `retouch_rl.envs` binds mujoco's context class from an unset
    # MUJOCO_GL, i.e. GLFW, which needs a display.
    from mujoco.glfw import GLContext as GlfwContext
    from mujoco.rendering.classic import gl_context

    monkeypatch.setattr(gl_context, "GLContext", GlfwContext)
    env = _button_press()
    renderer = MultiViewRenderer(env.sim.model, 32)
    try:
        assert renderer.backend in ("egl", "osmesa")
        assert min(im.mean() for im in renderer.render(env.sim.data).values()) > 10.0
    finally:
        renderer.close()
        env.close()


def test_an_image_larger_than_the_offscreen_buffer_is_a_one_line_error():
    env = _button_press()
    size = env.sim.model.vis.global_.offwidth + 1
    with pytest.raises(ValueError, match=rf"renderer: image_size {size} exceeds the model's") as err:
        MultiViewRenderer(env.sim.model, size)
    assert "\n" not in str(err.value)
    env.close()


def test_each_view_is_its_own_image_of_the_render_size():
    env = _button_press()
    renderer = MultiViewRenderer(env.sim.model, 48)
    images = renderer.render(env.sim.data)
    renderer.close()
    assert list(images) == list(renderer.views)
    for view, im in images.items():
        assert im.shape == (48, 48, 3) and im.dtype == np.uint8, view
    assert not (images["front"] == images["side"]).all(), "two views share one image"
    env.close()
