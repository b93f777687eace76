"""The paper's three tables from per-rollout scores, with 95 % bootstrap intervals [SPEC 7, 9].

Scores come as ``{method: {seed: {setting: {task: [score per rollout]}}}}`` (one training seed per
key). Every figure is a percentage: the mean over rollouts, over tasks (the macro average) and
over training seeds. Its interval is a percentile bootstrap that resamples rollouts within each
(seed, task) and, where a method has several training seeds, the seeds too (a two-level
bootstrap: the seed-to-seed spread is what a single seed hides). Rollout ``i`` of every method
starts from the same seeded reset, so a difference between two methods is bootstrapped over the
same resampled rollout indices (paired).
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from retouch_rl.benchmark.methods import METHODS, PAPER_ABLATION_DELTA, REFERENCE

Scores = Mapping[int, Mapping[str, Sequence[float]]]  # {seed: {task: [rollout scores]}} of one setting row
SAMPLES = 4000


@dataclass(frozen=True)
class Estimate:
    mean: float
    low: float
    high: float
    seeds: int
    rollouts: int

    def text(self) -> str:
        return f"{100 * self.mean:.1f} [{100 * self.low:.1f}, {100 * self.high:.1f}]"

    def overlaps(self, other: Estimate) -> bool:
        return self.low <= other.high and other.low <= self.high


def _resampled_means(values: Sequence[float], rng: np.random.Generator, index: np.ndarray | None = None) -> np.ndarray:
    """``(SAMPLES,)`` means of ``values`` under resampled rollout indices (drawn here unless given)."""
    x = np.asarray(values, dtype=np.float64)
    if x.ndim != 1 or len(x) == 0 or not np.isfinite(x).all():
        raise ValueError(f"scores: expected a non-empty list of finite rollout scores, got shape {x.shape}")
    if index is None:
        index = rng.integers(0, len(x), size=(SAMPLES, len(x)))
    return x[index].mean(1)


def _macro_samples(scores: Scores, tasks: Sequence[str], rng: np.random.Generator,
                   indices: dict | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per-seed ``(S, SAMPLES)`` bootstrap macro averages and the ``(S,)`` point macros."""
    seeds = sorted(scores)
    boot = np.stack([np.mean([_resampled_means(scores[s][t], rng, None if indices is None else indices[s, t])
                              for t in tasks], axis=0) for s in seeds])
    point = np.array([np.mean([np.mean(scores[s][t]) for t in tasks]) for s in seeds])
    return boot, point


def _over_seeds(boot: np.ndarray, point: np.ndarray, rng: np.random.Generator) -> tuple[float, np.ndarray]:
    """Resample the seeds too (two-level bootstrap) when there are several."""
    if len(point) == 1:
        return float(point[0]), boot[0]
    pick = rng.integers(0, len(point), size=(SAMPLES, len(point)))
    return float(point.mean()), boot[pick, np.arange(SAMPLES)[:, None]].mean(1)


def estimate(scores: Scores, tasks: Sequence[str], seed: int = 0) -> Estimate:
    """The macro average over ``tasks`` of one method and setting row, with its 95 % interval."""
    rng = np.random.default_rng(seed)
    mean, samples = _over_seeds(*_macro_samples(scores, tasks, rng), rng)
    low, high = np.quantile(samples, [0.025, 0.975])
    return Estimate(mean, float(low), float(high), len(scores), sum(len(scores[s][t]) for s in scores for t in tasks))


def paired_delta(probed: Scores, base: Scores, tasks: Sequence[str], seed: int = 0) -> Estimate:
    """``probed - base`` macro averages over the seeds both have, rollout ``i`` paired with rollout ``i``."""
    seeds = sorted(set(probed) & set(base))
    if not seeds:
        raise ValueError("paired_delta: the two score sets share no training seed")
    rng = np.random.default_rng(seed)
    lengths = {(s, t): min(len(probed[s][t]), len(base[s][t])) for s in seeds for t in tasks}
    idx = {k: rng.integers(0, n, size=(SAMPLES, n)) for k, n in lengths.items()}
    cut = {s: {t: list(probed[s][t])[:lengths[s, t]] for t in tasks} for s in seeds}, \
        {s: {t: list(base[s][t])[:lengths[s, t]] for t in tasks} for s in seeds}
    (bp, pp), (bb, pb) = (_macro_samples(c, tasks, rng, idx) for c in cut)
    mean, samples = _over_seeds(bp - bb, pp - pb, rng)
    low, high = np.quantile(samples, [0.025, 0.975])
    return Estimate(mean, float(low), float(high), len(seeds), sum(lengths.values()))


# ---- the tables -------------------------------------------------------------------------------
Results = Mapping[str, Mapping[int, Mapping[str, Mapping[str, Sequence[float]]]]]  # method -> seed -> setting -> task


def row(results: Results, method: str, setting: str) -> dict[int, dict[str, Sequence[float]]]:
    return {s: dict(by_setting[setting]) for s, by_setting in results[method].items() if setting in by_setting}


def columns(results: Results, setting_filter) -> list[tuple[str, str]]:
    """The (setting, task) columns every method of ``results`` has, in first-seen order."""
    seen = [(s, t) for m in results.values() for by_setting in m.values() for s, row_ in by_setting.items()
            for t in row_ if setting_filter(s)]
    return list(dict.fromkeys(seen))


def pooled(results: Results, method: str, cols: Sequence[tuple[str, str]]) -> dict[int, dict[str, Sequence[float]]]:
    """One method's scores over ``cols`` as one row keyed ``task/setting`` (the challenging table mixes settings)."""
    return {s: {f"{t}/{st}": by_setting[st][t] for st, t in cols}
            for s, by_setting in results[method].items() if all(st in by_setting and t in by_setting[st] for st, t in cols)}


@dataclass
class Table:
    name: str
    header: list[str]
    rows: list[list[str]]
    records: list[dict]  # one per figure, for the CSV

    def markdown(self) -> str:
        lines = ["| " + " | ".join(self.header) + " |", "|" + "---|" * len(self.header)]
        return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in self.rows])


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{x:.1f}"


def score_table(results: Results, methods: Sequence[str], name: str, cols: Sequence[tuple[str, str]],
                paper_field: str) -> Table:
    """Methods as rows, ``cols`` as columns (mean %), the macro with its interval, its delta from
    ``full`` (paired), the paper's macro and delta, and whether the interval overlaps ``full``'s."""
    keyed = [f"{t}/{s}" for s, t in cols]
    label = [t if s == "standard" else f"{t} ({s})" for s, t in cols]
    header = ["method", "seeds", *label, "Avg [95% CI]", "delta vs full (pp)", "overlaps full", "paper Avg", "paper delta"]
    ref = pooled(results, REFERENCE, cols)
    ref_est = estimate(ref, keyed)
    paper_ref = getattr(METHODS[REFERENCE], paper_field)
    rows, records = [], []
    for m in methods:
        scores = pooled(results, m, cols)
        if not scores:
            continue
        est = estimate(scores, keyed)
        delta = None if m == REFERENCE else paired_delta(scores, ref, keyed)
        paper = getattr(METHODS[m], paper_field)
        paper_delta = (PAPER_ABLATION_DELTA.get(m) if name == "ablation" else
                       (None if paper is None or paper_ref is None or m == REFERENCE else round(paper - paper_ref, 1)))
        per_task = [estimate(scores, [k]) for k in keyed]
        rows.append([m, str(est.seeds), *(f"{100 * e.mean:.1f}" for e in per_task), est.text(),
                     "-" if delta is None else delta.text(), "-" if m == REFERENCE else ("yes" if est.overlaps(ref_est) else "no"),
                     _pct(paper), _pct(paper_delta)])
        for k, e in zip([*keyed, "Avg"], [*per_task, est]):
            records.append({"table": name, "method": m, "column": k, "seeds": e.seeds, "rollouts": e.rollouts,
                            "mean": 100 * e.mean, "low": 100 * e.low, "high": 100 * e.high,
                            "paper": paper if k == "Avg" else None})
        if delta is not None:
            records.append({"table": name, "method": m, "column": "delta_vs_full", "seeds": delta.seeds,
                            "rollouts": delta.rollouts, "mean": 100 * delta.mean, "low": 100 * delta.low,
                            "high": 100 * delta.high, "paper": paper_delta})
    return Table(name, header, rows, records)


def reliance_table(base: Scores, probed: Mapping[str, Scores], tasks: Sequence[str]) -> Table:
    """ReTouch's score under each reliance probe and its drop (unprobed - probed, paired by rollout)."""
    header = ["probe", "score [95% CI]", "drop (pp) [95% CI]", "base"]
    base_est = estimate(base, tasks)
    rows, records = [], []
    for probe, scores in probed.items():
        est, drop = estimate(scores, tasks), paired_delta(base, scores, tasks)  # base - probed: what the probe cost
        rows.append([probe, est.text(), drop.text(), base_est.text()])
        records.append({"table": "reliance", "method": REFERENCE, "column": probe, "seeds": est.seeds,
                        "rollouts": est.rollouts, "mean": 100 * drop.mean, "low": 100 * drop.low,
                        "high": 100 * drop.high, "paper": None})
    return Table("reliance", header, rows, records)


def contact_table(metrics: Mapping[str, Mapping[str, Mapping[str, list[dict]]]]) -> Table:
    """Per method and (setting, task): each contact metric's mean over the rollouts it is defined for
    (``retouch_rl.collectors.contact_metrics``), with that count; ``metrics``: method -> setting -> task -> rows."""
    from retouch_rl.collectors.contact_metrics import METRICS, summarize

    header = ["method", "setting", "task", "rollouts", *METRICS.values()]
    rows, records = [], []
    for method, by_setting in metrics.items():
        for setting, by_task in by_setting.items():
            for task, rollouts in by_task.items():
                summary = summarize(rollouts)
                cells = ["n/a (0)" if summary[k]["mean"] is None else f"{summary[k]['mean']:.4g} ({summary[k]['n']})"
                         for k in METRICS]
                rows.append([method, setting, task, str(len(rollouts)), *cells])
                records += [{"table": "contact", "method": method, "column": f"{task}/{setting}:{k}", "seeds": 1,
                             "rollouts": summary[k]["n"], "mean": summary[k]["mean"], "low": None, "high": None,
                             "paper": None} for k in METRICS]
    return Table("contact", header, rows, records)
