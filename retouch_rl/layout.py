"""Tactile layouts: which taxel belongs to which patch, on which finger [SPEC 2].

A layout is data, not code. The built-in one describes this project's simulated hand; another hand
brings its own YAML or JSON file (see ``retouch_rl/layouts/retouch_sim_hand.yaml``) and loads it
with ``TactileLayout.from_file``.

Taxel order within a finger is row-major on the pad grid: ``j = row * cols + col``, row 0 at the
distal tip, col 0 on the finger's left side (viewed from the pad, fingertip up). The env reorders its
sensor output to this order.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import torch
import yaml

PATCHES = ("tip", "center", "base", "left", "right")


@dataclass(frozen=True)
class TactileLayout:
    """Fingers, pad grid geometry and the taxel-to-patch maps of one hand.

    Attributes:
        name: layout name, checked when a checkpoint or dataset is loaded.
        fingers: finger names, in tensor order (dim -3 of a tactile frame).
        grid: ``(rows, cols)`` of each pad; ``rows * cols`` taxels per finger.
        pitch_mm: ``(row, col)`` taxel pitch.
        patches: patch names, in descriptor order.
        patch_maps: map name -> patch index (into ``patches``) of every taxel, length rows*cols.
        finger_maps: the patch-map name each finger uses (the thumb has its own).
    """

    name: str
    fingers: tuple[str, ...]
    grid: tuple[int, int]
    pitch_mm: tuple[float, float]
    patch_maps: dict[str, tuple[int, ...]]
    finger_maps: tuple[str, ...]
    patches: tuple[str, ...] = PATCHES
    _index: torch.Tensor = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        self.validate()
        index = torch.tensor([self.patch_maps[m] for m in self.finger_maps], dtype=torch.long)
        object.__setattr__(self, "_index", index)

    @property
    def num_fingers(self) -> int:
        return len(self.fingers)

    @property
    def taxels_per_finger(self) -> int:
        return self.grid[0] * self.grid[1]

    @property
    def num_patches(self) -> int:
        return len(self.patches)

    def patch_index(self) -> torch.Tensor:
        """``(F, N)`` long: the patch of each taxel of each finger."""
        return self._index.clone()

    def patch_masks(self) -> torch.Tensor:
        """``(F, P, N)`` bool: ``masks[f, p, j]`` is True when taxel ``j`` of finger ``f`` is in patch ``p``."""
        return self._index[:, None, :] == torch.arange(self.num_patches)[None, :, None]

    def patch_sizes(self) -> torch.Tensor:
        """``(F, P)`` long: ``|I_p|``, the number of taxels of each patch."""
        return self.patch_masks().sum(-1)

    def taxel_positions_mm(self) -> torch.Tensor:
        """``(N, 2)`` float: ``(row, col)`` centre of each taxel on the pad, in mm, origin at taxel 0."""
        rows, cols = self.grid
        r, c = torch.meshgrid(torch.arange(rows), torch.arange(cols), indexing="ij")
        pos = torch.stack([r.flatten() * self.pitch_mm[0], c.flatten() * self.pitch_mm[1]], -1)
        return pos.float()

    def validate(self) -> None:
        """A positive grid and pitch, distinct finger and patch names, every taxel in exactly one
        patch, no patch empty, every finger mapped."""
        if len(self.grid) != 2 or not all(isinstance(g, int) and g >= 1 for g in self.grid):
            raise ValueError(f"layout {self.name!r}: grid: expected (rows, cols), two integers >= 1, got {list(self.grid)}")
        if len(self.pitch_mm) != 2 or not all(math.isfinite(x) and x > 0 for x in self.pitch_mm):
            raise ValueError(f"layout {self.name!r}: pitch_mm: expected (row, col), two finite numbers > 0 mm, got {list(self.pitch_mm)}")
        for what, names in (("fingers", self.fingers), ("patches", self.patches)):
            if not names or not all(isinstance(x, str) and x for x in names):
                raise ValueError(f"layout {self.name!r}: {what}: expected a non-empty list of names, got {list(names)}")
            dup = sorted({x for x in names if names.count(x) > 1})
            if dup:
                raise ValueError(f"layout {self.name!r}: {what}: duplicate names {dup}; each must be distinct")
        n = self.grid[0] * self.grid[1]
        if len(self.finger_maps) != len(self.fingers):
            raise ValueError(
                f"layout {self.name!r}: finger_maps has {len(self.finger_maps)} entries, "
                f"expected one per finger ({len(self.fingers)})"
            )
        for finger, m in zip(self.fingers, self.finger_maps):
            if m not in self.patch_maps:
                raise ValueError(f"layout {self.name!r}: finger {finger!r} uses unknown patch map {m!r}")
        for m, idx in self.patch_maps.items():
            if len(idx) != n:
                raise ValueError(
                    f"layout {self.name!r}: patch map {m!r} has {len(idx)} taxels, expected {n} "
                    f"(grid {self.grid[0]}x{self.grid[1]}); every taxel must be in exactly one patch"
                )
            bad = sorted({i for i in idx if not 0 <= i < len(self.patches)})
            if bad:
                raise ValueError(
                    f"layout {self.name!r}: patch map {m!r} has patch ids {bad}, "
                    f"expected 0..{len(self.patches) - 1}"
                )
            empty = [p for k, p in enumerate(self.patches) if k not in set(idx)]
            if empty:
                raise ValueError(f"layout {self.name!r}: patch map {m!r} leaves patches {empty} empty")

    # ---- serialization -------------------------------------------------------------------------
    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "fingers": list(self.fingers),
            "grid": list(self.grid),
            "pitch_mm": list(self.pitch_mm),
            "patches": list(self.patches),
            "patch_maps": {k: list(v) for k, v in self.patch_maps.items()},
            "finger_maps": list(self.finger_maps),
        }

    @classmethod
    def from_dict(cls, d: dict) -> TactileLayout:
        if not isinstance(d, dict):
            raise ValueError(f"tactile layout: expected a mapping, got {type(d).__name__}")
        required = ("name", "fingers", "grid", "pitch_mm", "patch_maps", "finger_maps")
        missing = [k for k in required if k not in d]
        if missing:
            raise ValueError(f"tactile layout: missing keys {missing}; required {list(required)}")
        name = str(d["name"])
        grid = _pair(d["grid"], int, "grid", name)
        if not isinstance(d["patch_maps"], dict):
            raise ValueError(f"layout {name!r}: patch_maps: expected a mapping of map name -> taxel patch ids or letter rows")
        maps = {str(k): _patch_map(v, grid, f"layout {name!r}: patch map {k!r}") for k, v in d["patch_maps"].items()}
        return cls(
            name=name,
            fingers=_names(d["fingers"], "fingers", name),
            grid=grid,
            pitch_mm=_pair(d["pitch_mm"], float, "pitch_mm", name),
            patch_maps=maps,
            finger_maps=_names(d["finger_maps"], "finger_maps", name),
            patches=_names(d.get("patches", PATCHES), "patches", name),
        )

    @classmethod
    def from_file(cls, path: str | Path) -> TactileLayout:
        """Load a layout from ``.yaml``/``.yml`` or ``.json``; every error names the file."""
        path = Path(path)
        try:
            text = path.read_text()
            d = json.loads(text) if path.suffix == ".json" else yaml.safe_load(text)
        except FileNotFoundError:
            raise ValueError(f"{path}: tactile layout file does not exist") from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError, yaml.YAMLError) as e:
            raise ValueError(f"{path}: not a readable {'JSON' if path.suffix == '.json' else 'YAML'} tactile layout ({' '.join(str(e).split())})") from None
        if not isinstance(d, dict):
            raise ValueError(f"{path}: expected a mapping at the top level of a tactile layout")
        try:
            return cls.from_dict(d)
        except ValueError as e:
            raise ValueError(f"{path}: {e}") from None

    def difference(self, other: TactileLayout) -> str:
        """What tells two layouts apart, in one line: their names and fingerprints, and the
        fields whose content differs (two layouts may share a name, not their content)."""
        mine, theirs = self.to_dict(), other.to_dict()
        fields = [k for k in mine if mine[k] != theirs[k] and k != "name"]
        name = f"name {self.name!r} vs {other.name!r}" if self.name != other.name else f"both named {self.name!r}"
        what = f"differing fields {fields}" if fields else "no field differs"
        return f"{name}, fingerprint {self.fingerprint()} vs {other.fingerprint()}, {what}"

    def fingerprint(self) -> str:
        """A short, stable identifier of the layout's content, stored with data and checkpoints."""
        import hashlib

        return hashlib.sha1(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()[:12]


def _pair(value, kind, key: str, name: str) -> tuple:
    """``[a, b]`` as two ``kind`` numbers; a grid must hold whole numbers."""
    try:
        a, b = value
        out = (kind(a), kind(b))
        ok = kind is float or all(float(x) == y for x, y in zip((a, b), out))
    except (TypeError, ValueError, OverflowError):
        ok = False
    if not ok or any(isinstance(x, bool) for x in (value if isinstance(value, (list, tuple)) else [])):
        raise ValueError(f"layout {name!r}: {key}: expected two {'integers' if kind is int else 'numbers'}, got {value!r}")
    return out


def _names(value, key: str, name: str) -> tuple[str, ...]:
    if not isinstance(value, (list, tuple)) or not all(isinstance(x, str) for x in value):
        raise ValueError(f"layout {name!r}: {key}: expected a list of names, got {value!r}")
    return tuple(value)


def _patch_map(value, grid: tuple[int, int], where: str) -> tuple[int, ...]:
    if isinstance(value, str):
        return tuple(_parse_grid(value, grid, where))
    if not isinstance(value, (list, tuple)) or not all(isinstance(i, int) and not isinstance(i, bool) for i in value):
        raise ValueError(f"{where}: expected a list of patch ids or rows of patch letters, got {value!r}"[:300])
    return tuple(value)


def _parse_grid(text: str, grid: tuple[int, int] | None = None, where: str = "tactile layout") -> list[int]:
    """A patch map written as rows of patch letters (t c b l r), one string row per grid row."""
    letters = {p[0]: i for i, p in enumerate(PATCHES)}
    rows = text.split()
    if grid is not None and (len(rows) != grid[0] or any(len(r) != grid[1] for r in rows)):
        shape = f"{len(rows)} rows of lengths {sorted({len(r) for r in rows})}"
        raise ValueError(f"{where}: expected {grid[0]} rows of {grid[1]} patch letters (the grid), got {shape}")
    out = []
    for ch in "".join(rows):
        if ch not in letters:
            raise ValueError(f"tactile layout: unknown patch letter {ch!r}; expected one of {sorted(letters)}")
        out.append(letters[ch])
    return out


def builtin_layout(name: str = "retouch_sim_hand") -> TactileLayout:
    """A layout shipped with the package, by name (the file ``retouch_rl/layouts/<name>.yaml``)."""
    files = resources.files("retouch_rl.layouts")
    available = sorted(p.name.rsplit(".", 1)[0] for p in files.iterdir() if p.name.endswith(".yaml"))
    if name not in available:
        raise ValueError(f"unknown tactile layout {name!r}; built-in layouts: {available}")
    with resources.as_file(files / f"{name}.yaml") as p:
        return TactileLayout.from_file(p)
