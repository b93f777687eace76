"""Settings as data: the named, documented parameters of a task's settings.

Each task declares, per setting, the parameters that shape it (a pull's rate, a board's heights,
a hidden property's range) as ``Param`` entries with a default, a training range and a test range.
The ``standard`` setting's parameters hold in every setting; a setting adds its own. Values are
chosen at construction (``make_env(..., setting_params={...})``) and may change per episode
(``reset(options={"setting_params": {...}})``), so an unseen magnitude is evaluated without
editing code. ``retouch-rl show-env task=X setting=Y`` prints the table.

A value is a number, or a ``(low, high)`` range from which the task draws per episode, or a tuple
of choices (``choices=True``).
"""
from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass

Value = float | tuple[float, ...]


@dataclass(frozen=True)
class Param:
    """One setting parameter.

    Attributes:
        default: the value used when none is given.
        doc: what it is, with its unit.
        train: the values demonstrations are collected with (``None``: the default).
        test: the values the setting is evaluated with (``None``: the same as ``train``).
        choices: the value is a tuple of discrete choices rather than a ``(low, high)`` range.
        minimum: the smallest physically valid number (values below it are refused).
    """

    default: Value
    doc: str
    train: Value | None = None
    test: Value | None = None
    choices: bool = False
    minimum: float = -math.inf

    def check(self, name: str, value) -> Value:
        """``value`` as a float or a tuple of floats; a ``ValueError`` names ``name`` and the rule."""
        shape = "a tuple of choices" if self.choices else ("a (low, high) range" if _is_seq(self.default) else "a number")
        if _is_seq(value):
            nums = tuple(float(v) for v in value)
            if not self.choices and len(nums) != 2:
                raise ValueError(f"setting_params.{name}: expected {shape}, got {value!r}")
            if not self.choices and nums[0] > nums[1]:
                raise ValueError(f"setting_params.{name}: range low {nums[0]} > high {nums[1]}")
        elif isinstance(value, (int, float)) and not isinstance(value, bool):
            nums = (float(value),)
        else:
            raise ValueError(f"setting_params.{name}: expected {shape}, got {value!r}")
        bad = [v for v in nums if not math.isfinite(v) or v < self.minimum]
        if bad:
            raise ValueError(f"setting_params.{name}: expected finite values >= {self.minimum}, got {value!r}")
        return nums if _is_seq(value) else nums[0]


def _is_seq(v) -> bool:
    return isinstance(v, (tuple, list))


class ParamValues(Mapping):
    """The chosen values of one setting's parameters: read-only, by key or attribute."""

    def __init__(self, values: dict[str, Value]):
        self._values = dict(values)

    def __getitem__(self, key: str) -> Value:
        return self._values[key]

    def __getattr__(self, key: str) -> Value:
        if key.startswith("_"):  # copy/pickle probe dunders before _values exists
            raise AttributeError(key)
        try:
            return self._values[key]
        except KeyError:
            raise AttributeError(f"no setting parameter {key!r}; known: {sorted(self._values)}") from None

    def __iter__(self) -> Iterator[str]:
        return iter(self._values)

    def __len__(self) -> int:
        return len(self._values)

    def __repr__(self) -> str:
        return f"ParamValues({self._values!r})"


def resolve(spec: Mapping[str, Param], given: Mapping | None, where: str) -> ParamValues:
    """Defaults of ``spec`` overridden by ``given``; an unknown key lists the known ones."""
    given = dict(given or {})
    unknown = sorted(set(given) - set(spec))
    if unknown:
        raise ValueError(f"{where}: unknown setting_params {unknown}; valid: {sorted(spec)}")
    return ParamValues({k: p.check(k, given.get(k, p.default)) for k, p in spec.items()})


def draw(rng, value: Value, choices: bool = False) -> float:
    """One episode's number from a parameter value: the number itself, a uniform draw from a
    ``(low, high)`` range, or one of the choices."""
    if not _is_seq(value):
        return float(value)
    if choices:
        return float(value[int(rng.integers(len(value)))])
    return float(rng.uniform(value[0], value[1]))


def describe(spec: Mapping[str, Param]) -> list[tuple[str, str, str, str, str]]:
    """Rows ``(name, default, train, test, doc)`` for printing."""
    def fmt(v):
        if v is None:
            return "-"
        return "(" + ", ".join(f"{x:g}" for x in v) + ")" if _is_seq(v) else f"{v:g}"

    return [(k, fmt(p.default), fmt(p.train if p.train is not None else p.default),
             fmt(p.test if p.test is not None else (p.train if p.train is not None else p.default)), p.doc)
            for k, p in spec.items()]
