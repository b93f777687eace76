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

The clock is a handful of integer/bool tensors of shape ``(B,)``, one entry per env, advanced by
pure functions, so the timing semantics are testable without any model and each env keeps its own
phase across partial resets.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch

from retouch_rl.schema import HORIZON, REFINE_OFFSETS

SCHEDULE_NAMES = ("blocking", "nonblocking", "no_intra_chunk", "fixed_latents")
# Policy variants that carry no foresight latents, so "keep the offset-0 latents"
# has nothing to keep.
VARIANTS_WITHOUT_LATENTS = ("no_future_tactile", "pi0", "pi0_tactile", "tactile_vla")


@dataclass(frozen=True)
class Schedule:
    """When to call the model within a chunk and whether execution waits for it."""

    name: str
    refine_offsets: tuple[int, ...]  # empty: no intra-chunk refinement
    blocking: bool  # refinements hold the last command until they land
    update_latents: bool  # False: refinement reuses the offset-0 latents

    @property
    def call_offsets(self) -> tuple[int, ...]:
        """Chunk offsets at which a call is due: the full pass at 0, then the refinements."""
        return (0, *self.refine_offsets)


def make_schedule(name: str, offsets: tuple[int, ...] | list[int] | None = None) -> Schedule:
    """Build a named schedule; ``offsets`` overrides the refinement offsets (default 4, 8, 12)."""
    if name not in SCHEDULE_NAMES:
        raise ValueError(f"schedule: unknown schedule {name!r}; valid: {', '.join(SCHEDULE_NAMES)}")
    offsets = tuple(int(o) for o in (REFINE_OFFSETS if offsets is None else offsets))
    if list(offsets) != sorted(set(offsets)) or any(not 0 < o < HORIZON for o in offsets):
        raise ValueError(
            f"schedule.offsets: expected strictly increasing ints in [1, {HORIZON - 1}], got {offsets}"
        )
    if name == "no_intra_chunk":
        offsets = ()
    return Schedule(
        name=name,
        refine_offsets=offsets,
        blocking=name != "nonblocking",
        update_latents=name != "fixed_latents",
    )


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
