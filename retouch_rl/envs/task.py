"""The ``Task`` interface and the task registry.

A task is a ``Task`` subclass decorated with ``@register_task``, in any file. The seven paper tasks
live in ``retouch_rl/envs/tasks/``; the registry imports that package on first use. A task of
your own is registered by importing its file before ``make_env`` (``@register_task`` runs then),
by an installed package's entry point in the ``retouch_rl.tasks`` group (loaded on first use), or
by a recipe's ``task_modules=[path/to/my_task.py, my_pkg.tasks]`` (``load_task_modules``). The
sources loaded that way are exported in ``RETOUCH_RL_TASK_MODULES`` so that spawned worker
processes re-import them. See ``docs/envs.md`` for a walk-through.

Task ids are positions in a task list: a dataset's ``tasks`` (its meta), a policy's
``PolicyConfig.task_names``, an env's ``task_names``. The default list is ``TASKS``, with a task of
your own appended after the seven (``default_task_names``).

The life of a task inside an env (``TactileHandSim``):

1. ``build(spec, cfg)`` once: add the task's bodies, joints and geoms to the ``MjSpec``.
2. ``bind(sim)`` once, after compiling: look up ids, remember nominal model values.
3. ``reset(sim, rng)`` per episode: the robot is already at its home posture; randomize what the
   cameras may show (poses, heights) from ``rng`` and the hidden physical properties (masses,
   springs, friction, limits) from ``self.hidden_rng`` with ``set_hidden``, so two episodes can
   differ in their hidden properties alone.
4. Per control step: ``before_step(sim)`` (e.g. apply a disturbance force), the physics, then
   ``evaluate(sim)`` which updates the rubric from sim state and returns a ``TaskStatus``.
5. ``expert(sim, blind=None)`` at any time: the scripted closed-loop command ``(18,)``. With
   ``blind`` set it is the *force-blind* expert of the touch audit: the same controller, with its
   one force or travel parameter fixed at ``blind``, run under ``sim.blindfold()`` where touch,
   contact forces and the hidden properties raise ``BlindfoldError``.

Settings are data (``retouch_rl.envs.params``): ``params[setting]`` declares each setting's
parameters; the values of an episode are ``self.p``.
"""
from __future__ import annotations

import importlib
import importlib.metadata
import importlib.util
import os
import pkgutil
import sys
import zlib
from abc import ABC, abstractmethod
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from retouch_rl.envs.params import Param, ParamValues, resolve
from retouch_rl.envs.sensor import SENSOR_FAULTS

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
        credit: score earned so far in [0, 1]. It only drops where the rubric takes a stage back
            (e.g. a plunger bottomed out); see ``Task.award``.
        success: the task is complete (full credit); the env terminates.
        rubric: named rubric items -> whether each is earned (for ``info`` and videos).
        failure: why the task failed for good (a broken button, a crushed bottle); the env then
            terminates with ``termination="failure"`` and ``info["reason"]`` says why.
    """

    credit: float = 0.0
    success: bool = False
    rubric: dict[str, bool] = field(default_factory=dict)
    failure: str | None = None


class BlindfoldError(RuntimeError):
    """A force-blind expert read touch, a contact force or a hidden property."""


@dataclass(frozen=True)
class BlindSweep:
    """The force-blind expert's one force or travel parameter and the fixed values it is swept
    over (at least 8, spanning what the full expert commands)."""

    name: str
    unit: str
    values: tuple[float, ...]
    doc: str = ""


class Task(ABC):
    """Base class of a task. Subclasses set the class attributes and implement the hooks."""

    name: ClassVar[str] = ""
    instruction: ClassVar[str] = ""
    settings: ClassVar[tuple[str, ...]] = ("standard",)
    timeout_s: ClassVar[float] = 60.0
    # Per setting, its parameters; "standard"'s hold in every setting (see ``params.py``).
    params: ClassVar[dict[str, dict[str, Param]]] = {}
    # The force-blind expert's swept parameter (the touch audit); None: the task has none yet.
    blind: ClassVar[BlindSweep | None] = None
    # The body the pushes and friction drops of ``envs/disturbance.py`` act on; None: the hand.
    disturbed_body: ClassVar[str | None] = None

    def __init__(self, setting: str = "standard", setting_params: Mapping | None = None):
        valid = self.all_settings()
        if setting not in valid:
            raise ValueError(f"task {self.name}: unknown setting {setting!r}; valid settings: {list(valid)}")
        self.setting = setting
        self.status = TaskStatus()
        self.configure(setting_params)
        self._hidden: dict[str, float] = {}
        self._blindfolded = False
        self.hidden_rng = np.random.default_rng(0)

    @classmethod
    def all_settings(cls) -> tuple[str, ...]:
        """The task's own settings, then the sensor-fault settings every task has."""
        return tuple(cls.settings) + tuple(f for f in SENSOR_FAULTS if f not in cls.settings)

    @classmethod
    def param_spec(cls, setting: str = "standard") -> dict[str, Param]:
        """The parameters of ``setting``: the standard ones, then the setting's own."""
        spec = dict(cls.params.get("standard", {}))
        spec.update(cls.params.get(setting, {}) if setting != "standard" else {})
        spec.update(SENSOR_FAULTS.get(setting, {}))
        return spec

    def configure(self, setting_params: Mapping | None = None) -> ParamValues:
        """Set this setting's parameter values (defaults overridden by ``setting_params``)."""
        self.p = resolve(self.param_spec(self.setting), setting_params, f"task {self.name} ({self.setting})")
        return self.p

    @property
    def physical_setting(self) -> str:
        """The setting the task's physics follows: a sensor fault changes only the sensor."""
        return "standard" if self.setting in SENSOR_FAULTS and self.setting not in self.settings else self.setting

    # ---- hidden properties ---------------------------------------------------------------------
    def set_hidden(self, **values: float) -> None:
        """Record this episode's hidden physical properties (what no camera shows)."""
        self._hidden.update({k: float(v) for k, v in values.items()})

    @property
    def hidden(self) -> Mapping[str, float]:
        """This episode's hidden properties; refused to a force-blind expert."""
        if self._blindfolded:
            raise BlindfoldError(f"{self.name}: the force-blind expert read a hidden property")
        return dict(self._hidden)

    # ---- hooks ---------------------------------------------------------------------------------
    @abstractmethod
    def build(self, spec: mujoco.MjSpec, cfg: SimConfig) -> None:
        """Add the task's objects to ``spec`` (world frame: table top at z = 0, robot at the origin)."""

    def bind(self, sim: TactileHandSim) -> None:  # noqa: B027  an optional hook, not an abstract one
        """Look up model ids after compile. Default: nothing."""

    def reset(self, sim: TactileHandSim, rng: np.random.Generator) -> None:
        """Randomize the episode: what may be seen from ``rng``, the hidden properties from
        ``self.hidden_rng``. Subclasses call ``super().reset`` first."""
        self.status = TaskStatus()
        self._hidden = {}

    def before_step(self, sim: TactileHandSim) -> None:  # noqa: B027  an optional hook
        """Called before each control step's physics (disturbances, dynamic lights). Default: nothing."""

    def calm(self, sim: TactileHandSim) -> None:  # noqa: B027  an optional hook
        """Switch this task's own disturbance off for the rest of the episode (a pull, a push): the
        DAgger labeller asks the expert what it would do from a state without it. Default: nothing."""

    def pulling(self) -> bool:
        """True while the task's own pull acts on its object (the contact metrics' pull onset).
        Default: no pull."""
        return False

    @abstractmethod
    def evaluate(self, sim: TactileHandSim) -> TaskStatus:
        """Update and return the rubric status from the current sim state (use ``award``)."""

    @abstractmethod
    def expert(self, sim: TactileHandSim, blind: float | None = None) -> np.ndarray:
        """The scripted expert's ``(18,)`` absolute joint command at the current state.

        Closed loop: it must act sensibly from any reachable state (DAgger queries it on the
        learner's states), so derive the phase from the state, not from a clock alone. With
        ``blind`` set, the force-blind variant (see the module docstring)."""

    # ---- helpers -------------------------------------------------------------------------------
    def award(self, credit: float, success: bool = False, failure: str | None = None, keep_best: bool = True,
              **rubric: bool) -> TaskStatus:
        """Record the credit of the current state.

        By default the episode keeps its best credit and rubric items once earned stay earned;
        ``keep_best=False`` sets the credit and items as given (a stage lost by overshooting).
        ``failure`` ends the episode for good with that reason."""
        if keep_best:
            credit = max(self.status.credit, float(credit))
            rubric = {k: self.status.rubric.get(k, False) or v for k, v in rubric.items()}
        self.status = TaskStatus(min(float(credit), 1.0), self.status.success or success, dict(rubric),
                                 self.status.failure or failure)
        return self.status


class UnknownTaskError(ValueError, KeyError):
    """An unknown or not-yet-implemented task name. A ``ValueError`` for callers, and a ``KeyError``
    so that ``name in SETTINGS`` and ``SETTINGS.get(name)`` behave like a dict's."""

    def __str__(self) -> str:
        return str(self.args[0])


_REGISTRY: dict[str, type[Task]] = {}
_LOADED = False
_BROKEN: dict[str, Exception] = {}  # task module -> why it failed to import
BUILTIN_PACKAGE = "retouch_rl.envs.tasks"
ENTRY_POINT_GROUP = "retouch_rl.tasks"  # installed plugins: each entry point names a module or a Task class
TASK_MODULES_ENV = "RETOUCH_RL_TASK_MODULES"  # os.pathsep-separated task sources, read by every new process


def register_task(cls: type[Task]) -> type[Task]:
    """Class decorator: make a ``Task`` subclass available to ``make_env`` by its ``name``.

    The name must be a Python identifier (it appears in env ids and file names) and may not be a
    built-in task's unless the class is that built-in one; registering the same class again (a
    reimported module) replaces it."""
    if not (isinstance(cls, type) and issubclass(cls, Task)):
        raise ValueError(f"register_task: expected a Task subclass, got {cls!r}")
    where = f"{cls.__module__}.{cls.__qualname__}"
    if not isinstance(cls.name, str) or not cls.name.isidentifier():
        raise ValueError(f"register_task: {where}.name = {cls.name!r}; expected a Python identifier such as 'MyTask'")
    if cls.name in TASKS and not cls.__module__.startswith(BUILTIN_PACKAGE + "."):
        raise ValueError(f"register_task: {where}.name = {cls.name!r} is a built-in task's name; choose another")
    old = _REGISTRY.get(cls.name)
    if old is not None and (old.__module__, old.__qualname__) != (cls.__module__, cls.__qualname__):
        raise ValueError(f"register_task: task {cls.name!r} is already registered by "
                         f"{old.__module__}.{old.__qualname__}; {where} needs another name")
    if "standard" not in cls.settings:
        raise ValueError(f"register_task: {cls.name} settings {cls.settings} must include 'standard'")
    _REGISTRY[cls.name] = cls
    _register_gym_id(cls.name)
    _export_source(cls.__module__)
    return cls


def _export_source(module: str) -> None:
    """Name a plainly imported task module in ``RETOUCH_RL_TASK_MODULES``, so that spawned workers
    import it too (``load_task_modules`` exports files itself; a script's ``__main__`` is rerun by
    spawn anyway; the built-ins load by themselves)."""
    if module == "__main__" or module.startswith((BUILTIN_PACKAGE + ".", "retouch_rl_user_tasks.", "__mp_main__")):
        return
    known = _env_sources()
    if module not in known:
        os.environ[TASK_MODULES_ENV] = os.pathsep.join([*known, module])


def _register_gym_id(name: str) -> None:
    """``gymnasium.make("retouch_rl/<name>-v0")`` for every registered task."""
    import gymnasium as gym

    env_id = f"retouch_rl/{name}-v0"
    if env_id not in gym.registry:
        gym.register(id=env_id, entry_point="retouch_rl.envs.gym_env:TactileHandEnv", kwargs={"task": name},
                     max_episode_steps=None,  # the env truncates at the task's own timeout
                     disable_env_checker=True)


def _load_tasks() -> None:
    """Import the built-in tasks, the ``retouch_rl.tasks`` entry points and the sources named in
    ``RETOUCH_RL_TASK_MODULES``; each registers its tasks. A module that fails to import is
    remembered, so one broken task file does not take the others down; asking for a task that is
    not registered then names the failure."""
    global _LOADED
    if _LOADED:
        return
    _LOADED = True  # first: a task module that asks the registry does not recurse
    from retouch_rl.envs import tasks

    for info in pkgutil.iter_modules(tasks.__path__):
        _try_import(f"{tasks.__name__}.{info.name}", lambda m=f"{tasks.__name__}.{info.name}": importlib.import_module(m))
    for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP):
        _try_import(f"entry point {ep.name} = {ep.value}", lambda ep=ep: _register_loaded(ep.load()))
    for source in _env_sources():
        _try_import(source, lambda source=source: import_task_source(source))


def _try_import(label: str, load) -> None:
    try:
        load()
    except Exception as err:  # noqa: BLE001 - reported when a task is asked for
        _BROKEN[label] = err


def _register_loaded(obj) -> None:
    """An entry point may name a module (its classes register themselves) or a Task class."""
    if isinstance(obj, type) and issubclass(obj, Task) and _REGISTRY.get(obj.name) is not obj:
        register_task(obj)


def _env_sources() -> list[str]:
    return [s for s in os.environ.get(TASK_MODULES_ENV, "").split(os.pathsep) if s]


def _is_file_source(source: str) -> bool:
    return source.endswith(".py") or "/" in source or os.sep in source


def import_task_source(source: str):
    """Import one task source: a ``.py`` file (by path, under a module name derived from its
    absolute path, so importing it twice runs it once) or a dotted module name."""
    if not _is_file_source(source):
        return importlib.import_module(source)
    path = Path(source).resolve()
    name = f"retouch_rl_user_tasks.{path.stem}_{zlib.crc32(str(path).encode()):08x}"
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # before running it: dataclasses and pickling look the module up
    try:
        spec.loader.exec_module(module)
    except BaseException:
        sys.modules.pop(name, None)
        raise
    return module


def load_task_modules(sources, field: str = "task_modules") -> list[str]:
    """Import the task sources of a recipe's ``task_modules`` (``None``, or a list of ``.py`` file
    paths and dotted module names), export them in ``RETOUCH_RL_TASK_MODULES`` for worker processes,
    and return them (file paths made absolute). Every failure is one ``ValueError`` naming ``field``."""
    if sources is None:
        return []
    if isinstance(sources, str):  # one source, or "a.py,b.py" as typed on a command line
        sources = [s.strip() for s in sources.split(",")]
    if not isinstance(sources, Sequence) or not all(isinstance(s, str) and s for s in sources):
        raise ValueError(f"{field}: expected a list of task files or modules, e.g. [examples/tutorial_task.py, "
                         f"my_pkg.tasks], got {sources!r}")
    _load_tasks()  # the built-ins first: a user file may import them
    loaded = []
    for source in sources:
        if _is_file_source(source):
            if not source.endswith(".py"):
                raise ValueError(f"{field}: {source!r} is not a .py file (expected a task file or a dotted module name)")
            if not Path(source).is_file():
                raise ValueError(f"{field}: no such task file {source!r} (relative paths start at {Path.cwd()})")
            source = str(Path(source).resolve())
        try:
            import_task_source(source)
        except ModuleNotFoundError as err:
            raise ValueError(f"{field}: cannot import {source!r} ({err}); expected a .py file or an importable module name") from err
        except Exception as err:
            why = " ".join(str(err).split())
            raise ValueError(f"{field}: importing {source!r} failed: {type(err).__name__}: {why}") from err
        loaded.append(source)
    known = _env_sources()
    os.environ[TASK_MODULES_ENV] = os.pathsep.join(known + [s for s in loaded if s not in known])
    return loaded


def registered_tasks() -> tuple[str, ...]:
    """Names of the registered tasks: the built-ins in ``TASKS`` order, then the others in the
    order they were registered."""
    _load_tasks()
    return tuple(t for t in TASKS if t in _REGISTRY) + tuple(t for t in _REGISTRY if t not in TASKS)


def task_class(name: str) -> type[Task]:
    """The ``Task`` class registered under ``name``; a ``ValueError`` lists the valid names."""
    _load_tasks()
    if name not in _REGISTRY:
        if _BROKEN:
            why = "; ".join(f"{m}: {type(e).__name__}: {' '.join(str(e).split())}" for m, e in _BROKEN.items())
            raise UnknownTaskError(f"task {name!r} is not registered; these task modules failed to import: {why}")
        if name in TASKS:
            raise UnknownTaskError(f"task {name!r} is not implemented in this build; available: {list(registered_tasks())}")
        raise UnknownTaskError(f"unknown task {name!r}; valid tasks: {list(registered_tasks())} (a task of your own: "
                               "task_modules=[my_task.py], register_task before make_env, or a retouch_rl.tasks entry point)")
    return _REGISTRY[name]


def make_task(name: str, setting: str = "standard", setting_params: Mapping | None = None) -> Task:
    return task_class(name)(setting, setting_params)


def task_setting_params(setting_params: Mapping | None, task: str) -> dict | None:
    """``task``'s overrides in ``setting_params``: a mapping keyed by task names
    (``{ButtonPress: {x: 0.56}, CobGrasp: {height: 0.05}}``) gives each named task its own and the
    others none; any other mapping (``{height: 0.06}``) applies to every task."""
    if not setting_params:
        return None
    named = [k for k in setting_params if k in registered_tasks()]
    if named and len(named) != len(setting_params):
        raise ValueError(f"setting_params: mixes task names {named} with parameters "
                         f"{sorted(set(setting_params) - set(named))}; key it by task or by parameter, not both")
    if not named:
        return dict(setting_params)
    given = setting_params.get(task)
    return dict(given) if given else None


def default_task_names(name: str) -> tuple[str, ...]:
    """The task list an env of ``name`` numbers its ``task_id`` in when given none: ``TASKS``, with
    a task of your own appended (the list ``collect`` writes for one such task)."""
    return TASKS if name in TASKS else (*TASKS, name)


def task_id(name: str, names: Sequence[str] | None = None) -> int:
    """``name``'s position in the task list ``names`` (default: ``default_task_names(name)``)."""
    names = tuple(names) if names is not None else default_task_names(name)
    if name not in names:
        raise ValueError(f"task_names: task {name!r} is not in the task list {list(names)}")
    return names.index(name)


class _Settings(Mapping):
    """``SETTINGS[task]``: the valid settings of each implemented task ("standard" first)."""

    def __getitem__(self, name: str) -> tuple[str, ...]:
        return task_class(name).all_settings()

    def __contains__(self, name: object) -> bool:
        return name in registered_tasks()

    def __iter__(self) -> Iterator[str]:
        return iter(registered_tasks())

    def __len__(self) -> int:
        return len(registered_tasks())

    def __repr__(self) -> str:
        return repr(dict(self.items()))


SETTINGS: Mapping[str, tuple[str, ...]] = _Settings()
