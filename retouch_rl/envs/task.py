"""The ``Task`` interface and the task registry.

A task is one file under ``retouch_rl/envs/tasks/`` that subclasses ``Task`` and decorates it with
``@register_task``; the registry imports every module of that package on first use, so adding a
task touches no shared file. See ``docs/envs.md`` for a walk-through.

The life of a task inside an env (``TactileHandSim``):

1. ``build(spec, cfg)`` once: add the task's bodies, joints and geoms to the ``MjSpec``.
2. ``bind(sim)`` once, after compiling: look up ids, remember nominal model values.
3. ``reset(sim, rng)`` per episode: the robot is already at its home posture; randomize the
   task (poses, masses, friction, heights, the setting's twist) with the given generator only.
4. Per control step: ``before_step(sim)`` (e.g. apply a disturbance force), the physics, then
   ``evaluate(sim)`` which updates the rubric from sim state and returns a ``TaskStatus``.
5. ``expert(sim)`` at any time: the scripted closed-loop command ``(18,)`` from privileged state.
"""
from __future__ import annotations

import importlib
from abc import ABC, abstractmethod
import pkgutil
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, ClassVar, Iterator

import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    import mujoco

    from retouch_rl.envs.config import SimConfig
    from retouch_rl.envs.sim import TactileHandSim

# The seven tasks of the paper [SPEC 7], in task-id order.
TASKS = (
    "PipettePress",
    "BottleGrasp",
    "CobGrasp",
    "SpongeWipe",
    "ButtonPress",
    "CabinetRetrieval",
    "LiquidTransfer",
)


@dataclass
class TaskStatus:
    """The rubric's view of the current state.

    Attributes:
        credit: score earned so far in [0, 1]; never decreases within an episode.
        success: the task is complete (full credit); the env terminates.
        rubric: named rubric items -> whether each is earned (for ``info`` and videos).
    """

    credit: float = 0.0
    success: bool = False
    rubric: dict[str, bool] = field(default_factory=dict)


class Task(ABC):
    """Base class of a task. Subclasses set the class attributes and implement the hooks."""

    name: ClassVar[str] = ""
    instruction: ClassVar[str] = ""
    settings: ClassVar[tuple[str, ...]] = ("standard",)
    timeout_s: ClassVar[float] = 60.0

    def __init__(self, setting: str = "standard"):
        if setting not in self.settings:
            raise ValueError(f"task {self.name}: unknown setting {setting!r}; valid settings: {list(self.settings)}")
        self.setting = setting
        self.status = TaskStatus()

    # ---- hooks ---------------------------------------------------------------------------------
    @abstractmethod
    def build(self, spec: "mujoco.MjSpec", cfg: "SimConfig") -> None:
        """Add the task's objects to ``spec`` (world frame: table top at z = 0, robot at the origin)."""

    def bind(self, sim: "TactileHandSim") -> None:
        """Look up model ids after compile. Default: nothing."""

    def reset(self, sim: "TactileHandSim", rng: np.random.Generator) -> None:
        """Randomize the episode from ``rng`` alone. Subclasses call ``super().reset`` first."""
        self.status = TaskStatus()

    def before_step(self, sim: "TactileHandSim") -> None:
        """Called before each control step's physics (disturbances, dynamic lights). Default: nothing."""

    @abstractmethod
    def evaluate(self, sim: "TactileHandSim") -> TaskStatus:
        """Update and return the rubric status from the current sim state (use ``award``)."""

    @abstractmethod
    def expert(self, sim: "TactileHandSim") -> np.ndarray:
        """The scripted expert's ``(18,)`` absolute joint command at the current state.

        Closed loop: it must act sensibly from any reachable state (DAgger queries it on the
        learner's states), so derive the phase from the state, not from a clock alone."""

    # ---- helpers -------------------------------------------------------------------------------
    def award(self, credit: float, success: bool = False, **rubric: bool) -> TaskStatus:
        """Record the credit of the current state, keeping the episode's best (credit never drops)."""
        best = max(self.status.credit, float(credit))
        merged = {k: self.status.rubric.get(k, False) or v for k, v in rubric.items()}
        self.status = TaskStatus(min(best, 1.0), self.status.success or success, merged)
        return self.status


class UnknownTaskError(ValueError, KeyError):
    """An unknown or not-yet-implemented task name. A ``ValueError`` for callers, and a ``KeyError``
    so that ``name in SETTINGS`` and ``SETTINGS.get(name)`` behave like a dict's."""

    def __str__(self) -> str:
        return str(self.args[0])


_REGISTRY: dict[str, type[Task]] = {}
_LOADED = False


def register_task(cls: type[Task]) -> type[Task]:
    """Class decorator: make a ``Task`` subclass available to ``make_env`` by its ``name``."""
    if cls.name not in TASKS:
        raise ValueError(f"register_task: {cls.__name__}.name = {cls.name!r} is not one of {list(TASKS)}")
    if "standard" not in cls.settings:
        raise ValueError(f"register_task: {cls.name} settings {cls.settings} must include 'standard'")
    _REGISTRY[cls.name] = cls
    return cls


def _load_tasks() -> None:
    """Import every module in ``retouch_rl.envs.tasks``; each registers its task."""
    global _LOADED
    if _LOADED:
        return
    from retouch_rl.envs import tasks

    for info in pkgutil.iter_modules(tasks.__path__):
        importlib.import_module(f"{tasks.__name__}.{info.name}")
    _LOADED = True


def registered_tasks() -> tuple[str, ...]:
    """Names of the tasks implemented so far, in ``TASKS`` order."""
    _load_tasks()
    return tuple(t for t in TASKS if t in _REGISTRY)


def task_class(name: str) -> type[Task]:
    """The ``Task`` class registered under ``name``; a ``ValueError`` lists the valid names."""
    _load_tasks()
    if name not in _REGISTRY:
        if name in TASKS:
            raise UnknownTaskError(f"task {name!r} is not implemented in this build; available: {list(registered_tasks())}")
        raise UnknownTaskError(f"unknown task {name!r}; valid tasks: {list(TASKS)}")
    return _REGISTRY[name]


def make_task(name: str, setting: str = "standard") -> Task:
    return task_class(name)(setting)


def task_id(name: str) -> int:
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; valid tasks: {list(TASKS)}")
    return TASKS.index(name)


class _Settings(Mapping):
    """``SETTINGS[task]``: the valid settings of each implemented task ("standard" first)."""

    def __getitem__(self, name: str) -> tuple[str, ...]:
        return task_class(name).settings

    def __contains__(self, name: object) -> bool:
        return name in registered_tasks()

    def __iter__(self) -> Iterator[str]:
        return iter(registered_tasks())

    def __len__(self) -> int:
        return len(registered_tasks())

    def __repr__(self) -> str:
        return repr(dict(self.items()))


SETTINGS: Mapping[str, tuple[str, ...]] = _Settings()
