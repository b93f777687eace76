"""Collector builders: the multi-rate policy under TorchRL 0.14's collectors [issue 7 item 4].

``make_collector(cfg, env_cfg, policy)`` builds one of

- ``single``: ``Collector`` in this process;
- ``multi_sync`` / ``multi_async``: ``MultiSyncCollector`` / ``MultiAsyncCollector``, one spawned
  worker per env factory;
- ``distributed``: ``DistributedCollector(launcher="mp", backend="gloo")`` on loopback;
- ``ray``: ``RayCollector`` on a local Ray cluster (``pip install retouch-rl[distributed]``).

Every worker gets its own env factory with its own seed (``seed + worker``), and the factory
appends the policy's ``StatePrimer``, so the carried state exists in every worker. The
returned ``WorkerCollector`` forwards to the TorchRL collector, syncs weights with
``sync_weights()`` after an update, and turns a worker crash into an error naming the worker and
its seed.
"""
from __future__ import annotations

import re
import signal
import socket
from dataclasses import dataclass, field
from typing import Any, Callable, Iterator

from tensordict import TensorDictBase
from torchrl.data import Composite
from torchrl.envs import EnvBase, TransformedEnv

from retouch_rl.collectors.multirate_policy import StatePrimer

COLLECTOR_KINDS = ("single", "multi_sync", "multi_async", "distributed", "ray")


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
    frames_per_batch: int = 64  # env steps per batch, across all workers and envs
    total_frames: int = -1  # -1: until shut down
    seed: int = 0  # worker w's envs are seeded with seed + w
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


class EnvFactory:
    """Picklable env constructor for one worker: ``make_env(..., seed)`` plus the policy primer.

    With a ``worker`` index (envs built in a worker process) a failure to build the env names the
    worker and its seed, since the collector re-raises it in the trainer without saying who failed.
    """

    def __init__(self, env_cfg: EnvConfig, seed: int, primer_spec: Composite | None, worker: int | None = None) -> None:
        self.env_cfg, self.seed, self.primer_spec, self.worker = env_cfg, int(seed), primer_spec, worker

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
        if self.primer_spec is not None:
            env = TransformedEnv(env, StatePrimer(self.primer_spec.clone(), expand_specs=True))
        return env


def env_factories(
    env_cfg: EnvConfig, policy: Any, num_workers: int, seed: int, in_workers: bool = True
) -> list[EnvFactory]:
    """One factory per worker, seeded ``seed + w``, priming the policy's state when it has any."""
    spec = policy.state_spec() if callable(getattr(policy, "state_spec", None)) else None
    return [EnvFactory(env_cfg, seed + w, spec, w if in_workers else None) for w in range(num_workers)]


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


def make_collector(cfg: CollectorConfig, env_cfg: EnvConfig, policy: Any) -> WorkerCollector:
    """Build the collector ``cfg.kind`` running ``policy`` on envs from ``env_cfg``."""
    from torchrl.collectors import Collector, MultiAsyncCollector, MultiSyncCollector

    factories = env_factories(env_cfg, policy, cfg.num_workers, cfg.seed, in_workers=cfg.kind != "single")
    seeds = [f.seed for f in factories]
    common = dict(frames_per_batch=cfg.frames_per_batch, total_frames=cfg.total_frames, device=cfg.device)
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
        try:
            import ray  # noqa: F401
        except ImportError as err:
            raise ImportError("collector.kind=ray needs Ray: pip install 'retouch-rl[distributed]'") from err
        from torchrl.collectors.distributed import RayCollector

        return RayCollector(
            factories, policy, collector_class=Collector, collector_kwargs=own, num_collectors=cfg.num_workers,
            ray_init_config={"num_cpus": cfg.num_workers + 1, "include_dashboard": False},
            sync=True, **common,
        )

    return WorkerCollector(build, seeds, cfg.kind)
