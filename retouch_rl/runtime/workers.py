"""The context worker and the refinement worker: one thread each, one call at a time.

Threads, not processes: torch releases the GIL inside its kernels, so a call on a worker thread
computes while the executor's thread keeps the 20 ms tick; and the context (the backbone's K/V
cache) is shared in memory between the two workers and the executor, where a process would copy
it through a pipe once per chunk and again for every refinement. Two workers rather than one
because a non-blocking refinement may still be computing when its chunk ends and the next full
pass is due; that full pass must not queue behind it.
"""
from __future__ import annotations

import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field

import torch
from tensordict import TensorDictBase

from retouch_rl.runtime.client import SERVER_MS


@dataclass
class Job:
    """One call in flight: what it is, when it started, and (when done) its result."""

    kind: str  # "full" or "refine"
    offset: int
    launch_tick: int
    budget_ms: float  # the configured latency it should meet
    future: Future = field(repr=False)
    compute_ms: float | None = None  # wall time of the call as the worker saw it (remote: the round trip)
    server_ms: float | None = None  # a remote policy's own compute time, from its reply
    land_tick: int | None = None
    stall_ms: float = 0.0  # how long the executor waited for it at its landing tick

    def done(self) -> bool:
        return self.future.done()

    def result(self) -> TensorDictBase:
        return self.future.result()

    def record(self) -> dict:
        return {"kind": self.kind, "offset": self.offset, "launch_tick": self.launch_tick, "land_tick": self.land_tick,
                "compute_ms": self.compute_ms, "server_ms": self.server_ms, "budget_ms": self.budget_ms,
                "missed": self.compute_ms is not None and self.compute_ms > self.budget_ms,
                "stall_ms": round(self.stall_ms, 3)}


class Worker:
    """A named thread that runs policy calls in order (``submit`` returns at once)."""

    def __init__(self, name: str) -> None:
        self.name = name
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"{name}-worker")

    def submit(self, job_fields: dict, call: Callable[[TensorDictBase], TensorDictBase], td: TensorDictBase) -> Job:
        job = Job(**job_fields, future=Future())

        def run() -> TensorDictBase:
            start = time.perf_counter()
            with torch.no_grad():  # grad mode is per thread: the worker sets its own
                out = call(td)
            job.compute_ms = 1e3 * (time.perf_counter() - start)
            if SERVER_MS in out.keys(True):
                job.server_ms = float(out.get(SERVER_MS).reshape(-1)[0])
            return out

        job.future = self._pool.submit(run)
        return job

    def close(self) -> None:
        self._pool.shutdown(wait=True)
