"""Simulation settings shared by every task: control rate, solver, contact and safety limits.

The solver settings are the ones measured to hold a 0.2 kg cylinder with about 0.01 mm of slip over
2 s (see ``docs/envs.md``): elliptic friction cones, ``impratio`` 10, torsional friction
(``condim`` 4) on pads and objects, a stiffer contact time constant of 4 ms on robot and object
geoms, and a few no-slip iterations.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

from retouch_rl.envs.disturbance import DisturbanceConfig
from retouch_rl.envs.sensor import SensorConfig


@dataclass(frozen=True)
class SimConfig:
    """Physics, control and safety settings of one env.

    Attributes:
        timestep: physics step, s.
        substeps: physics steps per control step; ``control_dt = timestep * substeps``.
        impratio: ratio of frictional to normal constraint impedance (elliptic cones).
        noslip_iterations: post-solve no-slip iterations (removes creep in held objects).
        contact_solref: ``(timeconst, dampratio)`` of robot and object contacts.
        friction: ``(slide, torsion, roll)`` friction of pads and objects.
        tactile_sigma: width (m) of the Gaussian that spreads a contact over its pad's taxels
            when one pad carries several contacts.
        slip_speed: local sliding speed (m/s, the tactile sensor's slip channels) above which a
            taxel counts as slipping from the start of the stick/slip solve.
        sensor: the tactile sensor model (noise, offset, drift, saturation, latency, dead taxels).
        disturbance: random pushes and a friction drop on the task's object (off by default).
        max_contact_force: protective stop above this contact force on the robot, N.
        joint_limit_margin: protective stop when a joint passes its range by this much, rad.
        max_joint_speed: instability stop above this joint speed, rad/s.
        workspace_low / workspace_high: the hand's palm must stay inside this box, m.
        image_size: camera image height = width, pixels (96 default, 224 paper).
    """

    timestep: float = 0.002
    substeps: int = 10
    impratio: float = 10.0
    noslip_iterations: int = 3
    iterations: int = 50
    contact_solref: tuple[float, float] = (0.004, 1.0)
    friction: tuple[float, float, float] = (1.0, 0.01, 0.0001)
    tactile_sigma: float = 0.003
    slip_speed: float = 0.005
    sensor: SensorConfig = field(default_factory=SensorConfig)
    disturbance: DisturbanceConfig = field(default_factory=DisturbanceConfig)
    max_contact_force: float = 400.0
    joint_limit_margin: float = 0.2
    max_joint_speed: float = 60.0
    workspace_low: tuple[float, float, float] = (-0.2, -0.7, -0.02)
    workspace_high: tuple[float, float, float] = (1.1, 0.7, 1.2)
    image_size: int = 96

    @property
    def control_dt(self) -> float:
        return self.timestep * self.substeps

    def validate(self) -> SimConfig:
        if self.timestep <= 0 or self.substeps < 1:
            raise ValueError(
                f"SimConfig: timestep must be > 0 and substeps >= 1, got {self.timestep}, {self.substeps}"
            )
        if self.image_size < 16:
            raise ValueError(f"SimConfig.image_size: expected >= 16 pixels, got {self.image_size}")
        if not isinstance(self.sensor, SensorConfig):
            raise ValueError(f"SimConfig.sensor: expected a SensorConfig, got {type(self.sensor).__name__}")
        self.sensor.validate()
        if not isinstance(self.disturbance, DisturbanceConfig):
            raise ValueError(f"SimConfig.disturbance: expected a DisturbanceConfig, got {type(self.disturbance).__name__}")
        self.disturbance.validate()
        return self

    def with_(self, **kw) -> SimConfig:
        """A copy with some fields changed (unknown names raise ``TypeError``)."""
        return replace(self, **kw).validate()


CONTROL_DT = SimConfig().control_dt  # 0.02 s: 50 Hz control, 10 physics steps of 2 ms
