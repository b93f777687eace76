"""What a wall-clock run measured: one JSON line per chunk, and the run's summary.

``latency.jsonl`` (one object per chunk, appended and flushed as the chunk ends, so a killed run
keeps every finished chunk):

| field | meaning |
|---|---|
| ``chunk``, ``episode`` | chunk index in the run, episode number from the robot |
| ``start_tick``, ``ticks`` | control tick of the full-pass launch, ticks until the next chunk |
| ``held`` | ticks that held the last command in this chunk (inference waits) |
| ``calls`` | per call: ``kind``, ``offset``, ``launch_tick``, ``land_tick`` (null: discarded), ``compute_ms``, |
| | ``server_ms``, ``budget_ms``, ``missed`` (compute > budget), ``stall_ms`` (waited for at its landing tick) |
| ``late_ticks`` | commands sent after their tick's period had ended |

The summary (``summary.json``) gives the counts and percentiles over the run: deadline misses
(calls over budget), late ticks, p50 / p99 of the full-pass and refinement compute times, and the
command jitter: ``|interval between consecutive commands - control period|``, p50 / p99 / max.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO


def percentile(values: list[float], q: float) -> float | None:
    """The ``q``-th percentile (nearest rank) of ``values``; None when empty."""
    if not values:
        return None
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, max(0, math.ceil(q / 100 * len(ordered)) - 1))]


class ChunkLog:
    """Appends one JSON line per chunk to ``path`` (None: keeps the records in memory only)."""

    def __init__(self, path: str | Path | None) -> None:
        self.path = Path(path) if path is not None else None
        self.records: list[dict] = []
        self._file: IO[str] | None = None
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = self.path.open("a", encoding="utf-8")

    def write(self, record: dict) -> None:
        self.records.append(record)
        if self._file is not None:
            self._file.write(json.dumps(record, sort_keys=True) + "\n")  # one line per write: whole or absent
            self._file.flush()

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


@dataclass
class RunStats:
    """Per-tick send times and per-call measurements of one run, and their summary."""

    control_dt: float
    send_times: list[float] = field(default_factory=list)  # perf_counter of each command
    late_ticks: int = 0
    stalls: int = 0
    compute_ms: dict[str, list[float]] = field(default_factory=lambda: {"full": [], "refine": []})
    missed: dict[str, int] = field(default_factory=lambda: {"full": 0, "refine": 0})
    discarded: int = 0

    def add_call(self, call: dict) -> None:
        if call["compute_ms"] is not None:
            self.compute_ms[call["kind"]].append(call["compute_ms"])
        self.missed[call["kind"]] += bool(call["missed"])

    def jitter_ms(self) -> list[float]:
        dt_ms = 1e3 * self.control_dt
        t = self.send_times
        return [abs(1e3 * (b - a) - dt_ms) for a, b in zip(t, t[1:])]

    def summary(self) -> dict:
        jitter = self.jitter_ms()
        out = {
            "ticks": len(self.send_times), "control_hz": round(1.0 / self.control_dt, 6),
            "wall_s": round(self.send_times[-1] - self.send_times[0], 3) if self.send_times else 0.0,
            "deadline_misses": sum(self.missed.values()), "missed_full": self.missed["full"],
            "missed_refine": self.missed["refine"], "late_ticks": self.late_ticks, "stalls": self.stalls,
            "discarded": self.discarded,
            "jitter_p50_ms": percentile(jitter, 50), "jitter_p99_ms": percentile(jitter, 99),
            "jitter_max_ms": max(jitter) if jitter else None,
        }
        for kind, values in self.compute_ms.items():
            out[f"{kind}_calls"] = len(values)
            out[f"{kind}_p50_ms"] = percentile(values, 50)
            out[f"{kind}_p99_ms"] = percentile(values, 99)
        return out


def summary_table(summary: dict) -> str:
    """The figures the issue asks for, as a markdown table."""
    def ms(x):
        return "-" if x is None else f"{x:.2f}"

    rows = [
        ("control ticks", f"{summary['ticks']} at {summary['control_hz']:g} Hz"),
        ("deadline misses (calls over budget: full / refine)",
         f"{summary['deadline_misses']} ({summary['missed_full']} / {summary['missed_refine']})"),
        ("late commands (sent after their period)", str(summary["late_ticks"])),
        ("full pass p50 / p99 ms", f"{ms(summary['full_p50_ms'])} / {ms(summary['full_p99_ms'])} "
                                   f"({summary['full_calls']} calls)"),
        ("refine p50 / p99 ms", f"{ms(summary['refine_p50_ms'])} / {ms(summary['refine_p99_ms'])} "
                                f"({summary['refine_calls']} calls)"),
        ("command jitter p50 / p99 / max ms",
         f"{ms(summary['jitter_p50_ms'])} / {ms(summary['jitter_p99_ms'])} / {ms(summary['jitter_max_ms'])}"),
    ]
    lines = ["| measure | value |", "|---|---|"]
    return "\n".join(lines + [f"| {name} | {value} |" for name, value in rows])
