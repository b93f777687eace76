"""RDP deployed under the simulated latency, as a TorchRL policy module [paper App. B; SPEC 5, 10].

``RDPExecution`` runs an ``RDPPolicy``'s two levels on their own clocks, per env:

- **slow**: every ``slow_every`` (13) control steps the LDP samples a latent from the observation of
  that step (``RDPPolicy.slow_step``). The call takes ``d`` control steps of sim time
  (``collectors/latency.py``, the full-pass latency: ``paper`` is 52.25 ms, 3 steps at 50 Hz), so
  the latent computed at step ``c`` lands at step ``c + d``;
- **fast**: every step the AT's GRU decodes one action from the held latent and the current touch.

A latent decodes the 16-step window that starts at its observation, so the one landing at
``c + d`` starts at phase ``d``; its GRU state is first brought to phase ``d`` on the touch of
steps ``c .. c + d - 1`` (kept while the call was in flight), as in training, where the decoder
always reads the window's touch from its first step. Until it lands, the previous latent keeps
decoding at phases ``13 .. 13 + d - 1``: the window's last ``16 - 13 = 3`` actions are RDP's margin
for the slow level's latency. Hence ``d <= 16 - slow_every``: a fixed latency longer than that is
refused when the module is built (the held latent would run out of actions); a measured call that
takes longer lands at the margin's end, as if it had taken ``16 - slow_every`` steps, and is
counted in ``late_calls``. Before the first latent of an episode lands the command holds the pose
the episode started in (``MultiRatePolicy``'s rule).

| step | what | function |
|---|---|---|
| 1 | call the slow level on the due envs (batched over them) | ``_call_slow`` |
| 2 | keep this step's touch while a call is in flight | ``_record_touch`` |
| 3 | land the latents whose latency has elapsed, catch the GRU up to phase ``d`` | ``_land`` |
| 4 | decode one action per env from the held latent | ``_decode`` |

State is carried in the rollout TensorDict under ``Keys.POLICY`` and registered with
``multirate_policy.StatePrimer``, so partial resets re-initialise exactly the envs that reset; it
is written out of place through ``multirate_policy._CarriedState``. Shapes (B envs; an unbatched
env is B = 1): in the env's images, ``task_id``, ``proprio`` (B, 18), ``tactile`` (B, F, N, 3);
out ``action`` (B, 18) and the state entries of ``state_spec``.
"""
from __future__ import annotations

import time

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Composite, Unbounded

from retouch_rl.baseline_signals import RDPKeys
from retouch_rl.collectors.latency import LatencyConfig, LatencyModel
from retouch_rl.collectors.multirate_policy import CONTROL_DT, LAST_ACTION, StatePrimer, _CarriedState, _rows, _scatter
from retouch_rl.modules.rdp import RDPPolicy
from retouch_rl.modules.seeded_noise import SeededNoise
from retouch_rl.schema import HORIZON, STATE_DIM, Keys

PENDING_LATENT = (Keys.POLICY, "rdp_pending_latent")  # (S, C): the latent of the call in flight
PENDING_TOUCH = (Keys.POLICY, "rdp_pending_touch")  # (16 - slow_every, K): touch embeddings since that call
SINCE_CALL = (Keys.POLICY, "rdp_since_call")  # () int64: control steps since the env's last slow call
LAG = (Keys.POLICY, "rdp_lag")  # () int64: that call's latency in control steps
PENDING = (Keys.POLICY, "rdp_pending")  # () bool: a latent is in flight
ACTIVE = (Keys.POLICY, "rdp_active")  # () bool: a latent is held (one has landed this episode)


class RDPExecution(SeededNoise, TensorDictModuleBase):
    """An ``RDPPolicy`` per control step, its slow level every ``slow_every`` steps under ``latency``."""

    def __init__(self, policy: RDPPolicy, *, latency: LatencyConfig | None = None, control_dt: float = CONTROL_DT,
                 seed: int = 0) -> None:
        super().__init__()
        if not isinstance(policy, RDPPolicy):
            raise ValueError(f"policy: expected an RDPPolicy, got {type(policy).__name__}")
        self.policy, self.cfg = policy, policy.cfg
        self.latency = LatencyModel(latency or LatencyConfig(), control_dt)
        self.margin = HORIZON - self.cfg.slow_every  # steps a latency may take: the window's unexecuted tail
        fixed = self.latency.steps(True, 0.0)
        if self.latency.cfg.mode == "fixed" and fixed > self.margin:
            raise ValueError(f"latency.full_ms: {self.latency.cfg.full_ms} ms is {fixed} control "
                             f"steps at {control_dt} s, but a latent decodes {HORIZON} actions and is refreshed every "
                             f"{self.cfg.slow_every} (rdp.slow_every), so at most {self.margin} steps fit")
        self.seed = int(seed)  # the slow level's sampling noise (SeededNoise)
        self.calls = 0  # envs the slow level has been called for
        self.late_calls = 0  # measured calls that took longer than the margin and landed at its end
        self._state_spec = self._build_state_spec()
        self.in_keys = [*((Keys.IMAGES, v) for v in self.cfg.views), Keys.TASK_ID, Keys.PROPRIO, Keys.TACTILE,
                        *self._state_spec.keys(True, True)]
        self.out_keys = [Keys.ACTION, *self._state_spec.keys(True, True)]

    # --- state spec and primer -----------------------------------------------------------
    def _build_state_spec(self) -> Composite:
        latent = (self.cfg.latent_steps, self.cfg.latent_channels)
        inner = {
            RDPKeys.LATENT[1]: Unbounded(latent), PENDING_LATENT[1]: Unbounded(latent),
            RDPKeys.HIDDEN[1]: Unbounded((self.cfg.gru_layers, self.cfg.gru_hidden)),
            PENDING_TOUCH[1]: Unbounded((max(self.margin, 1), self.policy.touch_dim)),
            LAST_ACTION[1]: Unbounded((STATE_DIM,)),
            Keys.PHASE[1]: Unbounded((), dtype=torch.int64),
            SINCE_CALL[1]: Unbounded((), dtype=torch.int64), LAG[1]: Unbounded((), dtype=torch.int64),
            PENDING[1]: Unbounded((), dtype=torch.bool), ACTIVE[1]: Unbounded((), dtype=torch.bool),
        }
        return Composite({Keys.POLICY: Composite(inner)})

    def state_spec(self) -> Composite:
        """Unbatched spec of everything carried under ``Keys.POLICY``."""
        return self._state_spec.clone()

    def make_tensordict_primer(self) -> StatePrimer:
        """The primer that creates (and on reset re-zeros) the carried state, as env state."""
        return StatePrimer(self.state_spec(), expand_specs=True)

    def env_transforms(self) -> list:
        """What an env appends to run this policy: the state primer (RDP reads the env's own keys)."""
        return [self.make_tensordict_primer()]

    # --- one step ------------------------------------------------------------------------
    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.batch_dims > 1:
            raise ValueError(f"tensordict: expected batch_size (B,) or (), got {tuple(tensordict.batch_size)}")
        state = _CarriedState(tensordict.get(Keys.POLICY), unbatched=tensordict.batch_dims == 0)
        obs = tensordict.select(*self.in_keys[:len(self.cfg.views) + 3], strict=False)
        obs = obs.unsqueeze(0) if state.unbatched else obs
        fresh = ~(state.get(PENDING[1]) | state.get(ACTIVE[1]))  # the episode's first step: nothing held or in flight
        held = torch.where(fresh[:, None], obs.get(Keys.PROPRIO), state.get(LAST_ACTION[1]))
        due = fresh | (state.get(SINCE_CALL[1]) >= self.cfg.slow_every)
        touch = self.policy.touch_embedding(obs)  # (B, K)
        if due.any():
            self._call_slow(obs, state, due)
        self._record_touch(state, touch)
        self._land(state)
        action = self._decode(state, touch, held)
        state.set(SINCE_CALL[1], state.get(SINCE_CALL[1]) + 1)
        state.set(LAST_ACTION[1], action)
        state.write_into(tensordict)
        return tensordict.set(Keys.ACTION, state.lower(action))

    def _call_slow(self, obs: TensorDictBase, state: _CarriedState, due: torch.Tensor) -> None:
        """Sample the ``due`` envs' latents from this step's observation; they land ``d`` steps later."""
        idx = _rows(due)
        sub = obs if idx is None else obs[idx]
        start = time.perf_counter()
        latent = self.policy.slow_step(sub.clone(False), self.generator).get(RDPKeys.LATENT)
        lag = self.latency.steps(True, time.perf_counter() - start)
        if lag > self.margin:  # measured latency only (a fixed one is checked when built)
            self.late_calls += int(due.sum())
            lag = self.margin
        self.calls += int(due.sum())
        state.set(PENDING_LATENT[1], _scatter(state.get(PENDING_LATENT[1]), idx, latent))
        state.set(LAG[1], torch.where(due, lag, state.get(LAG[1])))
        state.set(SINCE_CALL[1], torch.where(due, 0, state.get(SINCE_CALL[1])))
        state.set(PENDING[1], state.get(PENDING[1]) | due)

    def _record_touch(self, state: _CarriedState, touch: torch.Tensor) -> None:
        """Keep the touch of a call's in-flight steps (phase ``since_call`` of its window)."""
        since = state.get(SINCE_CALL[1])
        keep = state.get(PENDING[1]) & (since < state.get(LAG[1]))
        if not keep.any():
            return
        buffer = state.get(PENDING_TOUCH[1])  # (B, M, K)
        slot = torch.nn.functional.one_hot(since.clamp(0, buffer.shape[1] - 1), buffer.shape[1]).bool()
        state.set(PENDING_TOUCH[1], torch.where((slot & keep[:, None])[..., None], touch[:, None], buffer))

    def _land(self, state: _CarriedState) -> None:
        """Swap in the latents whose latency has elapsed: phase ``d``, the GRU run over the kept touch."""
        lag = state.get(LAG[1])
        land = state.get(PENDING[1]) & (state.get(SINCE_CALL[1]) == lag)
        if not land.any():
            return
        latent, touch = state.get(PENDING_LATENT[1]), state.get(PENDING_TOUCH[1])
        hidden = self.policy.tokenizer.initial_state(land.shape[0], latent.device)  # (L, B, H)
        for j in range(int(lag[land].max())):  # phases 0 .. d-1, whose actions have already been played
            _, stepped = self.policy.tokenizer.decode_step(latent, touch[:, j], hidden)
            hidden = torch.where((land & (j < lag))[None, :, None], stepped, hidden)
        rows = land[:, None, None]
        state.set(RDPKeys.LATENT[1], torch.where(rows, latent, state.get(RDPKeys.LATENT[1])))
        state.set(RDPKeys.HIDDEN[1], torch.where(rows, hidden.transpose(0, 1), state.get(RDPKeys.HIDDEN[1])))
        state.set(Keys.PHASE[1], torch.where(land, lag, state.get(Keys.PHASE[1])))
        state.set(ACTIVE[1], state.get(ACTIVE[1]) | land)
        state.set(PENDING[1], state.get(PENDING[1]) & ~land)

    def _decode(self, state: _CarriedState, touch: torch.Tensor, held: torch.Tensor) -> torch.Tensor:
        """One action per env: the held latent's at its phase, or ``held`` before the first landing."""
        active, phase = state.get(ACTIVE[1]), state.get(Keys.PHASE[1])
        if bool((phase[active] >= HORIZON).any()):  # the clock above never lets it happen
            raise RuntimeError(f"rdp execution: phase {phase.tolist()} ran past the {HORIZON} actions a latent decodes")
        hidden = state.get(RDPKeys.HIDDEN[1]).transpose(0, 1).contiguous()  # (B, L, H) -> (L, B, H)
        action, stepped = self.policy.tokenizer.decode_step(state.get(RDPKeys.LATENT[1]), touch, hidden)
        state.set(RDPKeys.HIDDEN[1], torch.where(active[:, None, None], stepped.transpose(0, 1),
                                                 state.get(RDPKeys.HIDDEN[1])))
        state.set(Keys.PHASE[1], torch.where(active, phase + 1, phase))
        return torch.where(active[:, None], self.policy.denormalize_actions(action), held)


def make_rdp_policy(model: RDPPolicy, *, latency: LatencyConfig | None, control_dt: float, seed: int) -> RDPExecution:
    """The evaluation recipe's factory for an RDP checkpoint (one fresh module per task and setting)."""
    model.eval()
    return RDPExecution(model, latency=latency, control_dt=control_dt, seed=seed)
