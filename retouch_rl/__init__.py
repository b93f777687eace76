"""retouch-rl: TorchRL-based tactile vision-language-action policies for dexterous hands."""

import os as _os

# torch's OpenMP threads spin at their barriers before they sleep. When another process holds one of
# the cores, they spin waiting for a descheduled peer: 2-thread training beside one busy process
# ran at 0.14x its alone speed, and at 0.61x with PASSIVE (benchmarks/bench_train_load.py). libgomp
# reads the policy when torch loads it, so it is set here, before any torch import; a value the
# user exported wins.
_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"
