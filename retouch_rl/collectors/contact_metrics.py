"""Contact-aware metrics of one rollout, from what the rollout records.

Every function reads a ``(T,)`` rollout TensorDict as ``env.rollout`` returns it (root: the
observation and the command of step ``t``; ``"next"``: the state after it) from an env built with
``make_env(contact_state=True)``, whose privileged ``Keys.CONTACT`` entries are the true contact
mechanics, not the sensor model's report. Nothing is simulated again.

| metric | rule | function |
|---|---|---|
| grip force | total normal force over the pads per step, ``sum_f F_f,z``; peak over the rollout, mean over the steps in contact (total above ``CONTACT_THRESHOLD``) | ``grip_force`` |
| slip events | finger ``f`` slips at step ``t`` when it is in contact (``F_f,z > CONTACT_THRESHOLD``), the object moves past the pad (tangential relative speed ``abs(v_f,xy) > SLIP_SPEED``) and the pad's shear points along that motion (``F_f,xy . v_f,xy > 0``: kinetic friction drags the pad with the object); a run of steps with any finger slipping is one event | ``slip_events`` |
| reaction latency | event step ``e``: the first step whose next state shows contact (total force above the threshold) or the task's pull; the commands up to ``a_e`` were chosen blind to it. The corrective command is the first ``k > e`` whose hand targets leave the constant-rate extrapolation ``a_e + (k - e) (a_e - a_{e-1})`` by more than ``REACTION_THRESHOLD`` rad on some hand joint; latency ``(k - e - 1) * dt`` in ms (0: the very next command reacted) | ``reaction_latency_ms`` |
| action jerk | ``abs(a_t - 3 a_{t-1} + 3 a_{t-2} - a_{t-3}) / dt^3`` (L2 over the 18 joints, rad/s^3, the third difference of the executed command); a window is at a seam when a chunk's first action is one of its last three commands, i.e. the seam's step is inside it | ``jerk`` |

Chunk seams (``chunk_seams``): the multi-rate policy's clock (``Keys.POLICY``) says which step
executed a chunk's first action: the chunk schedules advance ``phase`` 0 -> 1 without holding,
the stream schedules' ``left`` jumps up when a chunk lands; a policy without a clock (the
scripted expert) is read on the 16-step grid.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import torch
from tensordict import TensorDictBase

from retouch_rl.atomic import write_text_atomic
from retouch_rl.data.contact import CONTACT_THRESHOLD
from retouch_rl.envs.config import SimConfig
from retouch_rl.schema import ARM_DOF, HORIZON, Keys

SLIP_SPEED = SimConfig().slip_speed  # m/s: the taxel model's own stick/slip speed
REACTION_THRESHOLD = 0.02  # rad on a hand joint: well above a smooth plan's curvature over a few steps
HELD = (Keys.POLICY, "held")
LEFT = (Keys.POLICY, "left")
# What the metrics read of a rollout: the collector path keeps only these per episode.
METRIC_KEYS = (Keys.ACTION, ("next", Keys.CONTACT), Keys.PHASE, HELD, LEFT)
# Metric name -> its column in metrics.md.
METRICS = {
    "peak_grip_n": "peak grip (N)",
    "mean_grip_n": "mean grip in contact (N)",
    "slip_events": "slip events",
    "contact_latency_ms": "contact reaction (ms)",
    "pull_latency_ms": "pull reaction (ms)",
    "jerk_seam": "jerk at seams (rad/s^3)",
    "jerk_within": "jerk within chunks (rad/s^3)",
    "jerk_ratio": "seam / within",
}


def _contact(rollout: TensorDictBase, key: tuple[str, str]) -> torch.Tensor:
    full = ("next", *key)
    if full not in rollout.keys(include_nested=True):
        raise ValueError(f"rollout: expected {'/'.join(full)} (build the env with make_env(contact_state=True))")
    return rollout.get(full).double()


def normal_force(pad_force: torch.Tensor) -> torch.Tensor:
    """``(T, F, 3)`` true pad forces -> ``(T,)`` total normal force over the pads, N."""
    return pad_force[..., 2].sum(-1)


def grip_force(pad_force: torch.Tensor, threshold: float = CONTACT_THRESHOLD) -> dict[str, float | None]:
    """Peak total normal force, and its mean over the steps in contact (None: never in contact)."""
    total = normal_force(pad_force)
    touching = total > threshold
    mean = float(total[touching].mean()) if touching.any() else None
    return {"peak_grip_n": float(total.max()) if len(total) else 0.0, "mean_grip_n": mean}


def slipping(pad_force: torch.Tensor, velocity: torch.Tensor, threshold: float = CONTACT_THRESHOLD,
             speed: float = SLIP_SPEED) -> torch.Tensor:
    """``(T, F, 3)`` pad forces and pad-relative object velocities -> ``(T,)`` bool: a finger slips."""
    shear, moving = pad_force[..., :2], velocity[..., :2]
    in_contact = pad_force[..., 2] > threshold
    fast = moving.norm(dim=-1) > speed
    dragged = (shear * moving).sum(-1) > 0
    return (in_contact & fast & dragged).any(-1)


def onsets(flags: torch.Tensor) -> torch.Tensor:
    """``(T,)`` bool -> ``(T,)`` bool: the first step of each run of True."""
    before = torch.cat([flags.new_zeros(1), flags[:-1]])
    return flags & ~before


def slip_events(pad_force: torch.Tensor, velocity: torch.Tensor | None) -> float | None:
    """Slip events (module docstring); None where the task names no object to slip."""
    if velocity is None:
        return None
    return float(onsets(slipping(pad_force, velocity)).sum())


def first_step(flags: torch.Tensor) -> int | None:
    hits = torch.nonzero(flags).flatten()
    return int(hits[0]) if len(hits) else None


def reaction_latency_ms(action: torch.Tensor, event: int | None, dt: float,
                        threshold: float = REACTION_THRESHOLD) -> float | None:
    """ms from the event's observation to the first corrective hand command; None without the
    event or without a reaction before the rollout ends (module docstring)."""
    if event is None:
        return None
    hand = action[:, ARM_DOF:].double()
    rate = hand[event] - hand[event - 1] if event > 0 else torch.zeros_like(hand[event])
    ahead = torch.arange(1, len(hand) - event, dtype=hand.dtype)[:, None]  # k - e for k > e
    off = (hand[event + 1:] - (hand[event] + ahead * rate)).abs().amax(-1)
    k = first_step(off > threshold)
    return None if k is None else 1000.0 * k * dt


def chunk_seams(rollout: TensorDictBase) -> torch.Tensor:
    """``(T,)`` bool: the step executes a chunk's first action (module docstring)."""
    keys = rollout.keys(include_nested=True)
    steps = rollout.batch_size[0]
    if LEFT in keys:
        left = rollout.get(LEFT).long()
        before = torch.cat([left.new_zeros(1), left[:-1]])
        return left > (before - 1).clamp_min(0)
    if Keys.PHASE in keys and HELD in keys:
        held = rollout.get(HELD).long()
        held_before = torch.cat([held.new_zeros(1), held[:-1]])
        return (rollout.get(Keys.PHASE) == 1) & (held == held_before)
    return torch.arange(steps) % HORIZON == 0


def jerk(action: torch.Tensor, seams: torch.Tensor, dt: float) -> dict[str, float | None]:
    """Mean third-difference magnitude of the command at seams and within chunks, and their ratio."""
    a = action.double()
    if len(a) < 4:
        return {"jerk_seam": None, "jerk_within": None, "jerk_ratio": None}
    d3 = (a[3:] - 3 * a[2:-1] + 3 * a[1:-2] - a[:-3]).norm(dim=-1) / dt ** 3  # window ending at t = 3..T-1
    s = seams.bool()
    at_seam = s[3:] | s[2:-1] | s[1:-2]  # the seam step is one of the window's last three
    seam = float(d3[at_seam].mean()) if at_seam.any() else None
    within = float(d3[~at_seam].mean()) if (~at_seam).any() else None
    ratio = seam / within if seam is not None and within else None
    return {"jerk_seam": seam, "jerk_within": within, "jerk_ratio": ratio}


def rollout_metrics(rollout: TensorDictBase, dt: float) -> dict[str, float | None]:
    """Every metric of one ``(T,)`` rollout (``METRICS``'s names; None where undefined)."""
    if rollout.batch_dims != 1:
        raise ValueError(f"rollout: expected batch_size (T,), got {tuple(rollout.batch_size)}")
    force = _contact(rollout, Keys.PAD_FORCE)
    has_object = ("next", *Keys.OBJECT_VELOCITY) in rollout.keys(include_nested=True)
    velocity = _contact(rollout, Keys.OBJECT_VELOCITY) if has_object else None
    action = rollout.get(Keys.ACTION)
    contact_at = first_step(normal_force(force) > CONTACT_THRESHOLD)
    pull_at = first_step(_contact(rollout, Keys.PULLING).bool())
    return {
        **grip_force(force),
        "slip_events": slip_events(force, velocity),
        "contact_latency_ms": reaction_latency_ms(action, contact_at, dt),
        "pull_latency_ms": reaction_latency_ms(action, pull_at, dt),
        **jerk(action, chunk_seams(rollout), dt),
    }


def summarize(rows: list[dict[str, float | None]]) -> dict[str, dict[str, float | int | None]]:
    """Per metric, the mean over the rollouts it is defined for and how many those are."""
    out = {}
    for name in METRICS:
        values = [r[name] for r in rows if r.get(name) is not None]
        out[name] = {"mean": sum(values) / len(values) if values else None, "n": len(values)}
    return out


def _cell(summary: dict) -> str:
    mean, n = summary["mean"], summary["n"]
    return f"n/a ({n})" if mean is None or not math.isfinite(mean) else f"{mean:.4g} ({n})"


@dataclass
class MetricTable:
    """Per-rollout contact metrics by setting and task, and their per-task means."""

    label: str
    rows: dict[str, dict[str, list[dict[str, float | None]]]] = field(default_factory=dict)

    def add(self, setting: str, task: str, rows: list[dict[str, float | None]]) -> None:
        self.rows.setdefault(setting, {})[task] = [dict(r) for r in rows]

    def summary(self) -> dict[str, dict[str, dict]]:
        """``{setting: {task: {metric: {"mean", "n"}}}}``."""
        return {s: {t: summarize(rows) for t, rows in row.items()} for s, row in self.rows.items()}

    def markdown(self) -> str:
        """One row per setting and task: each metric's mean over rollouts, with (rollouts it is defined for)."""
        head = ["policy", "setting", "task", "rollouts", *METRICS.values()]
        lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for setting, row in self.summary().items():
            for task, summary in row.items():
                cells = [_cell(summary[m]) for m in METRICS]
                n = str(len(self.rows[setting][task]))
                lines.append("| " + " | ".join([self.label, setting, task, n, *cells]) + " |")
        return "\n".join(lines)

    def save(self, out_dir: str | Path, name: str = "metrics") -> tuple[Path, Path]:
        """Write ``<name>.md`` (the means) and ``<name>.json`` (every rollout's metrics), atomically."""
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        payload = {"label": self.label, "metrics": list(METRICS), "rollouts": self.rows, "summary": self.summary()}
        md = write_text_atomic(out_dir / f"{name}.md", self.markdown() + "\n")
        js = write_text_atomic(out_dir / f"{name}.json", json.dumps(payload, indent=2))
        return md, js


def metric_line(rows: list[dict[str, float | None]]) -> str:
    """The per-task progress line of the main metrics."""
    s = summarize(rows)

    def show(name: str, unit: str) -> str:
        mean = s[name]["mean"]
        return "n/a" if mean is None else f"{mean:.3g}{unit}"

    return (f"peak grip {show('peak_grip_n', ' N')}, slips {show('slip_events', '')}, "
            f"contact reaction {show('contact_latency_ms', ' ms')}, pull reaction {show('pull_latency_ms', ' ms')}, "
            f"jerk seam/within {show('jerk_ratio', '')}")
