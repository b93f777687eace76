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
        """Every taxel in exactly one patch, no patch empty, every finger mapped."""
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
    def from_dict(cls, d: dict) -> "TactileLayout":
        required = ("name", "fingers", "grid", "pitch_mm", "patch_maps", "finger_maps")
        missing = [k for k in required if k not in d]
        if missing:
            raise ValueError(f"tactile layout: missing keys {missing}; required {list(required)}")
        maps = {k: tuple(int(i) for i in (_parse_grid(v) if isinstance(v, str) else v)) for k, v in d["patch_maps"].items()}
        return cls(
            name=str(d["name"]),
            fingers=tuple(d["fingers"]),
            grid=(int(d["grid"][0]), int(d["grid"][1])),
            pitch_mm=(float(d["pitch_mm"][0]), float(d["pitch_mm"][1])),
            patch_maps=maps,
            finger_maps=tuple(d["finger_maps"]),
            patches=tuple(d.get("patches", PATCHES)),
        )

    @classmethod
    def from_file(cls, path: str | Path) -> "TactileLayout":
        """Load a layout from ``.yaml``/``.yml`` or ``.json``."""
        path = Path(path)
        text = path.read_text()
        d = json.loads(text) if path.suffix == ".json" else yaml.safe_load(text)
        if not isinstance(d, dict):
            raise ValueError(f"{path}: expected a mapping at the top level of a tactile layout")
        return cls.from_dict(d)

    def fingerprint(self) -> str:
        """A short, stable identifier of the layout's content, stored with data and checkpoints."""
        import hashlib

        return hashlib.sha1(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()[:12]


def _parse_grid(text: str) -> list[int]:
    """A patch map written as rows of patch letters (t c b l r), one string row per grid row."""
    letters = {p[0]: i for i, p in enumerate(PATCHES)}
    out = []
    for ch in "".join(text.split()):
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
