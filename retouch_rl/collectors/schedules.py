"""Execution schedules [SPEC 5, 9] and the per-env chunk clock that realizes them in sim time.

A schedule says *when* the policy is called inside a 16-step chunk and *what the robot does while
a call is in flight*:

- ``blocking`` (the full model): full pass at offset 0, FAE refinement at 4, 8, 12; the robot
  holds its last command until each result lands.
- ``nonblocking``: same calls, but while a refinement is in flight the current chunk keeps
  executing; the new suffix replaces what remains when the latency has elapsed; a result that
  would land after its chunk ended is discarded.
- ``no_intra_chunk``: only the offset-0 full pass; the chunk is executed whole.
- ``fixed_latents``: like ``blocking``, but refinement keeps the offset-0 latents and only
  regenerates the actions.

The offset-0 full pass always holds: when a chunk has ended there is nothing left to execute.

The execution baselines (``STREAM_SCHEDULES``) never refine: they stream full passes, each chunk
aligned with the step whose observation it was computed from, and execute while the next call is
in flight (``collectors/execution_baselines.py`` holds what they do with the chunks):

- ``temporal_ensemble`` (ACT, Zhao et al. 2023): a call every ``replan_every`` steps once the
  previous one has landed; each action is the exponentially weighted mean of every chunk covering
  the step.
- ``rtc`` (Real-Time Chunking, Black et al. 2025, arXiv 2506.07339): a call every
  ``execution_horizon`` steps; the new chunk's first ``d`` (latency) actions are frozen to the
  current chunk's and the rest of the overlap is inpainted by guided flow matching.
- ``async_blend`` (LeRobot async inference): a call when the queue of actions left falls to
  ``queue_threshold * 16``; on landing the overlap is ``0.3 old + 0.7 new``, the rest appended.

They hold only when nothing is left to execute (at an episode start, or a queue run dry).

The clock is a handful of integer/bool tensors of shape ``(B,)``, one entry per env, advanced by
pure functions, so the timing semantics are testable without any model and each env keeps its own
phase across partial resets.
"""
from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, fields
from typing import Any

import torch

from retouch_rl.schema import HORIZON, REFINE_OFFSETS

# Schedules that refine inside a chunk (the wall-clock runtime runs these) and the execution
# baselines, which stream full passes instead (sim time only).
CHUNK_SCHEDULES = ("blocking", "nonblocking", "no_intra_chunk", "fixed_latents")
STREAM_SCHEDULES = ("temporal_ensemble", "rtc", "async_blend")
SCHEDULE_NAMES = (*CHUNK_SCHEDULES, *STREAM_SCHEDULES)
# Policy variants that carry no foresight latents, so "keep the offset-0 latents"
# has nothing to keep.
VARIANTS_WITHOUT_LATENTS = ("no_future_tactile", "pi0", "pi0_tactile", "tactile_vla")


@dataclass(frozen=True)
class StreamOptions:
    """Options of the execution baselines (``STREAM_SCHEDULES``); each is read by one schedule."""

    replan_every: int = 1  # temporal_ensemble: steps between calls (ACT: 1), once the last one landed
    ensemble_m: float = 0.01  # temporal_ensemble: w_i = exp(-m * i), i = 0 the oldest chunk (ACT)
    execution_horizon: int = HORIZON // 2  # rtc: steps between calls (s; at least the latency d)
    guidance_beta: float = 5.0  # rtc: the clip of the guidance weight (the RTC paper's beta)
    queue_threshold: float = 0.5  # async_blend: call when actions left / 16 <= this (LeRobot's default)
    blend_old: float = 0.3  # async_blend: overlap = blend_old * old + (1 - blend_old) * new (LeRobot)

    def __post_init__(self) -> None:
        for name, lo, hi in (("replan_every", 1, HORIZON), ("execution_horizon", 1, HORIZON)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
                raise ValueError(f"schedule_options.{name}: expected an int in [{lo}, {hi}], got {value!r}")
        for name, lo, hi in (("ensemble_m", -math.inf, math.inf), ("guidance_beta", 0.0, math.inf),
                             ("queue_threshold", 0.0, 1.0), ("blend_old", 0.0, 1.0)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
                math.isfinite(value) and lo <= value <= hi
            ):
                raise ValueError(f"schedule_options.{name}: expected a finite number in [{lo}, {hi}], got {value!r}")


@dataclass(frozen=True)
class Schedule:
    """When to call the model within a chunk and whether execution waits for it."""

    name: str
    refine_offsets: tuple[int, ...]  # empty: no intra-chunk refinement
    blocking: bool  # refinements hold the last command until they land
    update_latents: bool  # False: refinement reuses the offset-0 latents
    stream: StreamOptions | None = None  # set for the execution baselines (STREAM_SCHEDULES)

    @property
    def call_offsets(self) -> tuple[int, ...]:
        """Chunk offsets at which a call is due: the full pass at 0, then the refinements."""
        return (0, *self.refine_offsets)


def make_schedule(
    name: str,
    offsets: tuple[int, ...] | list[int] | None = None,
    options: StreamOptions | Mapping[str, Any] | None = None,
) -> Schedule:
    """Build a named schedule; ``offsets`` overrides the refinement offsets (default 4, 8, 12);
    ``options`` (a ``StreamOptions`` or its fields by name) configures an execution baseline."""
    if name not in SCHEDULE_NAMES:
        raise ValueError(f"schedule: unknown schedule {name!r}; valid: {', '.join(SCHEDULE_NAMES)}")
    offsets = tuple(int(o) for o in (REFINE_OFFSETS if offsets is None else offsets))
    if list(offsets) != sorted(set(offsets)) or any(not 0 < o < HORIZON for o in offsets):
        raise ValueError(
            f"schedule.offsets: expected strictly increasing ints in [1, {HORIZON - 1}], got {offsets}"
        )
    if name in STREAM_SCHEDULES:
        return Schedule(name=name, refine_offsets=(), blocking=False, update_latents=True,
                        stream=_stream_options(options))
    if options:
        raise ValueError(f"schedule_options: only the execution baselines ({', '.join(STREAM_SCHEDULES)}) "
                         f"take options, got {sorted(dict(options))} for {name!r}")
    if name == "no_intra_chunk":
        offsets = ()
    return Schedule(
        name=name,
        refine_offsets=offsets,
        blocking=name != "nonblocking",
        update_latents=name != "fixed_latents",
    )


def _stream_options(options: StreamOptions | Mapping[str, Any] | None) -> StreamOptions:
    if options is None or isinstance(options, StreamOptions):
        return options or StreamOptions()
    known = {f.name for f in fields(StreamOptions)}
    unknown = sorted(set(options) - known)
    if unknown:
        raise ValueError(f"schedule_options: unknown {unknown}; valid: {', '.join(sorted(known))}")
    return StreamOptions(**dict(options))


def check_runtime(schedule: Schedule) -> None:
    """The wall-clock runtime runs the chunk schedules only; refuse an execution baseline in one line."""
    if schedule.stream is not None:
        raise ValueError(f"schedule: the wall-clock runtime supports {', '.join(CHUNK_SCHEDULES)}, got "
                         f"{schedule.name!r} (an execution baseline: run it in sim time with retouch-rl evaluate)")


def check_variant(schedule: Schedule, variant: str) -> None:
    """Raise a clear error when a policy variant cannot run ``schedule``."""
    if schedule.name == "fixed_latents" and variant in VARIANTS_WITHOUT_LATENTS:
        raise ValueError(
            f"schedule: 'fixed_latents' keeps the offset-0 tactile latents, but variant {variant!r} "
            f"has no foresight latents; use one of "
            f"{', '.join(s for s in SCHEDULE_NAMES if s != 'fixed_latents')}"
        )


# --- the chunk clock -------------------------------------------------------------------------
# Fields, each (B,):
#   phase     int64  index of the next action of the chunk to execute, 0..15
#   calls     int64  call slots of the current chunk already used (index into call_offsets)
#   wait      int64  control steps until the in-flight result lands
#   inflight  bool   a result is computed but has not landed yet
#   full      bool   the in-flight call is a full pass (those always hold)
#   active    bool   a chunk exists in this episode (False right after a reset)
#   held      int64  control steps held so far in this episode (sim-time cost of inference)
#   discarded int64  results discarded this episode because their chunk ended first
CLOCK_FIELDS = ("phase", "calls", "wait", "inflight", "full", "active", "held", "discarded")
CLOCK_DTYPES = {"inflight": torch.bool, "full": torch.bool, "active": torch.bool}


def new_clock(batch: int) -> dict[str, torch.Tensor]:
    """A clock for ``batch`` envs right after reset."""
    return {k: torch.zeros(batch, dtype=CLOCK_DTYPES.get(k, torch.int64)) for k in CLOCK_FIELDS}


def landing(clock: dict[str, torch.Tensor]) -> torch.Tensor:
    """(B,) bool: envs whose in-flight result lands now (its latency has elapsed)."""
    return clock["inflight"] & (clock["wait"] <= 0)


def land(clock: dict[str, torch.Tensor], mask: torch.Tensor) -> dict[str, torch.Tensor]:
    """Mark the results of ``mask`` envs as landed."""
    return {**clock, "inflight": clock["inflight"] & ~mask}


def due_full(clock: dict[str, torch.Tensor]) -> torch.Tensor:
    """(B,) bool: envs that need a full pass now (new episode, or the previous chunk ended)."""
    return ~clock["inflight"] & (~clock["active"] | (clock["calls"] == 0))


def due_refine(clock: dict[str, torch.Tensor], schedule: Schedule, offset: int) -> torch.Tensor:
    """(B,) bool: envs whose refinement at ``offset`` is due now.

    A refinement is due when the chunk reaches its offset with the model idle. An offset passed
    while a (non-blocking) call was still in flight is skipped: one call at a time per env.
    """
    slot = schedule.call_offsets.index(offset)
    return (
        ~clock["inflight"] & clock["active"] & (clock["phase"] == offset) & (clock["calls"] <= slot)
    )


def launch(
    clock: dict[str, torch.Tensor],
    mask: torch.Tensor,
    *,
    slot: int,
    latency_steps: int,
) -> dict[str, torch.Tensor]:
    """Start the call of ``slot`` (0 = full pass) for ``mask`` envs; it lands after ``latency_steps``."""
    full = slot == 0
    return {
        **clock,
        "phase": torch.where(mask, 0, clock["phase"]) if full else clock["phase"],
        "calls": torch.where(mask, slot + 1, clock["calls"]),
        "wait": torch.where(mask, latency_steps, clock["wait"]),
        "inflight": clock["inflight"] | mask,
        "full": torch.where(mask, full, clock["full"]),
        "active": clock["active"] | mask,
    }


def holding(clock: dict[str, torch.Tensor], schedule: Schedule) -> torch.Tensor:
    """(B,) bool: envs that hold their last command this step instead of executing the chunk."""
    return clock["inflight"] & (clock["full"] | schedule.blocking)


def advance(clock: dict[str, torch.Tensor], schedule: Schedule) -> dict[str, torch.Tensor]:
    """One control step of sim time: execute (or hold), count down latencies, roll over chunks.

    When a chunk's last action has been executed the clock rolls over to a new chunk, and a
    result still in flight for the old one is discarded (it arrived after its chunk ended).
    """
    hold = holding(clock, schedule)
    phase = torch.where(hold, clock["phase"], clock["phase"] + 1)
    wait = torch.where(clock["inflight"], clock["wait"] - 1, clock["wait"])
    ended = phase >= HORIZON
    expired = ended & clock["inflight"]
    return {
        **clock,
        "phase": torch.where(ended, 0, phase),
        "calls": torch.where(ended, 0, clock["calls"]),
        "wait": torch.where(expired, 0, wait),
        "inflight": clock["inflight"] & ~expired,
        "held": clock["held"] + hold.long(),
        "discarded": clock["discarded"] + expired.long(),
    }


def plan_step(
    clock: dict[str, torch.Tensor],
    schedule: Schedule,
    *,
    on_land: Callable[[torch.Tensor], None],
    on_full: Callable[[torch.Tensor], int],
    on_refine: Callable[[int, torch.Tensor], int],
) -> dict[str, torch.Tensor]:
    """Land, then launch, the calls of this control step; the caller then acts and ``advance``s.

    ``on_land(mask)`` swaps in the refinement results of ``mask`` envs; ``on_full(mask)`` and
    ``on_refine(offset, mask)`` run the model on ``mask`` envs and return the latency in steps.
    A zero-latency result lands in the step it was made.
    """
    clock = _land_refinements(clock, on_land)
    due = due_full(clock)
    if due.any():
        clock = launch(clock, due, slot=0, latency_steps=on_full(due))
    for slot, offset in enumerate(schedule.refine_offsets, start=1):
        due = due_refine(clock, schedule, offset)
        if due.any():
            clock = launch(clock, due, slot=slot, latency_steps=on_refine(offset, due))
    return _land_refinements(clock, on_land)


def _land_refinements(clock: dict[str, torch.Tensor], on_land: Callable[[torch.Tensor], None]) -> dict:
    """Land what arrived; only refinement results need swapping in (full passes hold until then)."""
    arrived = landing(clock)
    swap = arrived & ~clock["full"]
    if swap.any():
        on_land(swap)
    return land(clock, arrived)


# --- the stream clock (execution baselines) ---------------------------------------------------
# The chunk clock's fields plus, each (B,) int64:
#   left   actions of the newest landed chunk not yet executed (0: nothing to execute, hold)
#   since  control steps since the newest call was launched
# A chunk is aligned with the step of its call: its action ``since`` is the one for the current
# step, so a result landing after ``since`` steps starts at that index (the past ones are dropped).
# ``calls`` counts the calls of the episode and ``phase`` is ``16 - left`` (0 once exhausted).
STREAM_FIELDS = ("left", "since")


def new_stream_clock(batch: int) -> dict[str, torch.Tensor]:
    """A stream clock for ``batch`` envs right after reset."""
    return {**new_clock(batch), **{k: torch.zeros(batch, dtype=torch.int64) for k in STREAM_FIELDS}}


def due_stream(clock: dict[str, torch.Tensor], schedule: Schedule) -> torch.Tensor:
    """(B,) bool: envs whose next call is due now; one call in flight at a time per env."""
    opts = schedule.stream
    if schedule.name == "async_blend":
        # LeRobot's client sends an observation when queue size / chunk size <= the threshold.
        ready = clock["left"] <= opts.queue_threshold * HORIZON
    else:
        every = opts.replan_every if schedule.name == "temporal_ensemble" else opts.execution_horizon
        ready = clock["since"] >= every
    return ~clock["inflight"] & (~clock["active"] | ready)


def launch_stream(clock: dict[str, torch.Tensor], mask: torch.Tensor, latency_steps: int) -> dict[str, torch.Tensor]:
    """Start a call for ``mask`` envs; it lands after ``latency_steps``."""
    return {
        **clock,
        "calls": clock["calls"] + mask.long(),
        "wait": torch.where(mask, latency_steps, clock["wait"]),
        "inflight": clock["inflight"] | mask,
        "full": clock["full"] | mask,
        "active": clock["active"] | mask,
        "since": torch.where(mask, 0, clock["since"]),
    }


def land_stream(
    clock: dict[str, torch.Tensor], on_land: Callable[[torch.Tensor, dict[str, torch.Tensor]], None]
) -> dict[str, torch.Tensor]:
    """Land what arrived: ``on_land(mask, clock)`` merges the results (it sees the old ``left``);
    the new chunk then has ``16 - since`` actions left. A result ``since >= 16`` steps old has none
    left: it is counted as discarded."""
    arrived = landing(clock)
    if not arrived.any():
        return clock
    on_land(arrived, clock)
    fresh = (HORIZON - clock["since"]).clamp_min(0)
    return {
        **land(clock, arrived),
        "left": torch.where(arrived, fresh, clock["left"]),
        "discarded": clock["discarded"] + (arrived & (fresh == 0)).long(),
    }


def plan_stream_step(
    clock: dict[str, torch.Tensor],
    schedule: Schedule,
    *,
    on_land: Callable[[torch.Tensor, dict[str, torch.Tensor]], None],
    on_call: Callable[[torch.Tensor, dict[str, torch.Tensor]], int],
) -> dict[str, torch.Tensor]:
    """Land, launch, and land again (a zero-latency result acts in its own step); ``on_call(mask,
    clock)`` runs the model on ``mask`` envs and returns the latency in steps."""
    clock = land_stream(clock, on_land)
    due = due_stream(clock, schedule)
    if due.any():
        clock = launch_stream(clock, due, on_call(due, clock))
    return land_stream(clock, on_land)


def holding_stream(clock: dict[str, torch.Tensor]) -> torch.Tensor:
    """(B,) bool: envs with nothing left to execute, which hold their last command."""
    return clock["left"] <= 0


def advance_stream(clock: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """One control step of sim time: execute one action (or hold), count down the latency."""
    hold = holding_stream(clock)
    left = torch.where(hold, clock["left"], clock["left"] - 1)
    return {
        **clock,
        "left": left,
        "phase": (HORIZON - left) % HORIZON,  # 0 when nothing is left, as while a chunk is computed
        "since": clock["since"] + 1,
        "wait": torch.where(clock["inflight"], clock["wait"] - 1, clock["wait"]),
        "held": clock["held"] + hold.long(),
    }
