"""Write a benchmark's results: Markdown and CSV tables, a plot per table, and the cells' provenance."""
from __future__ import annotations

import csv
import io
import json
from collections.abc import Sequence
from pathlib import Path

from retouch_rl.atomic import atomic_path, write_text_atomic
from retouch_rl.benchmark.tables import Table

CSV_FIELDS = ("table", "method", "column", "seeds", "rollouts", "mean", "low", "high", "paper")
TITLES = {
    "main": "Main table: standard setting (paper: real robot, ReTouch 83.6)",
    "challenging": "Challenging settings (paper: ReTouch 73.1)",
    "ablation": "Ablations (paper deltas from full: -23.6, -15.2, -16.0, -7.8, -14.5)",
    "execution": "Execution schedules of one ReTouch checkpoint (its first training seed) under the paper's latency",
    "reliance": "Reliance probes of ReTouch (drop from the unprobed rollouts, paired)",
    "contact": "Contact metrics of each method's first training seed (mean over rollouts; n: rollouts where defined)",
}


def write_tables(tables: Sequence[Table], out: Path, header: str) -> Path:
    """``<name>.md`` per table, ``tables.md`` with all of them under ``header``, ``results.csv``."""
    out.mkdir(parents=True, exist_ok=True)
    parts = [header]
    for t in tables:
        text = f"## {TITLES.get(t.name, t.name)}\n\n{t.markdown()}\n"
        write_text_atomic(out / f"{t.name}.md", text)
        parts.append(text)
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=CSV_FIELDS)
    writer.writeheader()
    for t in tables:
        writer.writerows({k: r.get(k) for k in CSV_FIELDS} for r in t.records)
    write_text_atomic(out / "results.csv", buf.getvalue())
    return write_text_atomic(out / "tables.md", "\n".join(parts))


def plot_table(table: Table, path: Path) -> Path:
    """The macro averages (or probe drops) with their 95 % intervals, and the paper's where it has one."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    column = "Avg" if table.name != "reliance" else None
    rows = [r for r in table.records if (r["column"] == column if column else True)]
    fig, ax = plt.subplots(figsize=(6, 0.45 * len(rows) + 1.2))
    y = range(len(rows))
    ax.errorbar([r["mean"] for r in rows], list(y), fmt="o", capsize=3, label="this simulator (95 % CI)",
                xerr=[[r["mean"] - r["low"] for r in rows], [r["high"] - r["mean"] for r in rows]])
    paper = [(i, r["paper"]) for i, r in zip(y, rows) if r["paper"] is not None]
    if paper:
        ax.plot([p for _, p in paper], [i for i, _ in paper], "x", color="black", label="paper (real robot)")
    ax.set_yticks(list(y), [r["method"] if column else r["column"] for r in rows])
    ax.invert_yaxis()
    ax.set_xlabel("drop from unprobed, pp" if table.name == "reliance" else "macro average score, %")
    ax.set_title(TITLES.get(table.name, table.name), fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
    return path


def write_provenance(markers: dict[str, dict], config_yaml: str, out: Path) -> None:
    """Every cell's spec (its config and seed), fingerprint, commit and time; the run's composed config."""
    write_text_atomic(out / "cells.json", json.dumps(markers, indent=1, sort_keys=True))
    write_text_atomic(out / "config.yaml", config_yaml)
