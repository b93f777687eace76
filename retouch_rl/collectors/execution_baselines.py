"""The execution baselines: other ways of acting while inference runs, on the same policy.

Each streams full passes on the stream clock of ``schedules`` (``plan_stream_step``): a call
computes a chunk from the current observation, aligned with that step, and the robot keeps
executing while it is in flight; it holds only when nothing is left to execute. What differs is
when a call starts and what the landed chunk does to the actions already planned:

| schedule | next call | on landing |
|---|---|---|
| ``temporal_ensemble`` | ``replan_every`` steps after the last (ACT: 1), once it landed | each step's action is ``sum_i w_i a_i / sum_i w_i`` over every chunk covering it, ``w_i = exp(-m i)``, ``i = 0`` the oldest (ACT, Zhao et al. 2023, "Learning Fine-Grained Bimanual Manipulation with Low-Cost Hardware") |
| ``rtc`` | ``execution_horizon`` steps after the last (at least its latency) | the new chunk replaces the rest; it was sampled with its first ``d`` actions frozen to the current chunk's and the overlap inpainted (``rtc.py``; Black et al. 2025, arXiv 2506.07339) |
| ``async_blend`` | the queue has ``<= queue_threshold * 16`` actions left | overlap ``blend_old * old + (1 - blend_old) * new`` (LeRobot's ``weighted_average``: 0.3 / 0.7), the rest appended |

``MultiRatePolicy`` delegates its step to ``StreamExecution`` for these schedules. The state it
adds under ``Keys.POLICY``: the stream clock's ``left`` and ``since`` ``(B,)``, and for the ensemble
the running sums aligned with the current step: ``ensemble_sum`` ``(B, 16, 18)`` (``sum w a``),
``ensemble_weight`` ``(B, 16)`` (``sum w``) and ``ensemble_count`` ``(B, 16)`` (chunks so far).
"""
from __future__ import annotations

import time

import torch
from torchrl.data import Composite, Unbounded

from retouch_rl.collectors import rtc
from retouch_rl.collectors import schedules as S
from retouch_rl.collectors.multirate_policy import PENDING_CHUNK, _rows, _scatter
from retouch_rl.schema import HORIZON, STATE_DIM, Keys

ENSEMBLE_KEYS = ("ensemble_sum", "ensemble_weight", "ensemble_count")


def stream_state_spec(schedule: S.Schedule) -> Composite:
    """Unbatched spec of what a stream schedule carries besides ``MultiRatePolicy``'s own state."""
    spec = Composite({name: Unbounded((), dtype=torch.int64) for name in S.STREAM_FIELDS})
    if schedule.name == "temporal_ensemble":
        spec["ensemble_sum"] = Unbounded((HORIZON, STATE_DIM))
        spec["ensemble_weight"] = Unbounded((HORIZON,))
        spec["ensemble_count"] = Unbounded((HORIZON,), dtype=torch.int64)
    return spec


def aligned(chunk: torch.Tensor, start: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``chunk[:, start + i]`` for ``i`` in 0..15 ``(B, 16, 18)`` and where that index exists ``(B, 16)``."""
    src = start[:, None] + torch.arange(HORIZON, device=chunk.device)[None]
    valid = (src >= 0) & (src < HORIZON)
    picked = chunk.gather(1, src.clamp(0, HORIZON - 1)[..., None].expand(-1, -1, chunk.shape[-1]))
    return picked, valid


def blend_overlap(old: torch.Tensor, left: torch.Tensor, new: torch.Tensor, since: torch.Tensor,
                  old_weight: float) -> torch.Tensor:
    """LeRobot's aggregation, aligned with ``new``: where the old queue (its last ``left`` actions)
    and ``new`` (its actions from ``since`` on) cover the same step, ``w old + (1 - w) new``."""
    idx = torch.arange(HORIZON, device=new.device)[None]
    j = idx - since[:, None]  # position in the old queue of new's action idx
    both = (j >= 0) & (j < left[:, None])
    old_at, _ = aligned(old, HORIZON - left - since)
    return torch.where(both[..., None], old_weight * old_at + (1.0 - old_weight) * new, new)


def ensemble_add(sums: torch.Tensor, weights: torch.Tensor, counts: torch.Tensor, chunk: torch.Tensor,
                 since: torch.Tensor, mask: torch.Tensor, m: float):
    """Add a landed chunk (aligned with its call, ``since`` steps ago) to the running sums of
    ``mask`` envs. It is the newest, so at each step it gets ``i`` = the chunks already there."""
    new, valid = aligned(chunk, since)
    add = valid & mask[:, None]
    w = torch.where(add, torch.exp(-m * counts.to(sums.dtype)), 0.0)
    return sums + w[..., None] * new, weights + w, counts + add.long()


def ensemble_shift(*running: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """One step of sim time: index 0 is always the current step."""
    return tuple(torch.cat([r[:, 1:], torch.zeros_like(r[:, :1])], 1) for r in running)


class StreamExecution:
    """One stream schedule's step for ``MultiRatePolicy`` (which it is handed on each call)."""

    def __init__(self, schedule: S.Schedule, policy) -> None:
        self.schedule, self.opts = schedule, schedule.stream
        if schedule.name == "rtc":
            rtc.check_policy(policy)
        self._delay: int | None = None  # rtc's frozen prefix: the last call's latency (fixed: the model's)

    def step(self, mr, tensordict, state, clock, last: torch.Tensor):
        """Land, call, act; returns ``(action (B, 18), clock)`` after ``advance_stream``."""
        clock = {**clock, **{n: state.get(n) for n in S.STREAM_FIELDS}}
        clock = S.plan_stream_step(
            clock, self.schedule,
            on_land=lambda mask, c: self._land(state, mask, c),
            on_call=lambda mask, c: self._call(mr, tensordict, state, mask, c),
        )
        action = torch.where(S.holding_stream(clock)[:, None], last, self._planned(state, clock))
        if self.schedule.name == "temporal_ensemble":
            for name, value in zip(ENSEMBLE_KEYS, ensemble_shift(*(state.get(k) for k in ENSEMBLE_KEYS))):
                state.set(name, value)
        return action, S.advance_stream(clock)

    def _planned(self, state, clock) -> torch.Tensor:
        """(B, 18): the action for this step (meaningless where the env holds)."""
        if self.schedule.name == "temporal_ensemble":
            sums, weights = state.get("ensemble_sum")[:, 0], state.get("ensemble_weight")[:, 0]
            return sums / weights.clamp_min(torch.finfo(sums.dtype).tiny)[:, None]
        index = (HORIZON - clock["left"]).clamp(0, HORIZON - 1)
        return state.get(Keys.CHUNK[1]).gather(1, index.view(-1, 1, 1).expand(-1, 1, STATE_DIM)).squeeze(1)

    def _call(self, mr, tensordict, state, due: torch.Tensor, clock) -> int:
        """A full pass (guided for ``rtc``) on the ``due`` envs; its chunk waits as pending."""
        idx = _rows(due)
        sub = mr._select(tensordict, state, idx)
        noise = mr._noise(sub.batch_size[0])
        start = time.perf_counter()
        if self.schedule.name == "rtc":
            chunk = self._rtc_chunk(mr, sub, noise, state, clock, idx)
        else:
            sub.set(Keys.NOISE, noise)
            chunk = mr.policy.full_pass(sub, **mr._call).get(Keys.CHUNK)
        steps = mr.latency.steps(True, time.perf_counter() - start)
        self._delay = steps
        state.set(PENDING_CHUNK[1], _scatter(state.get(PENDING_CHUNK[1]), idx, chunk))
        return steps

    def _rtc_chunk(self, mr, sub, noise, state, clock, idx) -> torch.Tensor:
        left = clock["left"] if idx is None else clock["left"][idx]
        chunk = state.get(Keys.CHUNK[1])
        old, _ = aligned(chunk if idx is None else chunk[idx], HORIZON - left)
        delay = self._delay if self._delay is not None else mr.latency.steps(True, 0.0)
        return rtc.rtc_chunk(mr.policy, sub, noise, old, left, delay, self.opts.guidance_beta,
                             validate=mr._call.get("validate", True))

    def _land(self, state, mask: torch.Tensor, clock) -> None:
        """Merge the landed chunks of ``mask`` envs (``clock`` still has the old ``left``)."""
        new, since = state.get(PENDING_CHUNK[1]), clock["since"]
        old = state.get(Keys.CHUNK[1])
        if self.schedule.name == "temporal_ensemble":
            running = ensemble_add(*(state.get(k) for k in ENSEMBLE_KEYS), new, since, mask, self.opts.ensemble_m)
            for name, value in zip(ENSEMBLE_KEYS, running):
                state.set(name, value)
        elif self.schedule.name == "async_blend":
            new = blend_overlap(old, clock["left"], new, since, self.opts.blend_old)
        state.set(Keys.CHUNK[1], torch.where(mask[:, None, None], new, old))
