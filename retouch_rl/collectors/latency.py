"""Inference latency in simulated time [SPEC 5, 10].

Every call has a latency, either fixed from config (reproducible bit for bit) or measured from the
model's own wall time (realistic for this machine, not reproducible). It is converted to whole
control steps at the env's control period: a result computed at step ``t`` with a latency of
``n`` steps can first act at step ``t + n``. ``ceil`` is used, since a result cannot act before
it exists: the paper's 52.25 ms full pass is 3 steps at 50 Hz and its 19.54 ms refinement 1 step
("about one action step late").
"""
from __future__ import annotations

import math
from dataclasses import dataclass

LATENCY_MODES = ("fixed", "measured")
# (full pass ms, refinement ms). "paper": RTX 5090, 3B model [SPEC 5].
LATENCY_PRESETS = {"paper": (52.25, 19.54), "zero": (0.0, 0.0)}


@dataclass(frozen=True)
class LatencyConfig:
    """How long a full pass and a refinement take, in milliseconds of sim time."""

    mode: str = "fixed"
    full_ms: float = LATENCY_PRESETS["paper"][0]
    refine_ms: float = LATENCY_PRESETS["paper"][1]

    def __post_init__(self) -> None:
        if self.mode not in LATENCY_MODES:
            raise ValueError(f"latency.mode: expected one of {LATENCY_MODES}, got {self.mode!r}")
        for name in ("full_ms", "refine_ms"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"latency.{name}: expected a finite value >= 0 ms, got {value}")

    @classmethod
    def preset(cls, name: str) -> LatencyConfig:
        """Fixed latency from a named preset (``paper`` or ``zero``)."""
        if name not in LATENCY_PRESETS:
            raise ValueError(f"latency preset: unknown {name!r}; valid: {', '.join(LATENCY_PRESETS)}")
        full_ms, refine_ms = LATENCY_PRESETS[name]
        return cls("fixed", full_ms, refine_ms)


def ms_to_steps(ms: float, control_dt: float) -> int:
    """Whole control steps a result of latency ``ms`` waits before it can act (ceil)."""
    if not control_dt > 0:
        raise ValueError(f"control_dt: expected a period > 0 s, got {control_dt}")
    # The tolerance keeps exact multiples (e.g. 40 ms at 20 ms) from rounding up on float noise.
    return max(0, math.ceil(ms / (1000.0 * control_dt) - 1e-9))


class LatencyModel:
    """Turns a call (full pass or refinement) into a latency in control steps."""

    def __init__(self, cfg: LatencyConfig, control_dt: float) -> None:
        self.cfg = cfg
        self.control_dt = float(control_dt)
        ms_to_steps(0.0, self.control_dt)  # validates control_dt

    def steps(self, full: bool, wall_s: float) -> int:
        """Latency in steps of a call that took ``wall_s`` seconds of wall time."""
        if self.cfg.mode == "measured":
            return ms_to_steps(1000.0 * wall_s, self.control_dt)
        return ms_to_steps(self.cfg.full_ms if full else self.cfg.refine_ms, self.control_dt)

    def fixed_steps(self) -> tuple[int, int]:
        """(full pass, refinement) latency in steps under fixed latency."""
        return self.steps(True, 0.0), self.steps(False, 0.0)
