"""The DAgger rollout policy: the learner, with the scripted expert in control of some chunks.

``ExpertMixing(learner, beta, seed)`` wraps a ``MultiRatePolicy``. At every chunk boundary (the
steps the env labels, ``Keys.LABELLED``: every 16th step of an episode) it draws who drives the
next 16 steps: the expert with probability ``beta``, else the learner. The learner runs on every
step either way, so its clock, context and refinements stay those of a deployment; when the
expert drives, its command (``Keys.EXPERT_ACTION``, needs ``make_env(expert_labels=True)``)
replaces the learner's and becomes the learner's held ``last_action``, since that is the command
the robot received.

Each step records who drove (``EXPERT_DROVE``), so the executed ``action`` is kept apart from the
label. The draws are a pure function of ``(seed, worker, draw count)``: a collector worker (its
``worker`` entry, ``builders.WORKER_KEY``) has its own stream, so workers do not mirror each other.

``beta``, ``seed`` and a round counter are buffers, so a collector's weight sync carries a new
round's values into its workers with the new weights (``set_round``); a worker that sees a new
round restarts its streams from ``seed``, the learner's flow-matching noise included, so a round's
rollouts are the same whether its collector is new or was kept from the round before.

Shapes (B envs, or unbatched): in: the learner's inputs plus ``expert_action`` (B, 18) and
``expert_chunk/labelled`` (B,); out: ``action`` (B, 18), the learner's state and ``EXPERT_DROVE`` (B,).
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Categorical, Composite

from retouch_rl.collectors.builders import WORKER_KEY
from retouch_rl.collectors.multirate_policy import LAST_ACTION, StatePrimer
from retouch_rl.schema import Keys

EXPERT_DROVE = (Keys.POLICY, "expert_drove")  # () bool: the expert drives the current chunk


class ExpertMixing(TensorDictModuleBase):
    """A β-mixture of ``learner`` and the scripted expert, decided per chunk (module docstring)."""

    def __init__(self, learner: TensorDictModuleBase, beta: float, seed: int = 0) -> None:
        super().__init__()
        self.learner = learner
        self.register_buffer("beta", torch.zeros(()))
        self.register_buffer("seed", torch.zeros((), dtype=torch.int64))
        self.register_buffer("round", torch.zeros((), dtype=torch.int64))  # bumped by every set_round
        self.set_round(beta, seed)
        self._gens: dict[int, torch.Generator] = {}
        self._seen = -1  # the round the streams were started in
        self.in_keys = [*learner.in_keys, Keys.EXPERT_ACTION, Keys.LABELLED]
        self.out_keys = [*learner.out_keys, EXPERT_DROVE]

    def state_spec(self) -> Composite:
        spec = self.learner.state_spec()
        spec[EXPERT_DROVE] = Categorical(2, (), dtype=torch.bool)
        return spec

    def make_tensordict_primer(self) -> StatePrimer:
        return StatePrimer(self.state_spec(), expand_specs=True)

    def set_round(self, beta: float, seed: int) -> None:
        """The expert's share of chunks and the streams' seed (buffers: a weight sync sends them on)."""
        if not 0.0 <= float(beta) <= 1.0:
            raise ValueError(f"beta: expected a probability in [0, 1], got {beta}")
        self.beta.fill_(float(beta))
        self.seed.fill_(int(seed))
        self.round.add_(1)

    def reset_rng(self, seed: int | None = None) -> None:
        if seed is not None:
            self.seed.fill_(int(seed))
        self._seen = -1

    def _restart_if_new_round(self) -> None:
        if int(self.round) != self._seen:
            self._gens, self._seen = {}, int(self.round)
            self.learner.reset_rng(int(self.seed))

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_gens": {}, "_seen": -1}  # generators do not pickle: a worker restarts them

    def _draw(self, worker: int, n: int) -> torch.Tensor:
        gen = self._gens.get(worker)
        if gen is None:
            gen = self._gens[worker] = torch.Generator().manual_seed(int(self.seed) * 1_000_003 + worker)
        return torch.rand(n, generator=gen) < float(self.beta)

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        self._restart_if_new_round()
        self.learner(tensordict)
        boundary = tensordict.get(Keys.LABELLED).reshape(-1)
        drove = tensordict.get(EXPERT_DROVE).reshape(-1)
        if bool(boundary.any()):
            worker = tensordict.get(WORKER_KEY, None)
            w = int(worker.reshape(-1)[0]) if worker is not None else 0
            drove = torch.where(boundary, self._draw(w, boundary.numel()), drove)
        shape = tensordict.get(Keys.ACTION).shape
        action = torch.where(drove[:, None], tensordict.get(Keys.EXPERT_ACTION).reshape(-1, shape[-1]),
                             tensordict.get(Keys.ACTION).reshape(-1, shape[-1])).reshape(shape)
        tensordict.set(Keys.ACTION, action)
        tensordict.set(LAST_ACTION, action.clone())
        return tensordict.set(EXPERT_DROVE, drove.reshape(tensordict.batch_size))
