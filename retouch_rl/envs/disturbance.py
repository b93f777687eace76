"""Disturbances any task can be run under: random pushes and a friction drop on its object.

DAgger-style finetuning (``retouch-rl dagger``) drives the policy into states the demonstrations
never visited; these are two of the ways, beside the tasks' own settings (a pull, a sensor fault):

- **pushes**: from ``push_after_s`` on, a push starts at each control step with probability
  ``push_prob``; it applies a
  horizontal force of ``push_force`` N (drawn per push, in a random direction) to the object for
  ``push_steps`` control steps, through MuJoCo's ``xfrc_applied`` (so it acts every physics step);
- **friction drop**: with probability ``friction_drop_prob`` per episode, at a sim time drawn from
  ``friction_drop_s``, the object's sliding friction is scaled by ``friction_scale`` (a wet or
  oily surface) for the rest of the episode.

The object is the task's ``disturbed_body`` (the bottle, the cob, ...); a task without one is
pushed at the hand. Draws come from the episode's own stream (``reset``), so a seeded episode
repeats. ``calm`` removes every disturbance from a simulation, as the DAgger labeller's
counterfactual copy needs.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np

HAND_BODY = "hand"  # pushed when the task names no object


@dataclass(frozen=True)
class DisturbanceConfig:
    """Pushes and a friction drop (module docstring); the default disturbs nothing."""

    push_prob: float = 0.0  # per control step
    push_force: tuple[float, float] = (2.0, 6.0)  # N, horizontal, drawn per push
    push_steps: int = 10  # control steps one push lasts
    push_after_s: float = 2.0  # sim time before which nothing is pushed (the reach and the grasp), s
    friction_drop_prob: float = 0.0  # per episode
    friction_scale: tuple[float, float] = (0.5, 0.8)  # the object's friction is multiplied by this
    friction_drop_s: tuple[float, float] = (1.0, 4.0)  # sim time of the drop, s

    @property
    def active(self) -> bool:
        return self.push_prob > 0 or self.friction_drop_prob > 0

    def validate(self) -> DisturbanceConfig:
        for name in ("push_prob", "friction_drop_prob"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"disturbance.{name}: expected a probability in [0, 1], got {getattr(self, name)}")
        for name, low in (("push_force", 0.0), ("friction_scale", 0.0), ("friction_drop_s", 0.0)):
            pair = getattr(self, name)
            if len(pair) != 2 or not low <= pair[0] <= pair[1] or not np.isfinite(pair).all():
                raise ValueError(f"disturbance.{name}: expected a finite (low, high) range with {low} <= low <= high, "
                                 f"got {pair!r}")
        if self.friction_scale[1] > 1.0:
            raise ValueError(f"disturbance.friction_scale: a drop scales friction by at most 1, got {self.friction_scale!r}")
        if not self.push_after_s >= 0:
            raise ValueError(f"disturbance.push_after_s: expected >= 0 s, got {self.push_after_s}")
        if self.push_steps < 1:
            raise ValueError(f"disturbance.push_steps: expected >= 1, got {self.push_steps}")
        return self

    @classmethod
    def from_dict(cls, values) -> DisturbanceConfig:
        """From a config mapping (unknown keys are refused by name)."""
        values = dict(values or {})
        known = set(cls.__dataclass_fields__)
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"disturbance: unknown keys {unknown}; valid: {sorted(known)}")
        values = {k: tuple(float(x) for x in v) if isinstance(v, (list, tuple)) else v for k, v in values.items()}
        return replace(cls(), **values).validate()

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


class Disturbances:
    """The disturbances of one simulation; ``reset`` per episode, ``apply`` before each step's physics."""

    def __init__(self, cfg: DisturbanceConfig, model, body: int) -> None:
        self.cfg, self.body = cfg.validate(), int(body)
        self.geoms = np.flatnonzero(model.body_rootid[model.geom_bodyid] == model.body_rootid[self.body])
        self.friction = model.geom_friction[self.geoms, 0].copy()
        self.rng = np.random.default_rng(0)
        self.push_left, self.push = 0, np.zeros(3)
        self.drop_at: float | None = None
        self.drop_scale = 1.0
        self.pushes = 0  # pushes started this episode (for tests and logs)

    def reset(self, sim, rng: np.random.Generator) -> None:
        """A new episode: restore the friction the task set, draw the drop, stop any push."""
        self.rng = rng
        self.friction = sim.model.geom_friction[self.geoms, 0].copy()  # the task's reset may have drawn it
        self.push_left, self.pushes = 0, 0
        sim.data.xfrc_applied[self.body] = 0.0
        c = self.cfg
        self.drop_at = float(rng.uniform(*c.friction_drop_s)) if rng.random() < c.friction_drop_prob else None
        self.drop_scale = float(rng.uniform(*c.friction_scale))

    def apply(self, sim) -> None:
        c, d = self.cfg, sim.data
        if self.drop_at is not None and sim.time >= self.drop_at:
            sim.model.geom_friction[self.geoms, 0] = self.friction * self.drop_scale
            self.drop_at = None
        if self.push_left == 0 and c.push_prob > 0 and sim.time >= c.push_after_s and self.rng.random() < c.push_prob:
            angle = self.rng.uniform(0.0, 2.0 * np.pi)
            self.push = self.rng.uniform(*c.push_force) * np.array([np.cos(angle), np.sin(angle), 0.0])
            self.push_left, self.pushes = c.push_steps, self.pushes + 1
        d.xfrc_applied[self.body, :3] = self.push if self.push_left > 0 else 0.0
        self.push_left = max(self.push_left - 1, 0)

    def calm(self, sim) -> None:
        """No push now or later, and the friction the task drew (the labeller's counterfactual)."""
        sim.data.xfrc_applied[self.body] = 0.0
        sim.model.geom_friction[self.geoms, 0] = self.friction
        self.push_left, self.drop_at = 0, None
        self.cfg = replace(self.cfg, push_prob=0.0, friction_drop_prob=0.0)


def disturbed_body(sim) -> int:
    """The body disturbances act on: the task's ``disturbed_body``, else the hand."""
    return sim.body_id(getattr(sim.task, "disturbed_body", None) or HAND_BODY)
