"""The touch audit: does touch decide a task's outcome? [SPEC 10]

Per task and setting, over the same seeds:

- **full expert**: the scripted expert, which reads touch (the pads' true forces) and the task's
  state;
- **force-blind expert**: the same controller with the same privileged poses but no touch, no
  contact force and no hidden property (``sim.blindfold()`` makes them raise), its one force or
  travel parameter (``Task.blind``) fixed at each of at least 8 values; the best value counts;
- **vision probe**: two episodes that differ only in their hidden properties (same seed, another
  ``hidden_seed``), driven by the same commands and rendered at the same instants (the reset and
  the first touch); the largest pixel difference over the three views (0-255 per channel);
- **shear field**: over the full expert's contact frames, the share of loaded pads whose taxel
  vectors are all parallel to the pad's resultant (cosine > 0.9999), which a rank-one taxel
  model would give every time.

A task passes when the full expert scores >= 0.95, the best force-blind expert <= 0.6 and at
least 0.25 below the full one, the probe's pixels agree to within ``vision_max_px`` grey levels,
and the shear share is <= 0.3. The probe's tolerance is two levels, not zero, because a free
object takes the first touch's push by its mass: a lighter bottle turns some 20 microradians
more, which shifts a grey level or two on a few edge pixels (far below a camera's noise).
"""
from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
from dataclasses import asdict, dataclass, field

import numpy as np

PARALLEL_COS = 0.9999
THRESHOLDS = {"full_min": 0.95, "blind_max": 0.6, "gap_min": 0.25, "parallel_max": 0.3, "vision_max_px": 2}


@dataclass
class Episode:
    """One audited episode: its score, how it ended, and (full expert) its shear statistics."""

    score: float
    termination: str | None
    reason: str | None
    pad_frames: int = 0  # loaded (frame, pad) pairs seen
    parallel_frames: int = 0  # of which every taxel vector was parallel to the resultant


@dataclass
class AuditRow:
    """The audit of one task in one setting (see the module docstring)."""

    task: str
    setting: str
    seeds: list[int]
    full: float
    full_scores: list[float]
    blind_param: str | None = None
    blind_unit: str | None = None
    blind: dict[str, float] = field(default_factory=dict)  # swept value -> mean score
    best_blind_value: float | None = None
    best_blind: float | None = None
    hidden: list[str] = field(default_factory=list)  # the task's hidden properties
    vision_max_px: int | None = None  # largest per-channel difference, 0-255
    vision_changed_px: int | None = None  # pixels that differ at all, summed over views and instants
    parallel_share: float | None = None
    pad_frames: int = 0

    @property
    def gap(self) -> float | None:
        return None if self.best_blind is None else self.full - self.best_blind

    def passed(self, vision: bool = True) -> dict[str, bool]:
        """Each criterion of the module docstring; a task with no blind sweep or no hidden property
        fails those. ``vision=False``: the probe was not run, so it is not judged."""
        t = THRESHOLDS
        out = {
            "full": self.full >= t["full_min"],
            "hidden": bool(self.hidden),
            "blind": self.best_blind is not None and self.best_blind <= t["blind_max"],
            "gap": self.gap is not None and self.gap >= t["gap_min"],
            "shear": self.parallel_share is not None and self.parallel_share <= t["parallel_max"],
        }
        if vision:
            out["vision"] = self.vision_max_px is not None and self.vision_max_px <= t["vision_max_px"]
        return out

    def to_json(self, vision: bool = True) -> dict:
        d = asdict(self)
        d["gap"] = self.gap
        d["passed"] = self.passed(vision)
        return d


def run_episode(task: str, setting: str, seed: int, blind: float | None = None, setting_params=None,
                shear: bool = False) -> Episode:
    """Run the full (``blind=None``) or force-blind expert for one seeded episode, without rendering."""
    from retouch_rl.envs.sim import TactileHandSim

    sim = TactileHandSim(task, setting, setting_params=setting_params)
    sim.reset(seed)
    ep = Episode(0.0, None, None)
    while sim.termination is None:
        sim.step(sim.expert_action(blind))
        if shear:
            loaded, parallel = shear_counts(sim.true_tactile)
            ep.pad_frames += loaded
            ep.parallel_frames += parallel
    ep.score, ep.termination, ep.reason = float(sim.status.credit), sim.termination, sim.reason
    return ep


def shear_counts(frame: np.ndarray, min_force: float = 0.05) -> tuple[int, int]:
    """``(loaded pads, pads whose loaded taxels all point along the pad's resultant)`` of one
    ``(5, 120, 3)`` frame; a pad is loaded when its resultant exceeds ``min_force`` N."""
    f = frame.astype(np.float64)
    total = f.sum(1)  # (5, 3)
    norm_total = np.linalg.norm(total, axis=-1)
    loaded, parallel = 0, 0
    for pad in np.flatnonzero(norm_total > min_force):
        norms = np.linalg.norm(f[pad], axis=-1)
        on = norms > 1e-6 * norm_total[pad]
        cos = f[pad, on] @ total[pad] / (norms[on] * norm_total[pad])
        loaded += 1
        parallel += bool(cos.min() > PARALLEL_COS)
    return loaded, parallel


def vision_probe(task: str, setting: str, seed: int, image_size: int = 96, hidden_seed: int | None = None,
                 max_steps: int = 3000) -> tuple[int, int] | None:
    """``(max pixel difference, changed pixels)`` between two renders of the same episode with other
    hidden properties, at the reset and at the full expert's first touch; ``None`` when the task
    declares no hidden property."""
    from retouch_rl.envs.render import MultiViewRenderer
    from retouch_rl.envs.sim import TactileHandSim

    sims = [TactileHandSim(task, setting) for _ in range(2)]
    sims[0].reset(seed)
    sims[1].reset(seed, {"hidden_seed": (seed + 1) * 7919 if hidden_seed is None else hidden_seed})
    if not sims[0].task.hidden or sims[0].task.hidden == sims[1].task.hidden:
        return None
    renderers = [MultiViewRenderer(s.model, image_size) for s in sims]
    try:
        diffs = [_image_diff(renderers, sims)]
        while sims[0].termination is None and sims[0].steps < max_steps:
            action = sims[0].expert_action()
            for s in sims:
                s.step(action)
            if np.abs(sims[0].true_tactile).max() > 0 or np.abs(sims[1].true_tactile).max() > 0:
                diffs.append(_image_diff(renderers, sims))
                break
    finally:
        for r in renderers:
            r.close()
    return max(d[0] for d in diffs), sum(d[1] for d in diffs)


def _image_diff(renderers, sims) -> tuple[int, int]:
    a, b = (r.render(s.data) for r, s in zip(renderers, sims))
    delta = [np.abs(a[v].astype(np.int16) - b[v].astype(np.int16)) for v in a]
    return int(max(d.max() for d in delta)), int(sum((d.max(-1) > 0).sum() for d in delta))


def audit(task: str, setting: str = "standard", seeds=range(20), workers: int = 1, vision: bool = True,
          image_size: int = 96, progress=None) -> AuditRow:
    """The audit row of ``task`` in ``setting`` (see the module docstring)."""
    from retouch_rl.envs.task import task_class

    seeds = [int(s) for s in seeds]
    sweep = task_class(task).blind
    jobs = [(None, s, True) for s in seeds]
    if sweep is not None:
        jobs += [(float(v), s, False) for v in sweep.values for s in seeds]
    results = _map(_job, [(task, setting, v, s, sh) for v, s, sh in jobs], workers, progress)
    full = [r for (v, _, _), r in zip(jobs, results) if v is None]
    row = AuditRow(task, setting, seeds, float(np.mean([e.score for e in full])), [e.score for e in full])
    row.pad_frames = sum(e.pad_frames for e in full)
    row.parallel_share = sum(e.parallel_frames for e in full) / row.pad_frames if row.pad_frames else None
    if sweep is not None:
        row.blind_param, row.blind_unit = sweep.name, sweep.unit
        for v in sweep.values:
            scores = [r.score for (val, _, _), r in zip(jobs, results) if val == float(v)]
            row.blind[f"{float(v):g}"] = float(np.mean(scores))
        best = max(row.blind, key=row.blind.get)
        row.best_blind_value, row.best_blind = float(best), row.blind[best]
    row.hidden = _hidden_names(task, setting, seeds[0])
    if vision and row.hidden:
        row.vision_max_px, row.vision_changed_px = vision_probe(task, setting, seeds[0], image_size)
    return row


def _hidden_names(task: str, setting: str, seed: int) -> list[str]:
    from retouch_rl.envs.sim import TactileHandSim

    sim = TactileHandSim(task, setting)
    sim.reset(seed)
    return sorted(sim.task.hidden)


def _job(args) -> Episode:
    task, setting, blind, seed, shear = args
    return run_episode(task, setting, seed, blind, shear=shear)


def _map(fn, items, workers: int, progress=None):
    """``[fn(x) for x in items]``, over ``workers`` processes when > 1, in order."""
    if workers <= 1:
        out = []
        for x in items:
            out.append(fn(x))
            if progress:
                progress()
        return out
    with cf.ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
        futures = [pool.submit(fn, x) for x in items]
        for _ in cf.as_completed(futures):
            if progress:
                progress()
        return [f.result() for f in futures]
