"""Read a LeRobot v3.0 folder into a new retouch-rl dataset (checksums verified; built aside, renamed when complete).

``retouch-rl import-lerobot data.dir=<LeRobot folder> out_dir=<new dataset> [layout=<hand.yaml>] [views=[front,wrist]]``:
see ``docs/dataset.md`` ("LeRobot v3"). A recording made without retouch-rl's metadata imports
with the built-in tactile layout unless ``layout`` is given.
"""
from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig, ListConfig

from retouch_rl.training.runtime import check_data_dir


def check_config(cfg: DictConfig) -> None:
    check_data_dir(cfg.data.dir, what="a LeRobot v3.0 folder")
    if not cfg.out_dir:
        raise ValueError("out_dir: expected the dataset folder to write, e.g. out_dir=data/xht_sim_back")
    out = Path(str(cfg.out_dir))
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ValueError(f"out_dir: {out} exists and is not an empty folder; import into a new one")
    if cfg.views is not None and not (isinstance(cfg.views, ListConfig) and all(isinstance(v, str) for v in cfg.views)):
        raise ValueError(f"views: expected a list of view names, e.g. views=[front,wrist], got {cfg.views!r}")


def main(cfg: DictConfig) -> Path:
    from retouch_rl.data.lerobot_format import import_lerobot
    from retouch_rl.layout import TactileLayout

    check_config(cfg)
    layout = TactileLayout.from_file(str(cfg.layout)) if cfg.layout else None
    views = list(cfg.views) if cfg.views is not None else None
    ds = import_lerobot(str(cfg.data.dir), str(cfg.out_dir), layout=layout, views=views)
    print(f"{len(ds)} episodes, {ds.num_steps} steps, tasks {list(ds.meta.tasks)}")
    return ds.root
