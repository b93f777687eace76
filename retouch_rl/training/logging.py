"""Metrics to TorchRL's loggers (wandb offline by default, CSV), a history for plots, progress bars.

Backends come from the ``logger`` config group: ``backends: [wandb, csv]`` etc. wandb runs in
offline mode unless ``wandb.offline=false``: nothing needs the network; ``wandb sync <run>/wandb``
uploads later. Only rank 0 logs. The in-memory :class:`MetricHistory` is stored in checkpoints, so
plots after a resumed run cover the whole run.

A resumed run logs into the same wandb run: each checkpoint stores the run id
(:meth:`RunLogger.run_ids`) and the resume passes it back (``run_ids=``), so ``wandb sync`` puts
both parts under one run; the steps the killed run logged past its checkpoint are logged again
with the same values (the resume is exact), and wandb keeps one point per step. The CSV files are
cut back to the checkpoint's step (:meth:`RunLogger.rewind`).
"""
from __future__ import annotations

import os
import secrets
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from tqdm.auto import tqdm

from retouch_rl.atomic import write_text_atomic

BACKENDS = ("wandb", "csv")


class MetricHistory:
    """``name -> [(step, value), ...]``; a resumed run drops points logged after its checkpoint."""

    def __init__(self) -> None:
        self.points: dict[str, list[tuple[int, float]]] = {}

    def add(self, metrics: Mapping[str, float], step: int) -> None:
        for k, v in metrics.items():
            self.points.setdefault(k, []).append((int(step), float(v)))

    def series(self, name: str) -> tuple[list[int], list[float]]:
        pts = self.points.get(name, [])
        return [s for s, _ in pts], [v for _, v in pts]

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {k: torch.tensor(v, dtype=torch.float64).reshape(-1, 2) for k, v in self.points.items()}

    def load_state_dict(self, state: Mapping[str, torch.Tensor], upto_step: int | None = None) -> None:
        self.points = {}
        for k, t in state.items():
            pts = [(int(s), float(v)) for s, v in t.tolist()]
            self.points[k] = [p for p in pts if upto_step is None or p[0] <= upto_step]


def check_backends(cfg: Mapping[str, Any]) -> None:
    """An unknown backend fails before the run writes anything."""
    for name in cfg.get("backends", []):
        if name not in BACKENDS:
            raise ValueError(f"logger.backends: unknown backend {name!r}; expected some of {list(BACKENDS)}")


def make_torchrl_loggers(cfg: Mapping[str, Any], run_dir: Path, exp_name: str, config: dict | None = None,
                         wandb_id: str | None = None) -> list:
    """Build the configured ``torchrl.record.loggers`` instances, writing under ``run_dir``;
    ``wandb_id`` is the wandb run to log into (resumed when it exists)."""
    from torchrl.record.loggers import CSVLogger, WandbLogger

    check_backends(cfg)
    run_dir, out = Path(run_dir), []
    for name in cfg.get("backends", []):
        if name == "csv":
            out.append(CSVLogger(exp_name=exp_name, log_dir=str(run_dir / "csv")))
        if name == "wandb":
            w = cfg.get("wandb", {})
            os.environ.setdefault("WANDB_SILENT", "true")
            out.append(WandbLogger(exp_name=exp_name, offline=bool(w.get("offline", True)), save_dir=str(run_dir),
                                   project=w.get("project", "retouch-rl"), config=config,
                                   log_env_packages=False, id=wandb_id))
    return out


class RunLogger:
    """Fan metrics out to the backends and keep the history. Inactive on ranks other than 0."""

    def __init__(self, cfg: Mapping[str, Any], run_dir: Path, exp_name: str, enabled: bool = True,
                 config: dict | None = None, run_ids: Mapping[str, str] | None = None):
        self.enabled = enabled
        self.history = MetricHistory()
        wandb_id = (run_ids or {}).get("wandb") or None
        if "wandb" in cfg.get("backends", []) and wandb_id is None:
            wandb_id = secrets.token_hex(4)  # wandb's own ids are 8 characters of [0-9a-z]
        self.wandb_id = wandb_id
        self.backends = make_torchrl_loggers(cfg, run_dir, exp_name, config, wandb_id) if enabled else []

    def run_ids(self) -> dict[str, str]:
        """What a resume needs to continue this run's logs (stored in every checkpoint)."""
        return {"wandb": self.wandb_id} if self.wandb_id else {}

    def log(self, metrics: Mapping[str, float], step: int) -> None:
        if not self.enabled:
            return
        self.history.add(metrics, step)
        for backend in self.backends:
            for k, v in metrics.items():
                backend.log_scalar(k, float(v), step=step)

    def rewind(self, step: int) -> None:
        """On resume: drop CSV rows logged after ``step`` by the killed run, so each file holds one
        row per step (the resumed run logs those steps again).

        The rows are cut in TorchRL's CSV output layout (``<log_dir>/<exp_name>/scalars/<name>.csv``,
        one ``step,value`` line per log) with the logger closed; a fresh ``CSVLogger`` then appends
        after them. The logger's open files are never touched."""
        from torchrl.record.loggers import CSVLogger

        for i, backend in enumerate(self.backends):
            if not isinstance(backend, CSVLogger):
                continue
            backend.close()
            for path in Path(backend.log_dir, backend.exp_name, "scalars").rglob("*.csv"):
                rows = [r for r in path.read_text().splitlines() if r and int(float(r.split(",")[0])) <= step]
                write_text_atomic(path, "".join(r + "\n" for r in rows))
            self.backends[i] = CSVLogger(exp_name=backend.exp_name, log_dir=backend.log_dir)

    def close(self) -> None:
        for backend in self.backends:
            backend.close()  # wandb: finishes the run


def progress(total: int, initial: int = 0, desc: str = "", enabled: bool = True) -> tqdm:
    """A tqdm bar with ETA (``remaining``) and rate; silent on other ranks or when disabled."""
    return tqdm(total=total, initial=initial, desc=desc, disable=not enabled, dynamic_ncols=True,
                bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed}<{remaining}, {rate_fmt}{postfix}]")
