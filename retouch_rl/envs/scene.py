"""The shared scene: table, lights, the robot, the fixed cameras, plus one task's objects."""
from __future__ import annotations

import mujoco

from retouch_rl.envs.config import SimConfig
from retouch_rl.envs.robot import add_cameras, add_robot, set_physics_options
from retouch_rl.envs.spec_utils import WORLD_CONAFFINITY, WORLD_CONTYPE, set_contact
from retouch_rl.envs.task import Task

TABLE_HALF = (0.45, 0.6, 0.02)
TABLE_CENTER = (0.5, 0.0, -0.02)  # the table top is the plane z = 0


def build_spec(task: Task, cfg: SimConfig) -> mujoco.MjSpec:
    """An ``MjSpec`` with the scene, the robot and ``task``'s objects."""
    spec = mujoco.MjSpec()
    spec.modelname = f"retouch_{task.name}"
    set_physics_options(spec, cfg)
    # Rendering on CPU: no shadow map, no multisampling (three small views at > 100 frames/s).
    spec.visual.quality.shadowsize = 0
    spec.visual.quality.offsamples = 0
    spec.visual.headlight.ambient = [0.35, 0.35, 0.35]
    spec.visual.headlight.diffuse = [0.5, 0.5, 0.5]
    world = spec.worldbody
    world.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[2, 2, 0.05], pos=[0, 0, -0.75],
                   rgba=[0.35, 0.37, 0.4, 1], contype=WORLD_CONTYPE, conaffinity=WORLD_CONAFFINITY)
    table = world.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(TABLE_HALF),
                           pos=list(TABLE_CENTER), rgba=[0.62, 0.52, 0.42, 1])
    set_contact(table, cfg, contype=WORLD_CONTYPE, conaffinity=WORLD_CONAFFINITY | 2 | 4, condim=3)
    world.add_light(name="top", pos=[0.5, 0.0, 1.6], dir=[0, 0, -1], castshadow=False,
                    diffuse=[0.6, 0.6, 0.6])
    add_robot(spec, cfg)
    add_cameras(spec)
    task.build(spec, cfg)
    return spec


def build_model(task: Task, cfg: SimConfig) -> mujoco.MjModel:
    return build_spec(task, cfg).compile()
