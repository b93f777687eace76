"""The execution-baseline table of one checkpoint, from one ``retouch-rl evaluate`` run per schedule.

The benchmark recipe makes this table for the checkpoints it trains (``docs/benchmark.md``); this
script makes it for any checkpoint, on any task and setting (``docs/execution.md``)::

    retouch-rl evaluate -m checkpoint=runs/bottle tasks=BottleGrasp settings=pull rollouts=20 \\
        schedule=blocking,nonblocking,no_intra_chunk,temporal_ensemble,rtc,async_blend hydra.sweep.dir=runs/exec
    python examples/execution_table.py runs/exec/*/

Each folder's ``scores.json`` joins the row of its schedule (``blocking`` is the reference row
``full``, as in the benchmark's table; runs of one schedule on other settings fill its other
columns). Every row must score the same tasks and settings with the same number of rollouts, so
that rollout i of every row is the same episode (``evaluate`` seeds rollout i ``seed + i``) and
the deltas from ``full`` are paired.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from retouch_rl.benchmark import tables as T
from retouch_rl.benchmark.methods import EXECUTION_ROWS, REFERENCE


def row_name(label: str) -> str:
    """``evaluate``'s label is ``<policy>-<schedule>``; the blocking schedule is the row ``full``."""
    schedule = label.rsplit("-", 1)[-1]
    return REFERENCE if schedule == "blocking" else schedule


def load(folders: list[Path]) -> dict:
    """``{row: {0: {setting: {task: [scores]}}}}`` from the folders' ``scores.json``."""
    results: dict = {}
    for folder in folders:
        path = folder / "scores.json"
        if not path.is_file():
            raise ValueError(f"{folder}: no scores.json (expected a `retouch-rl evaluate` output folder)")
        run = json.loads(path.read_text())
        name = row_name(run["label"])
        if name not in EXECUTION_ROWS:
            raise ValueError(f"{path}: schedule {name!r} is not a row of the execution table {list(EXECUTION_ROWS)}")
        merged = results.setdefault(name, {0: {}})[0]  # one schedule's runs on other settings join its row
        for setting, by_task in run["scores"].items():
            if setting in merged and set(by_task) & set(merged[setting]):
                raise ValueError(f"{path}: a second run of schedule {name!r} on {setting}")
            merged.setdefault(setting, {}).update(by_task)
    if REFERENCE not in results:
        raise ValueError("no blocking run: the table's deltas are taken from it")
    shape = {name: {(s, t): len(v) for s, by_task in r[0].items() for t, v in by_task.items()} for name, r in results.items()}
    for name, cells in shape.items():
        if cells != shape[REFERENCE]:
            raise ValueError(f"{name}: scored {cells}, the blocking run {shape[REFERENCE]} (rollouts must pair one to one)")
    return results


def execution_table(folders: list[Path]) -> T.Table:
    """The benchmark's execution table of these runs, without its two paper columns (the paper's
    averages over its own tasks, not over the tasks evaluated here)."""
    results = load(folders)
    cols = T.columns(results, lambda setting: True)
    full = T.score_table(results, [m for m in EXECUTION_ROWS if m in results], "execution", cols, "paper_standard")
    keep = full.header.index("paper Avg")
    return T.Table(full.name, full.header[:keep], [r[:keep] for r in full.rows], full.records)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folders", nargs="+", type=Path, help="retouch-rl evaluate output folders, one per schedule")
    folders = parser.parse_args().folders
    try:
        print(execution_table(folders).markdown())
    except ValueError as err:  # bad input: one line, exit status 2 (argparse's error() adds a usage line)
        print(f"execution_table.py: {err}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
