"""A module's own seeded noise stream that survives the trip into collector workers.

A ``torch.Generator`` does not pickle (and its state breaks the shared-memory pickling of a spawned
worker), so the stream is created on first use, and a copy sent to a worker restarts from ``seed``.
Used by the multi-rate policy (flow-matching noise), RDP's slow level and its execution.
"""
from __future__ import annotations

import torch


class SeededNoise:
    """Mixin: ``generator`` (seeded by ``self.seed`` on first use) and ``reset_rng``. List it first
    among the bases, so its ``__getstate__`` is the one a pickle sees."""

    seed: int
    _noise_gen: torch.Generator | None = None

    @property
    def generator(self) -> torch.Generator:
        if self._noise_gen is None:
            self._noise_gen = torch.Generator().manual_seed(self.seed)
        return self._noise_gen

    def reset_rng(self, seed: int | None = None) -> None:
        """Restart the stream, from ``seed`` if given (e.g. between evaluation rollouts)."""
        self.seed = self.seed if seed is None else int(seed)
        self._noise_gen = None

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_noise_gen": None}
