"""retouch-rl: TorchRL-based tactile vision-language-action policies for dexterous hands."""

import os as _os

# torch's OpenMP threads spin at their barriers before they sleep (libgomp: 300k rounds). When
# another process holds one of the cores, they spin waiting for a descheduled peer: 2-thread
# training beside one busy process ran at 0.16x its alone speed. Sleeping at once (PASSIVE) keeps
# 0.93x under load but halves the alone speed, where every short op wakes a sleeping peer. A spin
# of 2000 rounds, then sleep, keeps 0.59x under load at 0.75x the unbounded spin's alone speed
# (benchmarks/bench_train_load.py, docs/training.md). libgomp reads this when torch loads it, so it
# is set here, before any torch import; a wait policy or spin count the user exported wins.
if "OMP_WAIT_POLICY" not in _os.environ:
    _os.environ.setdefault("GOMP_SPINCOUNT", "2000")

__version__ = "0.1.0"  # the one place: pyproject.toml reads it (tool.setuptools.dynamic)
