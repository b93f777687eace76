"""The DAgger rounds' rollouts: one TorchRL collector per task and setting, kept from round to round.

``RoundCollectors(model, spec)`` owns a copy of the policy and, per ``(task, setting)``, a
collector of ``spec.kind`` running ``ExpertMixing(MultiRatePolicy(copy))``. A round
(``roll``) loads its weights into the copy, sets beta and the round's seed (buffers), and pushes
them to the workers with the collector's weight sync; then it re-seeds the envs with the round's
seeds and resets them, so every round starts fresh episodes that are a function of the round alone.
A collector is rebuilt only when the round's env config changes (a curriculum step), and always
for the distributed and Ray kinds, whose frame budget is fixed when they start.

Every batch goes, cut per worker and trajectory (``builders.segments``), to ``on_segment``; a
worker's episodes past its quota are dropped, as ``evaluation.collector_rollouts`` does.
"""
from __future__ import annotations

import copy
import math
from collections.abc import Callable
from dataclasses import dataclass

from tensordict import TensorDictBase

from retouch_rl.collectors.builders import FINITE_KINDS, CollectorConfig, EnvConfig, make_collector, segments
from retouch_rl.collectors.evaluation import worker_quotas
from retouch_rl.collectors.expert_mixing import ExpertMixing


@dataclass(frozen=True)
class RolloutSpec:
    """How the rounds roll out: the collector, its envs, the episodes and the learner's schedule."""

    kind: str = "single"
    workers: int = 1
    frames_per_batch: int = 64  # per worker
    max_steps: int = 1000  # per episode
    episodes: int = 8  # per task and setting and round
    schedule: str = "blocking"
    latency: str = "paper"


class RoundCollectors:
    """Collectors kept across rounds (module docstring)."""

    def __init__(self, model, spec: RolloutSpec) -> None:
        self.model, self.spec = copy.deepcopy(model).eval(), spec
        self.live: dict[tuple[str, str], tuple[EnvConfig, object, ExpertMixing, object]] = {}
        self.built = 0  # collectors started so far (tests and logs)

    def _policy(self) -> ExpertMixing:
        from retouch_rl.collectors.latency import LatencyConfig
        from retouch_rl.collectors.multirate_policy import MultiRatePolicy

        s = self.spec
        return ExpertMixing(MultiRatePolicy(self.model, s.schedule, latency=LatencyConfig.preset(s.latency)), 0.0)

    def _collector(self, env_cfg: EnvConfig, seed: int):
        key = (env_cfg.task, env_cfg.setting)
        kept = self.live.get(key)
        if kept is not None and kept[0] == env_cfg and self.spec.kind not in FINITE_KINDS:
            return kept
        if kept is not None:
            kept[1].shutdown()
        s = self.spec
        frames = s.frames_per_batch if s.kind == "multi_async" else s.frames_per_batch * s.workers
        quota = max(worker_quotas(s.episodes, s.workers))
        total = -1 if s.kind not in FINITE_KINDS else math.ceil((quota + 1) * s.max_steps / s.frames_per_batch) * frames
        policy = self._policy()
        collector = make_collector(CollectorConfig(kind=s.kind, num_workers=s.workers, frames_per_batch=frames,
                                                   total_frames=total, seed=seed,
                                                   max_frames_per_traj=s.max_steps), env_cfg, policy)
        self.built += 1
        self.live[key] = (env_cfg, collector, policy, iter(collector))
        return self.live[key]

    def roll(self, weights: dict, env_cfg: EnvConfig, beta: float, seed: int,
             on_segment: Callable[[int, TensorDictBase], None]) -> list[float]:
        """``spec.episodes`` episodes of ``env_cfg`` with ``weights`` at ``beta``, the envs seeded from
        ``seed`` (TorchRL's ``set_seed``: worker by worker) and the policy's streams from it; returns
        the episodes' scores."""
        self.model.load_state_dict(weights)
        _, collector, policy, it = self._collector(env_cfg, seed)
        policy.set_round(beta, seed)
        collector.sync_weights()
        collector.set_seed(seed)
        collector.reset()
        quotas = worker_quotas(self.spec.episodes, self.spec.workers)
        done, scores = [0] * self.spec.workers, []
        while done != quotas:
            batch = next(it, None)
            if batch is None:
                raise RuntimeError(f"collector={self.spec.kind}: it stopped after {sum(done)} of {sum(quotas)} episodes")
            for w, _, seg in segments(batch):
                if done[w] >= quotas[w]:
                    continue
                on_segment(w, seg)
                if bool(seg["next", "done"][-1].all()):
                    done[w] += 1
                    scores.append(float(seg["next", "score"][-1]))
        return scores

    def shutdown(self) -> None:
        for _, collector, _, _ in self.live.values():
            collector.shutdown()
        self.live.clear()
