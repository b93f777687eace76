"""Write a retouch-rl dataset as a LeRobot v3.0 folder (checksummed, built aside and renamed when complete).

``retouch-rl export-lerobot data.dir=<dataset> out_dir=<new folder> [video=true]``: see ``docs/dataset.md``
("LeRobot v3"). The round trip through ``import-lerobot`` gives back an identical dataset.
"""
from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig

from retouch_rl.training.runtime import check_choice, check_data_dir, check_float, check_int


def check_config(cfg: DictConfig) -> None:
    check_data_dir(cfg.data.dir)
    if not cfg.out_dir:
        raise ValueError("out_dir: expected the LeRobot folder to write, e.g. out_dir=data/xht_sim_lerobot")
    if Path(str(cfg.out_dir)).exists():
        raise ValueError(f"out_dir: {cfg.out_dir} already exists; export into a new folder")
    check_choice(cfg, "video", (True, False))
    check_int(cfg, "chunks_size", 1)
    check_float(cfg, "data_files_size_in_mb", 0.0, low_open=True)


def main(cfg: DictConfig) -> Path:
    from retouch_rl.data import DemoDataset
    from retouch_rl.data.lerobot_format import export_lerobot

    check_config(cfg)
    out = export_lerobot(DemoDataset(str(cfg.data.dir)), str(cfg.out_dir), video=cfg.video,
                         data_files_size_in_mb=float(cfg.data_files_size_in_mb), chunks_size=int(cfg.chunks_size),
                         robot_type=str(cfg.robot_type))
    return out
