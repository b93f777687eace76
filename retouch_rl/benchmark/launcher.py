"""Run a benchmark plan's unfinished cells here or on a Ray cluster; the cells themselves decide nothing.

- ``local``: the cells run wave by wave (a wave: every unfinished cell whose dependencies are done);
  a cell that keeps several cores busy (training) runs alone in this process, the one-core cells of
  the wave (evaluation) run side by side in ``workers`` spawned processes.
- ``ray``: every cell is a Ray task reserving ``cell.cpus`` cores, its dependencies passed as the
  tasks it waits for, so Ray's scheduler overlaps whatever the cluster can hold. ``address=None``
  starts a local cluster of ``num_cpus`` cores (what CI tests); a real cluster needs ``work`` on a
  filesystem every node shares. Cells are idempotent, so Ray's task retries are harmless.

A failed cell does not stop the cells that do not need it; at the end the failures are raised
together, and rerunning the same command resumes from the finished cells.
"""
from __future__ import annotations

import multiprocessing
import time
import traceback
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from retouch_rl.benchmark.cells import Cell, mark_finished

Runner = Callable[[Cell, Path], None]
LAUNCHERS = ("local", "ray")


def execute(cell: dict, work: str, run: Runner) -> str:
    """Run one cell (a plain dict, so it crosses process boundaries) and mark it finished."""
    import torch

    c = Cell.from_dict(cell)
    torch.set_num_threads(c.cpus)
    start = time.monotonic()
    run(c, Path(work))
    mark_finished(c, Path(work), time.monotonic() - start)
    return c.name


def run_local(cells: list[Cell], run: Runner, work: Path, workers: int, report: Callable[[str], None] = print) -> None:
    pending, failed = {c.name: c for c in cells}, {}
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        while pending:
            blocked = {n for n, c in pending.items() if any(d in failed for d in c.deps)}
            for n in blocked:
                failed[n] = f"skipped: depends on failed {[d for d in pending[n].deps if d in failed]}"
                pending.pop(n)
            wave = [c for c in pending.values() if not any(d in pending for d in c.deps)]
            if not wave:
                break
            for c in [c for c in wave if c.cpus > 1]:
                _collect(c.name, lambda c=c: execute(c.to_dict(), str(work), run), failed, report)
            jobs = {c.name: pool.submit(execute, c.to_dict(), str(work), run) for c in wave if c.cpus <= 1}
            for name, job in jobs.items():
                _collect(name, job.result, failed, report)
            for c in wave:
                pending.pop(c.name)
    _raise_failures(failed)


def run_ray(cells: list[Cell], run: Runner, work: Path, address: str | None, num_cpus: int,
            report: Callable[[str], None] = print, log_to_driver: bool = False) -> None:
    import ray

    started = not ray.is_initialized()
    if started:
        ray.init(address=address, num_cpus=None if address else num_cpus, include_dashboard=False,
                 log_to_driver=log_to_driver)
    try:
        task = ray.remote(_ray_execute)
        refs: dict = {}
        for c in cells:
            waits = [refs[d] for d in c.deps if d in refs]
            refs[c.name] = task.options(num_cpus=c.cpus, name=c.name).remote(c.to_dict(), str(work), run, *waits)
        failed: dict[str, str] = {}
        for name, ref in refs.items():
            _collect(name, lambda ref=ref: ray.get(ref), failed, report)
    finally:
        if started:
            ray.shutdown()
    _raise_failures(failed)


def _ray_execute(cell: dict, work: str, run: Runner, *_deps: str) -> str:
    return execute(cell, work, run)


def _collect(name: str, result: Callable[[], str], failed: dict[str, str], report: Callable[[str], None]) -> None:
    try:
        result()
        report(f"cell {name}: done")
    except Exception as err:  # one failed cell must not cost the others their results
        failed[name] = "".join(traceback.format_exception_only(type(err), err)).strip().splitlines()[-1]
        report(f"cell {name}: FAILED ({failed[name]})")


def _raise_failures(failed: dict[str, str]) -> None:
    if failed:
        lines = "; ".join(f"{n}: {why}" for n, why in failed.items())
        raise RuntimeError(f"benchmark: {len(failed)} cell(s) did not finish (rerun the same command to resume): {lines}")
