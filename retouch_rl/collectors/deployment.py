"""The rollout policy of a loaded checkpoint, whatever its family: one function for every recipe.

ReTouch and ViTacFormer run inside ``MultiRatePolicy`` under a named schedule (ViTacFormer, which
never refines, only under the schedules that do not: ``temporal_ensemble`` is ACT's). RDP runs its
own slow-fast clock (``rdp_execution.RDPExecution``): the schedule is its own, so only the default
``blocking`` is accepted for it, in float32 (``precision=auto|fp32``, ``compile=none``). Both get the same sim-time latency.
"""
from __future__ import annotations

from collections.abc import Callable
from typing import Any

from retouch_rl.collectors.latency import LatencyConfig
from retouch_rl.collectors.multirate_policy import CONTROL_DT, MultiRatePolicy
from retouch_rl.modules.policy_compile import InferenceOptions
from retouch_rl.schema import REFINE_OFFSETS

OWN_CLOCK = ("rdp",)  # families that bring their own execution clock


def policy_maker(model, schedule: str, *, latency: LatencyConfig, seed: int, offsets: tuple[int, ...] | None = None,
                 schedule_options: dict | None = None, inference: InferenceOptions | dict | None = None,
                 control_dt: float = CONTROL_DT) -> Callable[[], Any]:
    """``make()`` -> a fresh rollout policy for ``model`` (one per task and setting). One is built
    here, so a schedule, latency or option that does not fit ``model`` fails now, in one line."""
    family = getattr(model, "FAMILY", "retouch")
    if family in OWN_CLOCK:
        from retouch_rl.collectors.rdp_execution import make_rdp_policy

        if schedule != "blocking" or tuple(offsets or REFINE_OFFSETS) != REFINE_OFFSETS or schedule_options:
            raise ValueError(f"schedule: an RDP checkpoint runs its own slow-fast clock (collectors/rdp_execution.py); "
                             f"leave schedule, offsets and schedule_options at their defaults, got schedule={schedule!r}")
        options = inference if isinstance(inference, InferenceOptions) else InferenceOptions(**dict(inference or {}))
        if options.precision not in ("auto", "fp32") or options.compile != "none":  # auto: its float32
            raise ValueError(f"precision, compile: an RDP checkpoint runs in float32 without compilation, got "
                             f"precision={options.precision!r} compile={options.compile!r}")

        def make() -> Any:
            return make_rdp_policy(model, latency=latency, control_dt=control_dt, seed=seed)
    else:
        def make() -> Any:
            return MultiRatePolicy(model, schedule, offsets=offsets, latency=latency, seed=seed, control_dt=control_dt,
                                   schedule_options=schedule_options, inference=inference)

    make()  # a variant, a missing refine() or a latency past RDP's margin fails here, before any env is built
    return make
