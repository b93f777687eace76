"""Benchmark cells: one unit of work (method x seed x stage), resumable and idempotent.

A cell is named like a path (``train/full/seed0``, ``eval/pi0/seed0/standard/ButtonPress``), holds
a JSON ``spec`` of everything that decides its result, and writes into ``<work>/cells/<name>/out``.
When it finishes it writes ``cell.json`` beside ``out`` (atomically, last): the spec, its
fingerprint, the seed, the git commit and the time it took. A cell with that marker is finished
and never runs again; a marker whose fingerprint differs from the planned spec is refused, naming
the cell and the fields that changed, so a changed config never mixes with old results. A cell
without a marker (never started, or killed) runs from what its folder holds: the recipes it calls
resume their own checkpoints.
"""
from __future__ import annotations

import hashlib
import json
import subprocess
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from retouch_rl.data import format as fmt

MARKER = "cell.json"
MARKER_KEYS = ("name", "stage", "spec", "fingerprint", "deps", "commit", "seconds", "finished")


@dataclass(frozen=True)
class Cell:
    name: str
    stage: str  # demos | tpe | train | eval | probe
    spec: dict[str, Any]
    deps: tuple[str, ...] = ()
    cpus: int = 1  # cores it keeps busy (the Ray launcher reserves them)

    @property
    def fingerprint(self) -> str:
        return hashlib.sha256(json.dumps(self.spec, sort_keys=True).encode()).hexdigest()[:16]

    def folder(self, work: Path) -> Path:
        return Path(work) / "cells" / self.name

    def out(self, work: Path) -> Path:
        return cell_out(work, self.name)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> Cell:
        return cls(d["name"], d["stage"], d["spec"], tuple(d["deps"]), int(d["cpus"]))


def cell_out(work: Path, name: str) -> Path:
    """Where the cell ``name`` writes (a dependency's outputs are found by its name)."""
    return Path(work) / "cells" / name / "out"


def finished(cell: Cell, work: Path) -> bool:
    """Whether ``cell`` has finished with this very spec; a different spec is an error."""
    path = cell.folder(work) / MARKER
    if not path.is_file():
        return False
    done = fmt.read_json(path, "benchmark cell marker", MARKER_KEYS)
    if done["fingerprint"] != cell.fingerprint:
        changed = sorted(k for k in set(done["spec"]) | set(cell.spec) if done["spec"].get(k) != cell.spec.get(k))
        raise ValueError(f"cell {cell.name}: finished with another config (changed: {', '.join(changed)}); "
                         f"use a new work_dir or delete {cell.folder(work)} to rerun it")
    return True


def mark_finished(cell: Cell, work: Path, seconds: float) -> Path:
    """Write the cell's marker, sealed: from now on the cell is done."""
    path = cell.folder(work) / MARKER
    fmt.write_json_atomic(path, {"name": cell.name, "stage": cell.stage, "spec": cell.spec,
                                 "fingerprint": cell.fingerprint, "deps": list(cell.deps), "commit": git_commit(),
                                 "seconds": round(seconds, 2), "finished": time.strftime("%Y-%m-%dT%H:%M:%S")},
                          seal=True)
    return path


def marker(cell: Cell, work: Path) -> dict:
    return fmt.read_json(cell.folder(work) / MARKER, "benchmark cell marker", MARKER_KEYS)


def git_commit() -> str:
    """The checkout's commit (with ``+dirty`` for uncommitted changes), else the package version."""
    here = Path(__file__).resolve().parent
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True,
                                timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here,
                               capture_output=True, text=True, timeout=10, check=True).stdout.strip()
        return commit + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        from retouch_rl import __version__

        return f"retouch-rl {__version__} (not a git checkout)"


@dataclass
class Plan:
    """The cells of a run in dependency order; ``add`` refuses a name twice or an unknown dependency."""

    cells: dict[str, Cell] = field(default_factory=dict)

    def add(self, cell: Cell) -> Cell:
        if cell.name in self.cells:
            raise ValueError(f"benchmark plan: cell {cell.name} planned twice")
        missing = [d for d in cell.deps if d not in self.cells]
        if missing:
            raise ValueError(f"benchmark plan: cell {cell.name} depends on unplanned {missing}")
        self.cells[cell.name] = cell
        return cell

    def todo(self, work: Path) -> list[Cell]:
        return [c for c in self.cells.values() if not finished(c, work)]
