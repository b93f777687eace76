"""Demonstrations and the training data pipeline: store, split, normalize, sample windows.

Data flows ``env -> collector -> EpisodeWriter -> DemoDataset -> make_window_loader -> recipe``.
See ``docs/dataset.md`` for the on-disk layout and the window semantics.
"""
from .augment import AugmentConfig, augment_images
from .dataset import DatasetMeta, DemoDataset, EpisodeInfo, finalize_dataset
from .episode_writer import EpisodeWriter
from .split import PAPER_TEST_FRACTION, Split, make_split
from .stats import DatasetStats
from .synthetic import write_synthetic_dataset
from .window_sampler import WindowIndex, WindowLoader, WindowSampler, loader_from_config, make_window_loader
from .windows import read_windows, window_frames

__all__ = [
    "AugmentConfig",
    "DatasetMeta",
    "DatasetStats",
    "DemoDataset",
    "EpisodeInfo",
    "EpisodeWriter",
    "PAPER_TEST_FRACTION",
    "Split",
    "WindowIndex",
    "WindowLoader",
    "WindowSampler",
    "augment_images",
    "finalize_dataset",
    "loader_from_config",
    "make_split",
    "make_window_loader",
    "read_windows",
    "window_frames",
    "write_synthetic_dataset",
]
