"""Collector builders: the multi-rate policy under TorchRL 0.14's collectors.

``make_collector(cfg, env_cfg, policy)`` builds one of

- ``single``: ``Collector`` in this process;
- ``multi_sync`` / ``multi_async``: ``MultiSyncCollector`` / ``MultiAsyncCollector``, one spawned
  worker per env factory;
- ``distributed``: ``DistributedCollector(launcher="mp", backend="gloo")`` on loopback;
- ``ray``: ``RayCollector`` on a local Ray cluster (``pip install retouch-rl[distributed]``).

Every worker gets its own env factory with its own seed (``seed + worker``, or
``worker_seeds``), and the factory appends the transforms adding the policy's
``observation_keys`` and its ``StatePrimer``, so the inputs and the carried state exist in every
worker, plus a ``worker`` entry (the worker's index) on every step, so a batch
from any collector tells which worker collected each step (``segments``). The returned
``WorkerCollector`` forwards to the TorchRL collector, syncs weights with ``sync_weights()`` after
an update, and turns a worker crash into an error naming the worker and its seed.

The multi-process kinds spawn their workers, and a spawned worker re-imports the main script: a
script that builds one at import time, outside ``if __name__ == "__main__":``, is refused before
any worker starts (``check_main_guard``), since otherwise every worker fails in its bootstrap and
the trainer waits on them.
"""
from __future__ import annotations

import ast
import importlib.util
import multiprocessing
import os
import re
import signal
import socket
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs import Compose, EnvBase, TransformedEnv

from retouch_rl.collectors.multirate_policy import StatePrimer

COLLECTOR_KINDS = ("single", "multi_sync", "multi_async", "distributed", "ray")
SPAWNING_KINDS = ("multi_sync", "multi_async", "distributed")  # worker processes that re-import __main__
FINITE_KINDS = ("distributed", "ray")  # TorchRL stops these at once when total_frames is -1
WORKER_KEY = "worker"  # () int64 on every step: the index of the worker that collected it


@dataclass
class EnvConfig:
    """Arguments of ``retouch_rl.envs.make_env`` shared by all workers (the seed is per worker)."""

    task: str = "ButtonPress"
    setting: str = "standard"
    num_envs: int = 1
    render: bool = False
    image_size: int = 96
    expert_labels: bool = False
    kwargs: dict[str, Any] = field(default_factory=dict)


@dataclass
class CollectorConfig:
    """Which collector, how many workers, and how much data per batch."""

    kind: str = "single"
    num_workers: int = 1
    # Env steps per batch, across all workers and envs; multi_async: per batch of one worker.
    frames_per_batch: int = 64
    total_frames: int = -1  # -1: until shut down (single, multi_sync, multi_async only)
    seed: int = 0  # worker w's envs are seeded with seed + w
    worker_seeds: tuple[int, ...] | None = None  # one env seed per worker instead of seed + w
    max_frames_per_traj: int | None = None  # None: episodes end only when the env ends them
    num_threads: int = 1  # torch threads of the main process while workers run
    # Policy and env device. None (default) lets TorchRL infer it: naming one, even "cpu", makes
    # TorchRL 0.14's multi-process collectors share the string instruction as an mp.Array that
    # their queue cannot pickle, and the first batch never arrives.
    device: str | None = None
    tcp_port: int | None = None  # distributed only; None: a free loopback port

    def __post_init__(self) -> None:
        if self.kind not in COLLECTOR_KINDS:
            raise ValueError(f"collector.kind: unknown {self.kind!r}; valid: {', '.join(COLLECTOR_KINDS)}")
        if self.num_workers < 1:
            raise ValueError(f"collector.num_workers: expected >= 1, got {self.num_workers}")
        if self.kind == "single" and self.num_workers != 1:
            raise ValueError("collector.num_workers: the 'single' collector runs exactly 1 worker")
        if self.kind in ("multi_sync", "multi_async") and self.num_workers < 2:
            # Measured with TorchRL 0.14.1: a 1-worker multi-process collector fails to send its first
            # batch (the string observation cannot be pickled) and waits forever.
            raise ValueError(f"collector.num_workers: {self.kind} needs >= 2 workers; use kind=single for one")
        if self.frames_per_batch < self.num_workers:
            raise ValueError(
                f"collector.frames_per_batch: expected >= num_workers ({self.num_workers}), "
                f"got {self.frames_per_batch}"
            )
        check_installed(self.kind, "collector.kind")
        if self.kind in FINITE_KINDS and self.total_frames < 1:
            # TorchRL's distributed and Ray collectors loop while collected < total_frames: with -1
            # they yield no batch at all, and say nothing.
            raise ValueError(
                f"collector.total_frames: kind={self.kind} needs a finite total_frames >= 1, got "
                f"{self.total_frames}; pass e.g. total_frames=frames_per_batch * the number of batches"
            )
        if self.worker_seeds is not None and len(self.worker_seeds) != self.num_workers:
            raise ValueError(f"collector.worker_seeds: expected {self.num_workers} seeds (one per worker), "
                             f"got {len(self.worker_seeds)}")
        if self.max_frames_per_traj is not None and self.max_frames_per_traj < 1:
            raise ValueError(f"collector.max_frames_per_traj: expected None or >= 1, got {self.max_frames_per_traj}")

    def seeds(self) -> list[int]:
        """The env seed of each worker."""
        if self.worker_seeds is not None:
            return [int(s) for s in self.worker_seeds]
        return [self.seed + w for w in range(self.num_workers)]


def check_installed(kind: str, field: str) -> None:
    """The Ray collector needs the optional extra: say so before anything starts."""
    if kind == "ray" and importlib.util.find_spec("ray") is None:
        raise ValueError(f"{field}: ray needs Ray, which is not installed: pip install 'retouch-rl[distributed]'")


def resolve_collector(kind: str, workers: Any) -> tuple[str, int]:
    """A recipe's ``collector`` and ``workers`` -> (TorchRL collector kind, number of workers).

    ``workers=auto`` is 1 for ``single``, 2 for the other kinds, and for ``collector=auto``
    min(2, cpu count); ``collector=auto`` is ``single`` for one worker and ``multi_sync`` for more.
    """
    kinds = ("auto", *COLLECTOR_KINDS)
    if kind not in kinds:
        raise ValueError(f"collector: expected one of {', '.join(kinds)}, got {kind!r}")
    if workers in (None, "auto"):
        workers = 1 if kind == "single" else 2 if kind != "auto" else max(1, min(2, os.cpu_count() or 1))
    elif isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers: expected an integer >= 1 or auto, got {workers!r}")
    if kind == "auto":
        kind = "single" if workers == 1 else "multi_sync"
    check_installed(kind, "collector")
    if kind == "single" and workers != 1:
        raise ValueError(f"workers: collector=single runs 1 worker in this process, got {workers}; "
                         "use collector=multi_sync (or another kind) for more")
    if kind in ("multi_sync", "multi_async") and workers < 2:
        raise ValueError(f"workers: collector={kind} needs >= 2 workers, got {workers}; use collector=single for one")
    return kind, workers


class EnvFactory:
    """Picklable env constructor for one worker: ``make_env(..., seed)``, the policy primer and the
    ``worker`` entry (``index``).

    With a ``worker`` index (envs built in a worker process) a failure to build the env names the
    worker and its seed, since the collector re-raises it in the trainer without saying who failed.
    """

    def __init__(self, env_cfg: EnvConfig, seed: int, primer_spec: Composite | None, worker: int | None = None,
                 index: int = 0, observation_keys: tuple = ()) -> None:
        self.env_cfg, self.seed, self.primer_spec, self.worker = env_cfg, int(seed), primer_spec, worker
        self.index = index if worker is None else worker
        self.observation_keys = tuple(observation_keys)  # what the policy reads beyond the env's keys

    def __call__(self) -> EnvBase:
        from retouch_rl.envs import make_env  # imported in the worker, after spawn

        c = self.env_cfg
        try:
            env = make_env(
                c.task, c.setting, num_envs=c.num_envs, render=c.render, image_size=c.image_size,
                seed=self.seed, expert_labels=c.expert_labels, **c.kwargs,
            )
        except Exception as err:
            if self.worker is None:
                raise
            raise RuntimeError(f"worker {self.worker} (env seed {self.seed}): {type(err).__name__}: {err}") from err
        from retouch_rl.envs.torchrl_env import observation_transforms

        transforms = observation_transforms(self.observation_keys)  # built here: fresh history buffers
        if self.primer_spec is not None:
            transforms.append(StatePrimer(self.primer_spec.clone(), expand_specs=True))
        if transforms:
            env = TransformedEnv(env, Compose(*transforms))
        # State, not an observation: stored once per step, and a reset refills the same index.
        tag = StatePrimer(Composite({WORKER_KEY: Unbounded((), dtype=torch.int64)}), default_value=self.index,
                          expand_specs=True)
        return TransformedEnv(env, tag)


def env_factories(env_cfg: EnvConfig, policy: Any, seeds: list[int], in_workers: bool = True) -> list[EnvFactory]:
    """One factory per worker, seeded ``seeds[w]``, priming the policy's state when it has any."""
    spec = policy.state_spec() if callable(getattr(policy, "state_spec", None)) else None
    keys = tuple(getattr(policy, "observation_keys", ()))
    return [EnvFactory(env_cfg, s, spec, w if in_workers else None, index=w, observation_keys=keys)
            for w, s in enumerate(seeds)]


def segments(batch: TensorDictBase) -> Iterator[tuple[int, int, TensorDictBase]]:
    """``(worker, trajectory id, steps)`` for each run of one worker's trajectory in a collector batch,
    in time order per worker.

    ``batch`` is (T,) (single, multi_async: one worker's steps) or (W, T) (multi_sync, distributed,
    ray: one row per worker). The worker comes from the ``worker`` entry, not the row, so every kind
    reads the same; trajectory ids repeat across the workers of a distributed or Ray collector, so
    a trajectory is the pair.
    """
    rows = batch.unsqueeze(0) if batch.ndim == 1 else batch
    for row in rows.unbind(0):
        worker, traj = row[WORKER_KEY].reshape(-1), row["collector", "traj_ids"].reshape(-1)
        pair = torch.stack([worker, traj], -1)
        _, counts = torch.unique_consecutive(pair, dim=0, return_counts=True)
        start = 0
        for n in counts.tolist():
            yield int(worker[start]), int(traj[start]), row[start:start + n]
            start += n


class WorkerCrash(RuntimeError):
    """A collector worker died or raised; the message names the worker and its env seed."""


def shutdown_collector(collector: Any) -> None:
    """``collector.shutdown()``, then the shutdown of its weight-sync schemes.

    TorchRL 0.14.1's multi-process collectors leave their shared-memory weight-sync scheme open.
    Its ``__del__`` then puts on an ``mp.Queue`` while the interpreter exits, that starts a feeder
    thread during finalization, and the process never ends (seen after the quickstart's 2-worker
    collection). Shut down here, the scheme's queues close while the interpreter is alive.
    """
    collector.shutdown()
    for scheme in (getattr(collector, "_weight_sync_schemes", None) or {}).values():
        scheme.shutdown()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class WorkerCollector:
    """A TorchRL collector plus the seeds of its workers (for errors) and a weight-sync call."""

    def __init__(self, build: Callable[[], Any], seeds: list[int], kind: str) -> None:
        self.seeds, self.kind = seeds, kind
        self.collector = self._guard(build)

    def _dead_workers(self) -> list[int]:
        """Workers whose process died of something other than the SIGTERM TorchRL sends the others."""
        dead = []
        for i, p in enumerate(getattr(self.collector, "procs", None) or []):
            try:
                code = p.exitcode
            except ValueError:  # closed by TorchRL: it was alive when the crash was found
                continue
            if code not in (None, 0, -signal.SIGTERM):
                dead.append(i)
        return dead

    def _crash(self, err: Exception) -> WorkerCrash | None:
        """The error naming worker and seed, or None when ``err`` did not come from a worker.

        TorchRL names the dead worker, except when stopping the others outlasts its 0.1 s wait
        (``Process.close`` then raises "still running"): the processes themselves then tell.
        """
        m = re.search(r"[Ww]orker[ _]?(\d+)|rank (\d+)", str(err))
        dead = [] if m is not None or self.kind == "single" else self._dead_workers()
        lost = isinstance(err, (EOFError, BrokenPipeError, ConnectionError))
        if self.kind == "single" or (m is None and not lost and not dead):
            return None
        if m is not None or dead:
            w = int(m.group(1) or m.group(2)) if m is not None else dead[0]
            w = w - 1 if m is not None and m.group(2) else w  # distributed: rank 0 is the trainer
            who = f"worker {w} (env seed {self.seeds[w]})" if 0 <= w < len(self.seeds) else f"worker {w}"
        else:
            who = "one of the workers " + ", ".join(f"{i} (env seed {s})" for i, s in enumerate(self.seeds))
        return WorkerCrash(f"{self.kind} collector: {who} crashed: {type(err).__name__}: {err}")

    def _guard(self, fn: Callable[[], Any]) -> Any:
        try:
            return fn()
        except (RuntimeError, ValueError, EOFError, BrokenPipeError, ConnectionError) as err:
            crash = self._crash(err)
            if crash is None:
                raise
            raise crash from err

    def __iter__(self) -> Iterator[TensorDictBase]:
        it = iter(self.collector)
        while True:
            try:
                batch = self._guard(lambda: next(it))
            except StopIteration:
                return
            yield batch

    def sync_weights(self) -> None:
        """Push the trainer's current policy weights to every worker (call after each update)."""
        self._guard(self.collector.update_policy_weights_)

    def shutdown(self) -> None:
        shutdown_collector(self.collector)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.collector, name)


def _is_main_guard(node: ast.stmt) -> bool:
    """``if __name__ == "__main__":`` (either side of the ``==``)."""
    if not isinstance(node, ast.If) or not isinstance(node.test, ast.Compare) or len(node.test.ops) != 1:
        return False
    sides = [node.test.left, *node.test.comparators]
    names = {s.id for s in sides if isinstance(s, ast.Name)}
    texts = {s.value for s in sides if isinstance(s, ast.Constant)}
    return isinstance(node.test.ops[0], ast.Eq) and names == {"__name__"} and texts == {"__main__"}


def line_is_guarded(source: str, line: int) -> bool:
    """Whether line ``line`` of a module's ``source`` runs only under ``if __name__ == "__main__":``."""
    body = ast.parse(source).body
    while body:
        node = next((n for n in body if n.lineno <= line <= (n.end_lineno or n.lineno)), None)
        if node is None:
            return False
        if _is_main_guard(node) and any(n.lineno <= line <= (n.end_lineno or n.lineno) for n in node.body):
            return True
        body = [n for name in ("body", "orelse", "finalbody") for n in getattr(node, name, []) if isinstance(n, ast.stmt)]
        body += [n for h in getattr(node, "handlers", []) for n in h.body]
    return False


def check_main_guard(kind: str) -> None:
    """Refuse to start spawned workers from a main script's unguarded top-level code.

    A spawned worker re-imports the main script as ``__mp_main__``; if the statement now starting
    the workers is not under ``if __name__ == "__main__":``, each worker runs it again, Python's
    spawn bootstrap raises in every worker, and TorchRL's trainer waits minutes for them. The
    statement is the main module's own frame on the call stack; its line is looked up in the
    script's source. Fork needs no re-import; ``python -c``, a REPL and notebooks have no script.
    """
    if kind not in SPAWNING_KINDS or (multiprocessing.get_start_method(allow_none=True) or "spawn") == "fork":
        return
    frame = sys._getframe(1)
    while frame is not None and not (frame.f_code.co_name == "<module>" and frame.f_globals.get("__name__") == "__main__"):
        frame = frame.f_back
    path = Path(frame.f_code.co_filename) if frame is not None else None
    if path is None or not path.is_file():
        return
    try:
        guarded = line_is_guarded(path.read_text(encoding="utf-8"), frame.f_lineno)
    except (OSError, SyntaxError, UnicodeDecodeError):
        return  # not a readable script: nothing to tell
    if not guarded:
        raise ValueError(
            f"make_collector: {path}:{frame.f_lineno} starts {kind} worker processes at import time; each spawned "
            f"worker re-imports {path.name} and would start its own, so put the script's code under "
            f"if __name__ == \"__main__\":"
        )


def make_collector(cfg: CollectorConfig, env_cfg: EnvConfig, policy: Any) -> WorkerCollector:
    """Build the collector ``cfg.kind`` running ``policy`` on envs from ``env_cfg``."""
    from torchrl.collectors import Collector, MultiAsyncCollector, MultiSyncCollector

    check_main_guard(cfg.kind)
    factories = env_factories(env_cfg, policy, cfg.seeds(), in_workers=cfg.kind != "single")
    seeds = [f.seed for f in factories]
    common = dict(frames_per_batch=cfg.frames_per_batch, total_frames=cfg.total_frames, device=cfg.device,
                  max_frames_per_traj=cfg.max_frames_per_traj)
    # The env factories add the primer themselves; nothing else is needed from the policy.
    own = dict(auto_register_policy_transforms=False)

    def build() -> Any:
        if cfg.kind == "single":
            return Collector(factories[0], policy, **common, **own)
        if cfg.kind in ("multi_sync", "multi_async"):
            cls = MultiSyncCollector if cfg.kind == "multi_sync" else MultiAsyncCollector
            return cls(factories, policy, num_threads=cfg.num_threads, **common, **own)
        if cfg.kind == "distributed":
            from torchrl.collectors.distributed import DistributedCollector

            return DistributedCollector(
                factories, policy, launcher="mp", backend="gloo", sync=True,
                tcp_port=cfg.tcp_port or _free_port(), collector_class=Collector, collector_kwargs=own, **common,
            )
        from torchrl.collectors.distributed import RayCollector

        return RayCollector(
            factories, policy, collector_class=Collector, collector_kwargs=own, num_collectors=cfg.num_workers,
            ray_init_config={"num_cpus": cfg.num_workers + 1, "include_dashboard": False},
            sync=True, **common,
        )

    return WorkerCollector(build, seeds, cfg.kind)
